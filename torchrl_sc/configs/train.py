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
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_args

import torch

from torchrl_sc.configs.options import (
    ALGOS,
    FAMILY,
    FAMILY_DEFAULTS,
    NESTED,
    CEMConfig,
    ConfigError,
    LoggerName,
    PDERLConfig,
    SCConfig,
    TD3Config,
    _f,
)
from torchrl_sc.configs.presets import SUPPORTED_ENVS, TABLE2, env_preset
from torchrl_sc.devices import DEVICE_CHOICES, resolve_device

__all__ = [
    "ALGOS",
    "FAMILY",
    "NESTED",
    "CEMConfig",
    "ConfigError",
    "PDERLConfig",
    "SCConfig",
    "TD3Config",
    "TrainConfig",
]


def _fast_backend_installed() -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec("torchrl_sc.fast") is not None
    except ModuleNotFoundError:  # a finder that hides it (the test suite's TORCHRL_SC_FAST=0)
        return False


def _check_log_dir(log_dir: str) -> None:
    """``log_dir`` must be a writable folder, or creatable in one; reads only."""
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

    algo: str = _f("serl-i", "algorithm: " + ", ".join(ALGOS))
    env: str = _f(
        "Hopper-v5", "gymnasium id with a continuous action space (presets: " + ", ".join(SUPPORTED_ENVS) + ")"
    )
    frames: int = _f(
        20_000, "training-frame budget (population + RL exploration episodes; test episodes excluded), > 0"
    )
    seed: int = _f(0, "random seed, >= 0")
    pop_size: int = _f(TABLE2.population_size, "population size n, >= 2 (Table 2: 10)")
    elite_fraction: float | None = _f(None, "elite fraction in (0, 1) (default: Table 3 for the env)")
    trials: int | None = _f(None, "episodes per individual per real evaluation, >= 1 (default: Table 3)")
    sync_period: int | None = _f(
        None, "copy the RL actor into the population every this many generations, >= 1 (default: Table 3)"
    )
    mutation_prob: float = _f(TABLE2.mutation_prob, "probability that a non-elite is mutated, in [0, 1] (Table 2: 0.9)")
    layer_norm: bool = _f(True, "LayerNorm in the actor's hidden layers (authors' code: true)")
    critic: str | None = _f(
        None,
        "critic: authors (state and action embedded apart, 200 + 200, ELU, then 300 + LayerNorm, ELU: the authors' code, Table 6's FLOPs) or text (concat(s, a) -> 400 -> 300, ELU: Section 5.2) (default: authors for the ERL and PDERL families, text for CEM-RL)",
    )
    buffer_size: int = _f(TABLE2.buffer_size, "replay buffer capacity, >= batch_size (Table 2: 1e6)")
    batch_size: int | None = _f(None, "RL batch size, >= 1 (default: Table 2's 128; CEM-RL 100)")
    actor_lr: float | None = _f(None, "RL actor learning rate, > 0 (default: Table 2's 5e-5; CEM-RL 1e-3)")
    critic_lr: float | None = _f(None, "critic learning rate, > 0 (default: Table 2's 5e-4; CEM-RL 1e-3)")
    gamma: float = _f(TABLE2.gamma, "discount in (0, 1] (Table 2: 0.99)")
    tau: float | None = _f(None, "target-network soft-update weight in (0, 1] (default: Table 2's 0.001; CEM-RL 0.005)")
    updates_per_frame: float = _f(1.0, "gradient updates per collected frame, >= 0 (ERL: 1)")
    learning_starts: int | None = _f(
        None,
        "no updates until the buffer holds more transitions than this, >= 0 (default: ERL's 5 * 128; CEM-RL 10000)",
    )
    test_episodes: int = _f(TABLE2.test_episodes, "test episodes of the champion and RL actor, >= 1 (paper: 5)")
    eval_every: int = _f(1, "run test episodes every this many generations, >= 1")
    logger: str = _f("csv", "metric logger: csv, tensorboard, wandb or none")
    log_dir: str = _f("runs", "parent folder of the run directory {env}__{algo}__{seed}__{time}")
    progress_bar: bool = _f(True, "show a tqdm progress bar")
    checkpoint_every: str = _f(
        "10min",
        "checkpoint period into RUN_DIR/checkpoints: N min (wall clock), N gen (generations) or off; a checkpoint is also written at the end and on SIGINT / SIGTERM (resume with resume=RUN_DIR)",
    )
    threads: int = _f(1, "torch intra-op threads, >= 1 (1 is fastest for these small networks on 2 cores)")
    device: str = _f(
        "cpu",
        "where the population, RL agent, replay buffer, surrogate and evolution run: cpu, cuda, cuda:N or auto (cuda when available, else cpu); the envs always run on the CPU, one observation/action transfer per step",
    )
    compile: bool = _f(
        False, "torch.compile the DDPG update (ERL / PDERL families; first update compiles 1-2 min, cached)"
    )
    fast: bool | None = _f(
        None,
        "the optional fast backend (torchrl_sc.fast: fused DDPG/TD3 updates, the surrogate's hand path, the population's batched matmuls; the same math, tested): true, false, or None (default) to use it when it is installed",
    )
    native_kernels: bool = _f(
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
        return FAMILY.get(self.algo, "erl")

    # ------------------------------------------------------------------ validation
    def validate(self) -> TrainConfig:
        """Check every value; raise :class:`ConfigError` (one line) on the first bad one."""
        from torchrl_sc.envs.batched import check_env_id

        def need(ok: bool, name: str, accepted: str) -> None:
            if not ok:
                raise ConfigError(f"{name}: must be {accepted}, got {getattr(self, name)!r}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        if self.algo not in ALGOS:
            low = str(self.algo).strip().lower()
            close = [a for a in ALGOS if low and a.startswith(low)] or difflib.get_close_matches(low, list(ALGOS), n=1)
            hint = f" (did you mean {' or '.join(repr(a) for a in close)}?)" if close else ""
            raise ConfigError(f"algo: must be one of {', '.join(ALGOS)}, got {self.algo!r}{hint}")
        need(is_int(self.frames) and self.frames > 0, "frames", "an integer > 0")
        need(is_int(self.seed) and self.seed >= 0, "seed", "an integer >= 0")
        need(is_int(self.pop_size) and self.pop_size >= 2, "pop_size", "an integer >= 2")
        if self.elite_fraction is not None:
            need(is_num(self.elite_fraction) and 0 < self.elite_fraction < 1, "elite_fraction", "a number in (0, 1)")
        if self.trials is not None:
            need(is_int(self.trials) and self.trials >= 1, "trials", "an integer >= 1")
        if self.sync_period is not None:
            need(is_int(self.sync_period) and self.sync_period >= 1, "sync_period", "an integer >= 1")
        need(is_num(self.mutation_prob) and 0 <= self.mutation_prob <= 1, "mutation_prob", "a number in [0, 1]")
        need(isinstance(self.layer_norm, bool), "layer_norm", "true or false")
        if self.family == "cem":
            need(self.critic in (None, "text"), "critic", "text for the CEM-RL family (TD3's twin critics)")
        else:
            need(self.critic in (None, "authors", "text"), "critic", "authors or text")
        if self.batch_size is not None:
            need(is_int(self.batch_size) and self.batch_size >= 1, "batch_size", "an integer >= 1")
        batch = self.batch_size or FAMILY_DEFAULTS[self.family]["batch_size"]
        need(
            is_int(self.buffer_size) and self.buffer_size >= batch, "buffer_size", f"an integer >= batch_size ({batch})"
        )
        for name in ("actor_lr", "critic_lr"):
            if getattr(self, name) is not None:
                need(is_num(getattr(self, name)) and getattr(self, name) > 0, name, "a number > 0")
        need(is_num(self.gamma) and 0 < self.gamma <= 1, "gamma", "a number in (0, 1]")
        if self.tau is not None:
            need(is_num(self.tau) and 0 < self.tau <= 1, "tau", "a number in (0, 1]")
        need(is_num(self.updates_per_frame) and self.updates_per_frame >= 0, "updates_per_frame", "a number >= 0")
        if self.learning_starts is not None:
            need(is_int(self.learning_starts) and self.learning_starts >= 0, "learning_starts", "an integer >= 0")
        need(is_int(self.test_episodes) and self.test_episodes >= 1, "test_episodes", "an integer >= 1")
        need(is_int(self.eval_every) and self.eval_every >= 1, "eval_every", "an integer >= 1")
        need(self.logger in get_args(LoggerName), "logger", "one of csv, tensorboard, wandb, none")
        need(isinstance(self.log_dir, str) and bool(self.log_dir), "log_dir", "a non-empty path")
        _check_log_dir(self.log_dir)
        need(isinstance(self.progress_bar, bool), "progress_bar", "true or false")
        from torchrl_sc.checkpoint import CheckpointSchedule

        try:
            CheckpointSchedule(self.checkpoint_every)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        need(is_int(self.threads) and self.threads >= 1, "threads", "an integer >= 1")
        need(isinstance(self.device, str), "device", DEVICE_CHOICES)
        try:
            resolve_device(self.device)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        need(isinstance(self.compile, bool), "compile", "true or false")
        need(self.fast is None or isinstance(self.fast, bool), "fast", "true, false or None")
        need(isinstance(self.native_kernels, bool), "native_kernels", "true or false")
        if (self.fast or self.native_kernels) and not _fast_backend_installed():
            raise ConfigError(
                "fast: the optional backend torchrl_sc.fast is not installed; use fast=false (a resumed run keeps its backend)"
            )
        sc = self.sc

        def need_sc(ok: bool, name: str, accepted: str) -> None:
            if not ok:
                raise ConfigError(f"sc.{name}: must be {accepted}, got {getattr(sc, name)!r}")

        need_sc(is_num(sc.x) and 0 <= sc.x < 1, "x", "a number in [0, 1)")
        need_sc(is_num(sc.alpha) and sc.alpha > 0, "alpha", "a number > 0")
        if self.algo.endswith("-i") and is_int(self.pop_size):
            need_sc(
                int(sc.alpha * self.pop_size) >= 1,
                "alpha",
                f"a number with int(alpha * pop_size) >= 1 (pop_size={self.pop_size})",
            )
        need_sc(is_num(sc.sigma) and sc.sigma > 0, "sigma", "a number > 0")
        need_sc(is_int(sc.k) and sc.k >= 1, "k", "an integer >= 1")
        if self.algo.endswith(("-i", "-g")) and is_int(self.buffer_size):
            # the evaluation memory holds the newest k states of the buffer: it never grows past it
            need_sc(sc.k <= self.buffer_size, "k", f"an integer <= buffer_size ({self.buffer_size})")
        need_sc(isinstance(sc.elite_protection, bool), "elite_protection", "true or false")
        if self.family == "cem":
            need_sc(sc.candidates in (None, "rl", "distribution"), "candidates", "rl or distribution (CEM-RL)")
        else:
            need_sc(sc.candidates in (None, "rl", "best"), "candidates", "rl or best")
        need_sc(is_int(sc.min_real_buffer) and sc.min_real_buffer >= 0, "min_real_buffer", "an integer >= 0")
        need_sc(sc.perturb in ("linear", "all"), "perturb", "linear or all")
        need_sc(isinstance(sc.track_accuracy, bool), "track_accuracy", "true or false")

        def need_in(group: str, ok: bool, name: str, accepted: str) -> None:
            if not ok:
                raise ConfigError(f"{group}.{name}: must be {accepted}, got {getattr(getattr(self, group), name)!r}")

        pd = self.pderl
        need_in("pderl", is_int(pd.memory) and pd.memory >= 2, "memory", "an integer >= 2")
        for name in ("distill_epochs", "distill_batch", "mutation_batch"):
            need_in("pderl", is_int(getattr(pd, name)) and getattr(pd, name) >= 1, name, "an integer >= 1")
        for name in ("distill_lr", "mutation_mag"):
            need_in("pderl", is_num(getattr(pd, name)) and getattr(pd, name) > 0, name, "a number > 0")
        cm = self.cem
        for name in ("sigma_init", "damp", "damp_limit"):
            need_in("cem", is_num(getattr(cm, name)) and getattr(cm, name) > 0, name, "a number > 0")
        if cm.parents is not None:
            need_in(
                "cem",
                is_int(cm.parents) and 1 <= cm.parents <= self.pop_size,
                "parents",
                f"an integer in [1, pop_size={self.pop_size}]",
            )
        if cm.grad_actors is not None:
            need_in(
                "cem",
                is_int(cm.grad_actors) and 0 <= cm.grad_actors < self.pop_size,
                "grad_actors",
                f"an integer in [0, pop_size={self.pop_size})",
            )
        need_in("cem", isinstance(cm.elitism, bool), "elitism", "true or false")
        t3 = self.td3
        for name in ("policy_noise", "noise_clip", "explore_sigma"):
            need_in("td3", is_num(getattr(t3, name)) and getattr(t3, name) >= 0, name, "a number >= 0")
        need_in("td3", is_int(t3.policy_delay) and t3.policy_delay >= 1, "policy_delay", "an integer >= 1")
        need(isinstance(self.env, str) and bool(self.env), "env", "a gymnasium id")
        try:
            check_env_id(self.env)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        if self.logger in ("tensorboard", "wandb"):
            import importlib.util

            package = self.logger  # the extra and the package share the logger's name
            if importlib.util.find_spec(package) is None:
                raise ConfigError(
                    f"logger: {self.logger} needs the '{package}' package (pip install 'torchrl_sc[{package}]'); use csv or none"
                )
        return self

    @property
    def torch_device(self) -> torch.device:
        """:attr:`device` as a :class:`torch.device` (``auto`` resolved:
        :func:`~torchrl_sc.devices.resolve_device`)."""
        return resolve_device(self.device)

    def resolved(self) -> TrainConfig:
        """A copy with the env-dependent defaults (Table 3) filled in and ``device="auto"``
        resolved to the device it picks (so ``config.json`` records where the run ran)."""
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
        return dataclasses.replace(
            self,
            device=str(resolve_device(self.device)),
            sc=sc,
            cem=cem,
            **shared,
            critic=self.critic or ("text" if family == "cem" else "authors"),
            elite_fraction=preset.elite_fraction if self.elite_fraction is None else self.elite_fraction,
            trials=preset.trials if self.trials is None else self.trials,
            sync_period=preset.sync_period if self.sync_period is None else self.sync_period,
            # recorded as decided, so a resumed run uses the same backend (or says it cannot)
            fast=self.fast if self.fast is not None else _fast_backend_installed(),
        )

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
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"config: unknown option {unknown[0]!r} (written by another version?)")
        values = dict(data)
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
            lines.append(f"  {f.name + '=' + str(f.default):<26} {f.metadata['help']}")
        return lines
