"""A sweep's own options (``workers=``, ``runner=``, ...; :data:`SWEEP_OPTIONS`) and how the
command line's ``key=value`` and ``key=a,b`` arguments are told apart from the train options."""

from __future__ import annotations

import importlib.util
from typing import Any

from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.lab.sweep.experiments import EXPERIMENTS

__all__ = ["RESERVED", "SWEEP_OPTIONS", "read_args"]

SWEEP_OPTIONS: dict[str, str] = {
    "experiment": "a named experiment (experiment=list shows them); the options below replace its values",
    "sweep_dir": "the sweep folder (default: sweeps/EXPERIMENT, or sweeps/grid without one)",
    "workers": "runs at a time with runner=local, >= 1 (default 1)",
    "runner": "local (subprocesses on this machine, default) or ray (one Ray task per run)",
    "address": "runner=ray: the Ray cluster to join (default: start a local instance)",
    "seeds": "seeds 0 .. N-1, N >= 1 (or seed=0,3,7); default: the experiment's, else 1",
    "refresh": "seconds between two progress tables, > 0 (default 30)",
    "retry_failed": "true: run failed / diverged runs again (from their checkpoint if any); default false",
}
# options a sweep sets itself for every run
RESERVED = {
    "log_dir": "the sweep sets each run's folder (use sweep_dir=)",
    "run_dir": "the sweep sets each run's folder (use sweep_dir=)",
    "resume": "a sweep resumes its unfinished runs by itself (run the same sweep command again)",
}


def _split(key: str, text: str) -> list[str]:
    values = [v.strip() for v in text.split(",")]
    if not text.strip() or any(not v for v in values):
        raise ConfigError(f"{key}: empty value in {text!r}; give key=value or key=a,b,c (comma-separated grid values)")
    if len(set(values)) != len(values):
        raise ConfigError(f"{key}: a value is listed twice in {text!r}")
    return values


def _sweep_option(key: str, text: str) -> Any:
    def bad(accepted: str) -> ConfigError:
        return ConfigError(f"{key}: must be {accepted}, got {text!r}")

    if key in ("workers", "seeds"):
        try:
            value = float(text)
        except ValueError:
            raise bad("an integer >= 1") from None
        if not value.is_integer() or value < 1:
            raise bad("an integer >= 1")
        return int(value)
    if key == "refresh":
        try:
            value = float(text)
        except ValueError:
            raise bad("a number of seconds > 0") from None
        if not value > 0 or value == float("inf"):
            raise bad("a number of seconds > 0")
        return value
    if key == "runner":
        if text not in ("local", "ray"):
            raise bad("local or ray")
        return text
    if key == "retry_failed":
        if text.lower() not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
            raise bad("true or false")
        return text.lower() in ("true", "1", "yes", "on")
    if key == "experiment":
        if text not in EXPERIMENTS:
            raise bad(f"one of {', '.join(EXPERIMENTS)} (experiment=list describes them)")
        return text
    if not text.strip():
        raise bad("a non-empty value")
    return text


def read_args(args: list[str]) -> tuple[dict[str, Any], dict[str, list[str]]]:
    """``(sweep options, train options)`` of ``torchrl-sc sweep``'s arguments: each sweep
    option parsed, each train option as its list of grid values (not checked yet).

    Raises:
        ConfigError: one line naming the bad option.

    Examples:
        >>> read_args(["workers=2", "algo=erl,serl-g"])
        ({'workers': 2}, {'algo': ['erl', 'serl-g']})
    """
    sweep: dict[str, Any] = {}
    train: dict[str, list[str]] = {}
    for arg in args:
        if "=" not in arg:
            raise ConfigError(f"sweep option {arg!r}: expected key=value or key=a,b (torchrl-sc sweep --help)")
        key, text = (s.strip() for s in arg.split("=", 1))
        key = key.lstrip("+")
        if key in sweep or key in train:
            raise ConfigError(f"{key}: given twice; list grid values once, comma-separated ({key}=a,b)")
        if key in RESERVED:
            raise ConfigError(f"{key}: not a sweep option: {RESERVED[key]}")
        if key in SWEEP_OPTIONS:
            sweep[key] = _sweep_option(key, text)
        else:
            train[key] = _split(key, text)
    if "seeds" in sweep and "seed" in train:
        raise ConfigError("seeds: give seeds=N or seed=a,b,c, not both")
    if "address" in sweep and sweep.get("runner", "local") != "ray":
        raise ConfigError(f"address: only with runner=ray, got address={sweep['address']!r}")
    if sweep.get("runner") == "ray" and importlib.util.find_spec("ray") is None:
        raise ConfigError("runner: ray needs the 'ray' package (pip install 'torchrl_sc[ray]'); use runner=local")
    return sweep, train
