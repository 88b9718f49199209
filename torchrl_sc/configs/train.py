"""The typed configuration of a training run and its validation.

Every value is checked by :meth:`TrainConfig.validate` before any work starts; a bad value
raises :class:`ConfigError` whose message is one line naming the parameter and the accepted
range. Defaults that depend on the environment (Table 3) are ``None`` here and resolved by
:meth:`TrainConfig.resolved` from :mod:`torchrl_sc.configs.presets`. The option groups live
in :mod:`~torchrl_sc.configs.options`, ``key=value`` parsing in
:func:`~torchrl_sc.configs.overrides.parse_overrides`.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torchrl_sc.configs.checks as checks
from torchrl_sc import backends
from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.options import (
    FAMILY_DEFAULTS,
    NESTED,
    CEMConfig,
    PDERLConfig,
    SCConfig,
    TD3Config,
    option,
)
from torchrl_sc.configs.presets import SUPPORTED_ENVS, TABLE2, env_preset

if TYPE_CHECKING:
    import torch

__all__ = ["TrainConfig", "check_log_dir"]


def _default_backend() -> str:
    """The process's backend (:func:`torchrl_sc.backends.default`): fast where installed."""
    try:
        return backends.default()
    except ValueError as err:  # a bad TORCHRL_SC_BACKEND: the config's one line
        raise ConfigError(str(err)) from None


def check_log_dir(log_dir: str) -> None:
    """``log_dir`` must be a writable folder, or creatable in one; reads only.

    Raises:
        ConfigError: one line naming ``log_dir`` (a file in the way, or no write permission).

    Examples:
        >>> check_log_dir("/tmp/torchrl_sc_doctest/runs")  # creatable: no error, nothing created
    """
    path = Path(log_dir).expanduser()
    probe = path
    while not probe.exists():  # the nearest existing ancestor must be a writable folder
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        what = "is" if probe == path else f"is under {str(probe)!r}, which is"
        raise ConfigError(f"log_dir: must be a folder (or a path creatable in one), got {log_dir!r}: it {what} a file")
    if not os.access(probe, os.W_OK | os.X_OK):
        where = "" if probe == path else f" (its nearest existing parent {str(probe)!r})"
        raise ConfigError(f"log_dir: must be a writable folder, got {log_dir!r}{where}: permission denied")


