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

from torchrl_sc.configs.presets import SUPPORTED_ENVS, TABLE2, env_preset

__all__ = ["TrainConfig", "SCConfig", "ConfigError", "ALGOS", "parse_overrides"]

Algo = Literal["erl", "ddpg", "ga"]
ALGOS: dict[str, str] = {
    "serl-i": "SERL-I: ERL + individual-based control, Alg. 3 (Wang et al., 2022)",
    "serl-g": "SERL-G: ERL + generation-based control, Alg. 2 (Wang et al., 2022)",
    "erl": "ERL: SSNE genetic algorithm + DDPG (Khadka & Tumer, NeurIPS 2018)",
    "ddpg": "DDPG alone (Lillicrap et al., ICLR 2016), the paper's RL baseline",
    "ga": "the ERL genetic algorithm alone, the paper's EA baseline",
}
LoggerName = Literal["csv", "tensorboard", "wandb", "none"]


class ConfigError(ValueError):
    """A configuration value is invalid (the message is one line)."""


def _f(default: Any, help: str, **kw: Any) -> Any:
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class SCConfig:
    """Surrogate-assisted Controller settings (Section 5.2); used by the S-variants."""

    x: float = _f(TABLE2.gc_x, "GC: probability of a surrogate-ranked generation, in [0, 1) (paper: 0.6)")
    alpha: float = _f(TABLE2.ic_alpha, "IC: candidates per generation = round(alpha * pop_size), > 0 (paper: 1.0)")
    sigma: float = _f(TABLE2.ic_sigma, "IC: std of the candidates' Gaussian perturbation, > 0 (paper: 0.01)")
    k: int = _f(TABLE2.eval_memory_k, "evaluation memory: the k newest replay states, >= 1 (paper: 50000)")
    elite_protection: bool = _f(True, "keep the best actor of the latest real evaluation (Section 4.2.3)")
    candidates: str | None = _f(None, "IC: perturb the rl actor or the best actor: rl or best (default: best on Swimmer, Appendix B, else rl)")
    min_real_buffer: int = _f(1_000, "real evaluation while the buffer holds at most this many transitions, >= 0 (authors' code: 1000)")


