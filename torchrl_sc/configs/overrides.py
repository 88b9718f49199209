"""``key=value`` overrides of a :class:`~torchrl_sc.configs.train.TrainConfig` (TorchRL
sota-implementations / Hydra style)."""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import fields
from typing import Any

from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.options import NESTED
from torchrl_sc.configs.train import TrainConfig

__all__ = ["parse_overrides"]

_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}
# options of earlier versions and what replaced them (for the unknown-option error, not an alias)
_RENAMED = {"fast": "backend=fast or backend=core"}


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
        if key in _RENAMED:
            raise ConfigError(f"unknown option {key!r}; use {_RENAMED[key]} (torchrl-sc --help lists every option)")
        if key not in by_name:
            valid = list(by_name) + [f"{grp}.{n}" for grp, names in nested_by_name.items() for n in names]
            close = difflib.get_close_matches(key, valid, n=1, cutoff=0.6)
            if close:
                raise ConfigError(
                    f"unknown option {key!r}; did you mean {close[0]!r}? (torchrl-sc --help lists every option)"
                )
            raise ConfigError(f"unknown option {key!r}; valid options: {', '.join(valid)}")
        f = by_name[key]
        updates[key] = _parse_value(key, text.strip(), f.default, str(f.type))
    for group, values in nested_updates.items():
        if values:
            updates[group] = dataclasses.replace(getattr(cfg, group), **values)
    return dataclasses.replace(cfg, **updates)