@dataclass
class TrainConfig:
    """One training run. Field docs are the CLI's ``--help``.

    Examples:
        >>> cfg = TrainConfig(env="Hopper-v5", frames=1000).resolved()
        >>> cfg.trials, cfg.elite_fraction
        (5, 0.3)
    """

    algo: str = option("serl-i", "algorithm: " + ", ".join(ALGORITHMS))
    env: str = option(
        "Hopper-v5", "gymnasium id with a continuous action space (presets: " + ", ".join(SUPPORTED_ENVS) + ")"
    )
    frames: int = option(
        20_000, "training-frame budget (population + RL exploration episodes; test episodes excluded), > 0"
    )
    seed: int = option(0, "random seed, >= 0")
    pop_size: int = option(TABLE2.population_size, "population size n, >= 2 (Table 2: 10)")
    elite_fraction: float | None = option(None, "elite fraction in (0, 1) (default: Table 3 for the env)")
    trials: int | None = option(None, "episodes per individual per real evaluation, >= 1 (default: Table 3)")
    sync_period: int | None = option(
        None, "copy the RL actor into the population every this many generations, >= 1 (default: Table 3)"
    )
    mutation_prob: float = option(
        TABLE2.mutation_prob, "probability that a non-elite is mutated, in [0, 1] (Table 2: 0.9)"
    )
    layer_norm: bool = option(True, "LayerNorm in the actor's hidden layers (authors' code: true)")
    critic: str | None = option(
        None,
        "critic: authors (state and action embedded apart, 200 + 200, ELU, then 300 + LayerNorm, ELU: the authors' code, Table 6's FLOPs) or text (concat(s, a) -> 400 -> 300, ELU: Section 5.2) (default: authors for the ERL and PDERL families, text for CEM-RL)",
    )
    buffer_size: int = option(TABLE2.buffer_size, "replay buffer capacity, >= batch_size (Table 2: 1e6)")
    batch_size: int | None = option(None, "RL batch size, >= 1 (default: Table 2's 128; CEM-RL 100)")
    actor_lr: float | None = option(None, "RL actor learning rate, > 0 (default: Table 2's 5e-5; CEM-RL 1e-3)")
    critic_lr: float | None = option(None, "critic learning rate, > 0 (default: Table 2's 5e-4; CEM-RL 1e-3)")
    gamma: float = option(TABLE2.gamma, "discount in (0, 1] (Table 2: 0.99)")
    tau: float | None = option(
        None, "target-network soft-update weight in (0, 1] (default: Table 2's 0.001; CEM-RL 0.005)"
    )
    updates_per_frame: float = option(TABLE2.updates_per_frame, "gradient updates per collected frame, >= 0 (ERL: 1)")
    learning_starts: int | None = option(
        None,
        "no updates until the buffer holds more transitions than this, >= 0 (default: ERL's 5 * 128; CEM-RL 10000)",
    )
    test_episodes: int = option(TABLE2.test_episodes, "test episodes of the champion and RL actor, >= 1 (paper: 5)")
    eval_every: int = option(1, "run test episodes every this many generations, >= 1")
    logger: str = option("csv", "metric logger: csv, tensorboard, wandb or none")
    log_dir: str = option("runs", "parent folder of the run directory {env}__{algo}__{seed}__{time}")
    progress_bar: bool = option(True, "show a tqdm progress bar")
    checkpoint_every: str = option(
        "10min",
        "checkpoint period into RUN_DIR/checkpoints: N min (wall clock), N gen (generations) or off; a checkpoint is also written at the end and on SIGINT / SIGTERM (resume with resume=RUN_DIR)",
    )
    threads: int = option(1, "torch intra-op threads, >= 1 (1 is fastest for these small networks on 2 cores)")
    device: str = option(
        "cpu",
        "where the population, RL agent, replay buffer, surrogate and evolution run: cpu, cuda, cuda:N or auto (cuda when available, else cpu); the envs always run on the CPU, one observation/action transfer per step",
    )
    compile: bool = option(
        False, "torch.compile the DDPG update (ERL / PDERL families; first update compiles 1-2 min, cached)"
    )
    backend: str = field(
        default_factory=_default_backend,
        metadata={
            "help": "fast (the default where torchrl_sc.fast is installed: fused DDPG/TD3 updates, the surrogate's hand path, the population's batched matmuls; the same math, tested) or core (TorchRL losses, torch.vmap; the default where it is not, or with TORCHRL_SC_BACKEND=core)"
        },
    )
    native_kernels: bool = option(
        False,
        "with the fast backend: its C kernels too (built with the system C compiler on first use; docs/performance.md)",
    )
    sc: SCConfig = field(default_factory=SCConfig, metadata={"help": "SC settings, set as sc.NAME=value"})
    pderl: PDERLConfig = field(
        default_factory=PDERLConfig, metadata={"help": "PDERL settings, set as pderl.NAME=value"}
    )
    cem: CEMConfig = field(default_factory=CEMConfig, metadata={"help": "sep-CEM settings, set as cem.NAME=value"})
    td3: TD3Config = field(default_factory=TD3Config, metadata={"help": "TD3 settings, set as td3.NAME=value"})

    @property
    def family(self) -> str:
        """``"erl"``, ``"pderl"`` or ``"cem"``: whose defaults and Table 3 column apply."""
        algorithm = ALGORITHMS.get(self.algo)
        return algorithm.family if algorithm is not None else "erl"

    # ------------------------------------------------------------------ validation
    @property
    def validated(self) -> bool:
        """``True`` when :meth:`validate` passed on exactly these values (a field changed
        since, or a :func:`dataclasses.replace` copy, is not validated)."""
        return self.__dict__.get("_validated_as") == dataclasses.asdict(self)

    def validate(self, *, device_here: bool = True) -> TrainConfig:
        """Check every value; raise :class:`ConfigError` (one line) on the first bad one.
        Once per config: a config already :attr:`validated` is returned as it is.

        Each value is checked by its rule of :mod:`torchrl_sc.configs.checks`, the one the
        constructors that take it use too.

        Args:
            device_here: check that the ``device`` asked for exists in this process (CUDA
                available, ``cuda:N`` visible). ``False`` checks its spelling only, for a run
                that is placed elsewhere (a sweep's Ray task, checked again where it runs).
        """
        if self.validated:
            return self
        self._check_algo()
        self._check_training()
        self._check_device_and_backend(device_here)
        self._check_groups()
        self._check_env_and_logger()
        if device_here:  # a spelling-only check (a run placed elsewhere) is checked again there
            self.__dict__["_validated_as"] = dataclasses.asdict(self)
        return self

    # validate()'s steps, in the order a bad value is reported

    def _need(self, *names: str) -> None:
        for name in names:
            group, _, leaf = name.rpartition(".")
            owner = getattr(self, group) if group else self
            checks.check(name, getattr(owner, leaf))

    def _need_if_set(self, *names: str) -> None:  # None: resolved from the presets
        self._need(*(n for n in names if getattr(self, n) is not None))

    def _check_algo(self) -> None:
        if self.algo not in ALGORITHMS:
            low = str(self.algo).strip().lower()
            close = [a for a in ALGORITHMS if low and a.startswith(low)] or difflib.get_close_matches(
                low, list(ALGORITHMS), n=1
            )
            hint = f" (did you mean {' or '.join(repr(a) for a in close)}?)" if close else ""
            raise ConfigError(f"algo: must be one of {', '.join(ALGORITHMS)}, got {self.algo!r}{hint}")

    def _check_training(self) -> None:
        """The population, the RL settings and the run's bookkeeping (log folder, checkpoints)."""
        self._need("frames", "seed", "pop_size")
        self._need_if_set("elite_fraction", "trials", "sync_period")
        self._need("mutation_prob", "layer_norm")
        if self.critic is not None:
            checks.check_critic(self.critic, self.family)
        self._need_if_set("batch_size")
        checks.check_buffer_size(self.buffer_size, self.batch_size or FAMILY_DEFAULTS[self.family]["batch_size"])
        self._need_if_set("actor_lr", "critic_lr")
        self._need("gamma")
        self._need_if_set("tau")
        self._need("updates_per_frame")
        self._need_if_set("learning_starts")
        self._need("test_episodes", "eval_every", "logger", "log_dir")
        check_log_dir(self.log_dir)
        self._need("progress_bar")
        from torchrl_sc.checkpoint import CheckpointSchedule

        try:
            CheckpointSchedule(self.checkpoint_every)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        self._need("threads")

    def _check_device_and_backend(self, device_here: bool) -> None:
        # torch: once a config is checked for a run
        from torchrl_sc.devices import DEVICE_CHOICES, check_device_name, resolve_device

        if not isinstance(self.device, str):
            raise ConfigError(f"device: must be {DEVICE_CHOICES}, got {self.device!r}")
        try:
            resolve_device(self.device) if device_here else check_device_name(self.device)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        self._need("compile", "backend", "native_kernels")
        if self.native_kernels and self.backend != "fast":
            raise ConfigError(
                "native_kernels: the C kernels are part of the fast backend; use backend=fast or native_kernels=false"
            )
        if self.backend == "fast" and not backends.installed():
            raise ConfigError(
                "backend: must be fast or core, and fast needs torchrl_sc.fast, which is not installed here: use backend=core (a resumed run keeps its backend)"
            )

    def _check_groups(self) -> None:
        """``sc.``, ``pderl.``, ``cem.``, ``td3.``: each value, and the ranges that depend on another."""
        sc, surrogate = self.sc, self.algo.endswith(("-i", "-g"))
        self._need("sc.x", "sc.alpha")
        if self.algo.endswith("-i"):
            checks.check_candidate_count(sc.alpha, self.pop_size)
        self._need("sc.sigma", "sc.k")
        if surrogate:
            checks.check_k_within_buffer(sc.k, self.buffer_size)
        self._need("sc.elite_protection")
        if sc.candidates is not None:
            checks.check_candidates(sc.candidates, self.family)
        self._need("sc.min_real_buffer", "sc.perturb", "sc.track_accuracy")
        if surrogate:
            checks.check_min_real_buffer_within_buffer(sc.min_real_buffer, self.buffer_size)
        self._need(*(f"pderl.{f.name}" for f in fields(PDERLConfig)))
        self._need("cem.sigma_init", "cem.damp", "cem.damp_limit")
        if self.cem.parents is not None:
            checks.check_parents(self.cem.parents, self.pop_size)
        if self.cem.grad_actors is not None:
            checks.check_grad_actors(self.cem.grad_actors, self.pop_size)
        self._need("cem.elitism")
        self._need("td3.policy_noise", "td3.noise_clip", "td3.explore_sigma", "td3.policy_delay")

    def _check_env_and_logger(self) -> None:
        from torchrl_sc.envs.batched import check_env_id

        self._need("env")
        try:
            check_env_id(self.env, known=SUPPORTED_ENVS)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        if self.logger in ("tensorboard", "wandb"):
            import importlib.util

            package = self.logger  # the extra and the package share the logger's name
            if importlib.util.find_spec(package) is None:
                raise ConfigError(
                    f"logger: {self.logger} needs the '{package}' package (pip install 'torchrl_sc[{package}]'); use csv or none"
                )

    @property
    def torch_device(self) -> torch.device:
        """:attr:`device` as a :class:`torch.device` (``auto`` resolved:
        :func:`~torchrl_sc.devices.resolve_device`)."""
        from torchrl_sc.devices import resolve_device

        return resolve_device(self.device)

    def resolved(self, *, device_here: bool = True) -> TrainConfig:
        """A copy with the env-dependent defaults (Table 3) filled in and ``device="auto"``
        resolved to the device it picks (so ``config.json`` records where the run ran).

        Args:
            device_here: resolve ``device`` in this process; ``False`` keeps it as given (a
                run placed elsewhere resolves it where it runs, as :meth:`validate`).
        """
        family = self.family
        preset = env_preset(self.env, "erl" if family == "cem" else family)  # type: ignore[arg-type]
        if family == "cem":
            # CEM-RL has no Table 3 row: one episode per individual, no elites, no sync.
            preset = dataclasses.replace(preset, trials=1, candidates="distribution")
        sc = dataclasses.replace(self.sc, candidates=self.sc.candidates or preset.candidates)
        shared = {k: (v if getattr(self, k) is None else getattr(self, k)) for k, v in FAMILY_DEFAULTS[family].items()}
        cem = dataclasses.replace(
            self.cem,
            parents=self.cem.parents if self.cem.parents is not None else self.pop_size // 2,
            grad_actors=self.cem.grad_actors if self.cem.grad_actors is not None else self.pop_size // 2,
        )
        from torchrl_sc.devices import resolve_device

        out = dataclasses.replace(
            self,
            device=str(resolve_device(self.device)) if device_here else self.device,
            sc=sc,
            cem=cem,
            **shared,
            critic=self.critic or ("text" if family == "cem" else "authors"),
            elite_fraction=preset.elite_fraction if self.elite_fraction is None else self.elite_fraction,
            trials=preset.trials if self.trials is None else self.trials,
            sync_period=preset.sync_period if self.sync_period is None else self.sync_period,
        )
        if self.validated and device_here:  # the presets' values are valid (tests/test_checks.py)
            out.__dict__["_validated_as"] = dataclasses.asdict(out)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Every field, the option groups as nested dicts (``config.json``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The config :meth:`to_dict` wrote (``config.json`` of a run folder).

        Raises:
            ConfigError: an option this version does not know.

        Examples:
            >>> cfg = TrainConfig(frames=5000, sc=SCConfig(x=0.2))
            >>> TrainConfig.from_dict(cfg.to_dict()) == cfg
            True
        """
        if not isinstance(data, dict):
            raise ConfigError(f"config: must be a mapping of options, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known - ({"fast"} if "backend" not in data else set()))
        if unknown:
            raise ConfigError(f"config: unknown option {unknown[0]!r} (written by another version?)")
        values = dict(data)
        if "fast" in values and "backend" not in values:  # a run folder of an earlier version
            old = values.pop("fast")
            values["backend"] = "core" if old is False else "fast" if old is True else backends.default()
        for group, kind in NESTED.items():
            if group in values:
                sub = values[group]
                names = {f.name for f in fields(kind)}
                if not isinstance(sub, dict) or set(sub) - names:
                    raise ConfigError(f"config: {group} has unknown options {sorted(set(sub) - names)}")
                values[group] = kind(**sub)
        return cls(**values)

    @classmethod
    def help_lines(cls) -> list[str]:
        """``name (type, default): help`` for every option (used by ``--help``)."""
        lines = []
        for f in fields(cls):
            if f.name in NESTED:
                for g in fields(NESTED[f.name]):
                    lines.append(f"  {f.name + '.' + g.name + '=' + str(g.default):<26} {g.metadata['help']}")
                continue
            default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
            lines.append(f"  {f.name + '=' + str(default):<26} {f.metadata['help']}")
        return lines