@dataclass
class TrainConfig:
    """One training run. Field docs are the CLI's ``--help``.

    Examples:
        >>> cfg = TrainConfig(env="Hopper-v5", frames=1000).resolved()
        >>> cfg.trials, cfg.elite_fraction
        (5, 0.3)
    """

    algo: str = _f("serl-i", "algorithm: " + ", ".join(ALGOS))
    env: str = _f("Hopper-v5", "gymnasium id with a continuous action space (presets: " + ", ".join(SUPPORTED_ENVS) + ")")
    frames: int = _f(20_000, "training-frame budget (population + RL exploration episodes; test episodes excluded), > 0")
    seed: int = _f(0, "random seed, >= 0")
    pop_size: int = _f(TABLE2.population_size, "population size n, >= 2 (Table 2: 10)")
    elite_fraction: float | None = _f(None, "elite fraction in (0, 1) (default: Table 3 for the env)")
    trials: int | None = _f(None, "episodes per individual per real evaluation, >= 1 (default: Table 3)")
    sync_period: int | None = _f(None, "copy the RL actor into the population every this many generations, >= 1 (default: Table 3)")
    mutation_prob: float = _f(TABLE2.mutation_prob, "probability that a non-elite is mutated, in [0, 1] (Table 2: 0.9)")
    layer_norm: bool = _f(True, "LayerNorm in the actor's hidden layers (authors' code: true)")
    buffer_size: int = _f(TABLE2.buffer_size, "replay buffer capacity, >= batch_size (Table 2: 1e6)")
    batch_size: int = _f(TABLE2.batch_size, "RL batch size, >= 1 (Table 2: 128)")
    actor_lr: float = _f(TABLE2.actor_lr, "RL actor learning rate, > 0 (Table 2: 5e-5)")
    critic_lr: float = _f(TABLE2.critic_lr, "critic learning rate, > 0 (Table 2: 5e-4)")
    gamma: float = _f(TABLE2.gamma, "discount in (0, 1] (Table 2: 0.99)")
    tau: float = _f(TABLE2.tau, "target-network soft-update weight in (0, 1] (Table 2: 0.001)")
    updates_per_frame: float = _f(1.0, "gradient updates per collected frame, >= 0 (ERL: 1)")
    learning_starts: int = _f(TABLE2.learning_starts, "no updates until the buffer holds more transitions than this, >= 0 (ERL: 5 * 128)")
    test_episodes: int = _f(5, "test episodes of the champion and RL actor, >= 1 (paper: 5)")
    eval_every: int = _f(1, "run test episodes every this many generations, >= 1")
    logger: str = _f("csv", "metric logger: csv, tensorboard, wandb or none")
    log_dir: str = _f("runs", "parent folder of the run directory {env}__{algo}__{seed}__{time}")
    progress_bar: bool = _f(True, "show a tqdm progress bar")
    threads: int = _f(1, "torch intra-op threads, >= 1 (1 is fastest for these small networks on 2 cores)")
    sc: SCConfig = field(default_factory=SCConfig, metadata={"help": "SC settings, set as sc.NAME=value"})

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
        need(is_int(self.batch_size) and self.batch_size >= 1, "batch_size", "an integer >= 1")
        need(is_int(self.buffer_size) and self.buffer_size >= self.batch_size, "buffer_size", f"an integer >= batch_size ({self.batch_size})")
        for name in ("actor_lr", "critic_lr"):
            need(is_num(getattr(self, name)) and getattr(self, name) > 0, name, "a number > 0")
        need(is_num(self.gamma) and 0 < self.gamma <= 1, "gamma", "a number in (0, 1]")
        need(is_num(self.tau) and 0 < self.tau <= 1, "tau", "a number in (0, 1]")
        need(is_num(self.updates_per_frame) and self.updates_per_frame >= 0, "updates_per_frame", "a number >= 0")
        need(is_int(self.learning_starts) and self.learning_starts >= 0, "learning_starts", "an integer >= 0")
        need(is_int(self.test_episodes) and self.test_episodes >= 1, "test_episodes", "an integer >= 1")
        need(is_int(self.eval_every) and self.eval_every >= 1, "eval_every", "an integer >= 1")
        need(self.logger in get_args(LoggerName), "logger", "one of csv, tensorboard, wandb, none")
        need(isinstance(self.log_dir, str) and bool(self.log_dir), "log_dir", "a non-empty path")
        need(isinstance(self.progress_bar, bool), "progress_bar", "true or false")
        need(is_int(self.threads) and self.threads >= 1, "threads", "an integer >= 1")
        sc = self.sc

        def need_sc(ok: bool, name: str, accepted: str) -> None:
            if not ok:
                raise ConfigError(f"sc.{name}: must be {accepted}, got {getattr(sc, name)!r}")

        need_sc(is_num(sc.x) and 0 <= sc.x < 1, "x", "a number in [0, 1)")
        need_sc(is_num(sc.alpha) and sc.alpha > 0, "alpha", "a number > 0")
        need_sc(is_num(sc.sigma) and sc.sigma > 0, "sigma", "a number > 0")
        need_sc(is_int(sc.k) and sc.k >= 1, "k", "an integer >= 1")
        need_sc(isinstance(sc.elite_protection, bool), "elite_protection", "true or false")
        need_sc(sc.candidates in (None, "rl", "best"), "candidates", "rl or best")
        need_sc(is_int(sc.min_real_buffer) and sc.min_real_buffer >= 0, "min_real_buffer", "an integer >= 0")
        need(isinstance(self.env, str) and bool(self.env), "env", "a gymnasium id")
        try:
            check_env_id(self.env)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        if self.logger in ("tensorboard", "wandb"):
            import importlib.util

            package = self.logger  # the extra and the package share the logger's name
            if importlib.util.find_spec(package) is None:
                raise ConfigError(f"logger: {self.logger} needs the '{package}' package (pip install 'torchrl_sc[{package}]'); use csv or none")
        return self

    def resolved(self) -> TrainConfig:
        """A copy with the env-dependent defaults (Table 3) filled in."""
        family = "erl"
        preset = env_preset(self.env, family)
        sc = dataclasses.replace(self.sc, candidates=self.sc.candidates or preset.candidates)
        return dataclasses.replace(
            self,
            sc=sc,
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
            if f.name == "sc":
                for g in fields(SCConfig):
                    lines.append(f"  {'sc.' + g.name + '=' + str(g.default):<26} {g.metadata['help']}")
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
        kind = "true or false" if "bool" in annotation else ("an integer" if "int" in annotation and "float" not in annotation else "a number")
        raise ConfigError(f"{name}: must be {kind}, got {text!r}") from None
    return text


def parse_overrides(args: list[str], base: TrainConfig | None = None) -> TrainConfig:
    """Apply ``key=value`` overrides (TorchRL sota-implementations / Hydra style).

    Examples:
        >>> parse_overrides(["frames=5000", "env=Swimmer-v5"]).frames
        5000
    """
    cfg = base or TrainConfig()
    by_name = {f.name: f for f in fields(TrainConfig) if f.name != "sc"}
    sc_by_name = {f.name: f for f in fields(SCConfig)}
    updates: dict[str, Any] = {}
    sc_updates: dict[str, Any] = {}
    for arg in args:
        if "=" not in arg:
            raise ConfigError(f"override {arg!r}: expected key=value (see torchrl-sc --help)")
        key, text = arg.split("=", 1)
        key = key.strip().lstrip("+")
        if key.startswith("sc.") and key[3:] in sc_by_name:
            g = sc_by_name[key[3:]]
            sc_updates[g.name] = _parse_value(key, text.strip(), g.default, str(g.type))
            continue
        if key not in by_name:
            valid = list(by_name) + [f"sc.{n}" for n in sc_by_name]
            raise ConfigError(f"unknown option {key!r}; valid options: {', '.join(valid)}")
        f = by_name[key]
        updates[key] = _parse_value(key, text.strip(), f.default, str(f.type))
    if sc_updates:
        updates["sc"] = dataclasses.replace(cfg.sc, **sc_updates)
    return dataclasses.replace(cfg, **updates)
