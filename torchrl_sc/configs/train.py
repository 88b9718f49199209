"""The typed configuration of a training run, its validation and ``key=value`` overrides.

Every value is checked by :meth:`TrainConfig.validate` before any work starts; a bad value
raises :class:`ConfigError` whose message is one line naming the parameter and the accepted
range. Defaults that depend on the environment (Table 3) are ``None`` here and resolved by
:meth:`TrainConfig.resolved` from :mod:`torchrl_sc.configs.presets`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import Any, Literal, get_args

from torchrl_sc.configs.presets import CEMRL, SUPPORTED_ENVS, TABLE2, env_preset

__all__ = [
    "ALGOS",
    "FAMILY",
    "CEMConfig",
    "ConfigError",
    "PDERLConfig",
    "SCConfig",
    "TD3Config",
    "TrainConfig",
    "parse_overrides",
]

ALGOS: dict[str, str] = {
    "serl-i": "SERL-I: ERL + individual-based control, Alg. 3 (Wang et al., 2022)",
    "serl-g": "SERL-G: ERL + generation-based control, Alg. 2 (Wang et al., 2022)",
    "erl": "ERL: SSNE genetic algorithm + DDPG (Khadka & Tumer, NeurIPS 2018)",
    "ddpg": "DDPG alone (Lillicrap et al., ICLR 2016), the paper's RL baseline",
    "ga": "the ERL genetic algorithm alone, the paper's EA baseline",
    "spderl-i": "SPDERL-I: PDERL + individual-based control (Wang et al., 2022, Section 5)",
    "spderl-g": "SPDERL-G: PDERL + generation-based control (Wang et al., 2022, Section 5)",
    "pderl": "PDERL: distillation crossover + proximal mutation + DDPG (Bodnar et al., AAAI 2020)",
    "scemrl-i": "SCEM-RL-I: CEM-RL + individual-based control (Wang et al., 2022, Appendix D)",
    "scemrl-g": "SCEM-RL-G: CEM-RL + generation-based control (Wang et al., 2022, Appendix D)",
    "cemrl": "CEM-RL: sep-CEM + TD3, half the population takes gradient steps (Pourchot & Sigaud, ICLR 2019)",
    "td3": "TD3 alone (Fujimoto et al., ICML 2018), CEM-RL's RL baseline",
    "cem": "sep-CEM alone (CEM-RL's EA baseline)",
}
# Which hyperparameter family (Table 3 column / reference code) each algorithm uses.
FAMILY: dict[str, str] = {
    "serl-i": "erl",
    "serl-g": "erl",
    "erl": "erl",
    "ddpg": "erl",
    "ga": "erl",
    "spderl-i": "pderl",
    "spderl-g": "pderl",
    "pderl": "pderl",
    "scemrl-i": "cem",
    "scemrl-g": "cem",
    "cemrl": "cem",
    "td3": "cem",
    "cem": "cem",
}
# Family-dependent defaults of the shared RL settings (Table 2 for ERL / PDERL, CEM-RL's
# es_grad.py for the CEM family).
FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "erl": {
        "actor_lr": TABLE2.actor_lr,
        "critic_lr": TABLE2.critic_lr,
        "tau": TABLE2.tau,
        "batch_size": TABLE2.batch_size,
        "learning_starts": TABLE2.learning_starts,
    },
    "cem": {
        "actor_lr": CEMRL.actor_lr,
        "critic_lr": CEMRL.critic_lr,
        "tau": CEMRL.tau,
        "batch_size": CEMRL.batch_size,
        "learning_starts": CEMRL.learning_starts,
    },
}
FAMILY_DEFAULTS["pderl"] = FAMILY_DEFAULTS["erl"]
LoggerName = Literal["csv", "tensorboard", "wandb", "none"]


class ConfigError(ValueError):
    """A configuration value is invalid (the message is one line naming the option and
    the accepted range).

    Examples:
        >>> try:
        ...     TrainConfig(frames=0).validate()
        ... except ConfigError as err:
        ...     print(err)
        frames: must be an integer > 0, got 0
    """


def _f(default: Any, help: str, **kw: Any) -> Any:
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class SCConfig:
    """Surrogate-assisted Controller settings (Section 5.2); used by the S-variants.

    Examples:
        >>> sc = SCConfig()
        >>> sc.x, sc.alpha, sc.sigma, sc.k
        (0.6, 1.0, 0.01, 50000)
    """

    x: float = _f(TABLE2.gc_x, "GC: probability of a surrogate-ranked generation, in [0, 1) (paper: 0.6)")
    alpha: float = _f(
        TABLE2.ic_alpha,
        "IC: candidates per generation = int(alpha * pop_size), > 0 with int(alpha * pop_size) >= 1 (paper: 1.0)",
    )
    sigma: float = _f(TABLE2.ic_sigma, "IC: std of the candidates' Gaussian perturbation, > 0 (paper: 0.01)")
    k: int = _f(TABLE2.eval_memory_k, "evaluation memory: the k newest replay states, >= 1 (paper: 50000)")
    elite_protection: bool = _f(True, "keep the best actor of the latest real evaluation (Section 4.2.3)")
    candidates: str | None = _f(
        None,
        "IC candidates: rl (perturb the RL actor), best (perturb the best actor) or distribution (sample the CEM distribution); default: distribution for CEM-RL, best on Swimmer (Appendix B), else rl",
    )
    min_real_buffer: int = _f(
        TABLE2.min_real_buffer,
        "real evaluation while the buffer holds at most this many transitions, >= 0 (authors' code: 1000)",
    )
    perturb: str = _f(
        "linear",
        "IC: parameters the candidates' noise perturbs: linear (Linear weights and biases, the authors' SERL-I) or all (LayerNorm too)",
    )
    track_accuracy: bool = _f(
        True,
        "score what is evaluated for real with the surrogate too, for sc/spearman (Eq. 6); timed apart as time/accuracy, not part of SC's cost",
    )


@dataclass
class PDERLConfig:
    """PDERL operator settings (Table 2, PDERL rows); used by pderl / spderl-g / spderl-i."""

    memory: int = _f(
        TABLE2.genetic_memory_size, "genetic memory: newest states kept per individual, >= 2 (Table 2: 8000)"
    )
    distill_epochs: int = _f(TABLE2.distillation_epochs, "distillation crossover epochs, >= 1 (Table 2: 12)")
    distill_batch: int = _f(TABLE2.crossover_batch_size, "distillation crossover batch size, >= 1 (Table 2: 128)")
    distill_lr: float = _f(TABLE2.genetic_actor_lr, "genetic actor (distillation) learning rate, > 0 (Table 2: 1e-3)")
    mutation_batch: int = _f(TABLE2.mutation_batch_size, "proximal mutation batch of own states, >= 1 (Table 2: 256)")
    mutation_mag: float = _f(0.05, "proximal mutation magnitude, > 0 (PDERL: 0.05)")


@dataclass
class CEMConfig:
    """sep-CEM settings (CEM-RL's es_grad.py); used by cemrl / scemrl-g / scemrl-i / cem."""

    sigma_init: float = _f(CEMRL.sigma_init, "initial variance of every parameter, > 0 (CEM-RL: 1e-3)")
    damp: float = _f(CEMRL.damp, "initial variance noise, decays towards damp_limit, > 0 (CEM-RL: 1e-3)")
    damp_limit: float = _f(CEMRL.damp_limit, "floor of the variance noise, > 0 (CEM-RL: 1e-5)")
    parents: int | None = _f(None, "parents of the CEM update, in [1, pop_size] (default: pop_size // 2)")
    grad_actors: int | None = _f(
        None,
        "population members that take TD3 gradient steps each generation, in [0, pop_size) (default: pop_size // 2)",
    )
    elitism: bool = _f(False, "the last sample is the previous best solution (CEM-RL option, off)")


@dataclass
class TD3Config:
    """TD3 settings (CEM-RL / TD3 defaults); used by the CEM family and td3."""

    policy_noise: float = _f(CEMRL.policy_noise, "target policy smoothing noise std, >= 0 (TD3: 0.2)")
    noise_clip: float = _f(CEMRL.noise_clip, "target policy smoothing noise clip, >= 0 (TD3: 0.5)")
    policy_delay: int = _f(CEMRL.policy_delay, "actor and target update every this many critic updates, >= 1 (TD3: 2)")
    explore_sigma: float = _f(CEMRL.explore_sigma, "td3 exploration noise std, >= 0 (TD3: 0.1)")


NESTED = {"sc": SCConfig, "pderl": PDERLConfig, "cem": CEMConfig, "td3": TD3Config}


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
    threads: int = _f(1, "torch intra-op threads, >= 1 (1 is fastest for these small networks on 2 cores)")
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

        need(self.algo in ALGOS, "algo", "one of " + ", ".join(ALGOS))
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
        need(isinstance(self.progress_bar, bool), "progress_bar", "true or false")
        need(is_int(self.threads) and self.threads >= 1, "threads", "an integer >= 1")
        need(isinstance(self.compile, bool), "compile", "true or false")
        need(self.fast is None or isinstance(self.fast, bool), "fast", "true, false or None")
        need(isinstance(self.native_kernels, bool), "native_kernels", "true or false")
        if self.fast or self.native_kernels:
            import importlib.util

            if importlib.util.find_spec("torchrl_sc.fast") is None:
                raise ConfigError("fast: the optional backend torchrl_sc.fast is not installed; use fast=false")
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

    def resolved(self) -> TrainConfig:
        """A copy with the env-dependent defaults (Table 3) filled in."""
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
            sc=sc,
            cem=cem,
            **shared,
            critic=self.critic or ("text" if family == "cem" else "authors"),
            elite_fraction=preset.elite_fraction if self.elite_fraction is None else self.elite_fraction,
            trials=preset.trials if self.trials is None else self.trials,
            sync_period=preset.sync_period if self.sync_period is None else self.sync_period,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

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


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _parse_value(name: str, text: str, default: Any, annotation: str) -> Any:
    if text.lower() in ("none", "null") and "None" in annotation:
        return None
    try:
        if "bool" in annotation:
            low = text.lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise ValueError
        if "int" in annotation and "float" not in annotation:
            value = float(text)
            if not value.is_integer():
                raise ValueError
            return int(value)
        if "float" in annotation:
            return float(text)
    except ValueError:
        kind = (
            "true or false"
            if "bool" in annotation
            else ("an integer" if "int" in annotation and "float" not in annotation else "a number")
        )
        raise ConfigError(f"{name}: must be {kind}, got {text!r}") from None
    return text


def parse_overrides(args: list[str], base: TrainConfig | None = None) -> TrainConfig:
    """Apply ``key=value`` overrides (TorchRL sota-implementations / Hydra style).

    Examples:
        >>> parse_overrides(["frames=5000", "env=Swimmer-v5"]).frames
        5000
    """
    cfg = base or TrainConfig()
    by_name = {f.name: f for f in fields(TrainConfig) if f.name not in NESTED}
    nested_by_name = {group: {f.name: f for f in fields(kind)} for group, kind in NESTED.items()}
    updates: dict[str, Any] = {}
    nested_updates: dict[str, dict[str, Any]] = {group: {} for group in NESTED}
    for arg in args:
        if "=" not in arg:
            raise ConfigError(f"override {arg!r}: expected key=value (see torchrl-sc --help)")
        key, text = arg.split("=", 1)
        key = key.strip().lstrip("+")
        group, _, sub = key.partition(".")
        if sub and group in nested_by_name and sub in nested_by_name[group]:
            g = nested_by_name[group][sub]
            nested_updates[group][g.name] = _parse_value(key, text.strip(), g.default, str(g.type))
            continue
        if key not in by_name:
            valid = list(by_name) + [f"{grp}.{n}" for grp, names in nested_by_name.items() for n in names]
            raise ConfigError(f"unknown option {key!r}; valid options: {', '.join(valid)}")
        f = by_name[key]
        updates[key] = _parse_value(key, text.strip(), f.default, str(f.type))
    for group, values in nested_updates.items():
        if values:
            updates[group] = dataclasses.replace(getattr(cfg, group), **values)
    return dataclasses.replace(cfg, **updates)
