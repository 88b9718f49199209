"""Markdown and number formatting shared by the report's sections."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from torchrl_sc.lab.report.runs import Group

__all__ = ["duration", "group_status", "millions", "num", "seeds_used", "slug", "table"]


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table.

    Examples:
        >>> print(table(["a", "b"], [[1, "x"]]))
        | a | b |
        |---|---|
        | 1 | x |
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in text)


def num(x: float | None, fmt: str = ".1f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def millions(x: float) -> str:
    """Millions of frames: 3 decimals (Table 5's), 3 significant digits below 0.01 M."""
    return f"{x:.3f}" if x >= 0.01 else f"{x:.3g}"


def duration(seconds: float | None) -> str:
    if seconds is None:
        return "n/a"
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.2f} h"


def seeds_used(used: int, runs: int) -> str:
    """The seeds a mean averages, of the group's runs (a just-started one has no data yet)."""
    return str(runs) if used == runs else f"{used} of {runs}"


def group_status(group: Group) -> str:
    done = sum(r.finished for r in group.runs)
    if done == len(group.runs):
        return "finished"
    return f"{len(group.runs) - done} of {len(group.runs)} unfinished"
