"""Markdown and number formatting shared by the report's sections."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torchrl_sc.lab.report.analysis as analysis
from torchrl_sc.lab.report.runs import Group

__all__ = [
    "budget_cell",
    "duration",
    "final_mean_cell",
    "group_status",
    "improvement_cell",
    "iqm_cell",
    "millions",
    "num",
    "paper_cell",
    "pvalue_cell",
    "reach_cell",
    "seed_mean_cell",
    "seed_reach_cell",
    "seeds_used",
    "slug",
    "table",
    "versus",
]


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


# the cells of the analysis' rows (torchrl_sc.lab.report.analysis), shared by the sections and the
# at-a-glance table


def seed_mean_cell(cell: dict[str, Any] | None, key: str = "seed_mean") -> str:
    """A reach cell's mean of the per-seed crossings (``key``: ``"csv_seed_mean"`` for the
    Tracker's sampled curve), or how many seeds reached the target."""
    if cell is None:
        return "n/a"
    if cell[key] is not None:
        return millions(cell[key])
    seeds = cell["csv_seeds" if key == "csv_seed_mean" else "seeds"]
    return f"{sum(s is not None for s in seeds)} of {len(seeds)} seeds reached it"


def reach_cell(cell: dict[str, Any] | None, unfinished: bool, *, bold: bool = True) -> str:
    """A :func:`~torchrl_sc.lab.report.analysis.reach_table` cell's seed-mean-curve crossing
    (bold), or how far the curve got without one."""
    if cell is None:
        return "n/a"
    if cell["frames"] is not None:
        return f"**{millions(cell['frames'])}**" if bold else millions(cell["frames"])
    if cell["horizon"] is None:
        return "no common frames"
    return f"not reached by {millions(cell['horizon'])}" + (" (unfinished)" if unfinished else "")


def seed_reach_cell(cell: dict[str, Any] | None) -> str:
    """A reach cell's crossing of each seed (``n.r. (F)``: not reached in its F million frames)."""
    if cell is None:
        return "n/a"
    return ", ".join(
        millions(f) if f is not None else f"n.r. ({millions(h)})" for f, h in zip(cell["seeds"], cell["seed_horizons"])
    )


def budget_cell(cell: dict[str, Any], runs: int) -> str:
    """A :func:`~torchrl_sc.lab.report.analysis.budget_scores` cell: mean [CI], and how many
    of the group's ``runs`` seeds got to the budget when not all did."""
    if not cell["n"]:
        return "not reached"
    n = "" if cell["n"] == runs else f" ({cell['n']} of {runs} seeds got there)"
    return f"{cell['mean']:.1f} [{cell['low']:.1f}, {cell['high']:.1f}]{n}"


def pvalue_cell(p: float | None) -> str:
    """A KS p-value (``n/a``: the pair shares no frames)."""
    return "n/a" if p is None else f"{p:.3g}"


def iqm_cell(row: dict[str, Any]) -> str:
    """A :func:`~torchrl_sc.lab.report.analysis.final_scores` row's IQM with its CI."""
    return "n/a" if row["iqm"] is None else f"{row['iqm'][0]:.1f} [{row['iqm'][1]:.1f}, {row['iqm'][2]:.1f}]"


def improvement_cell(row: dict[str, Any], named: bool = False) -> str:
    """A final-scores row's probability of improvement over its reference, with its CI;
    ``named``: followed by " vs REFERENCE" (a sweep with more than one reference)."""
    if row["poi"] is None:
        return "—"
    return f"{row['poi'][0]:.2f} [{row['poi'][1]:.2f}, {row['poi'][2]:.2f}]" + versus(row["group"], named)


def versus(group: Group, named: bool) -> str:
    """`` vs REFERENCE`` (``group``'s reference, :attr:`Group.reference`) where ``named`` (a
    sweep with more than one reference), else nothing: the suffix of a cell compared with it."""
    return f" vs {analysis.reference_names([group])}" if named else ""


def paper_cell(frames: float | None) -> str:
    """Table 5's frames (millions) for a reach row (``n/a``: the paper gives none)."""
    return "n/a" if frames is None else f"{frames:.3f}"


def final_mean_cell(row: dict[str, Any]) -> str:
    """A final-scores row's mean ± std (the mean alone for one run)."""
    if not row["scores"]:
        return "n/a"
    return f"{row['mean']:.1f}" + (f" ± {row['std']:.1f}" if len(row["scores"]) > 1 else "")
