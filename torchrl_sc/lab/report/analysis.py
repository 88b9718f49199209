"""From groups of runs to the report's numbers: curves with bands, frames to a target,
scores at fixed budgets, the KS test on the areas under the curves, final scores with
rliable's intervals, SC diagnostics, wall time and FLOPs. Plain data out (dicts and
arrays), for :mod:`~torchrl_sc.lab.report.figures` and :mod:`~torchrl_sc.lab.report.document`.

Definitions (also in ``docs/reports.md``):

* running mean (the headline statistic, the authors' logged score): ``progress.csv``'s
  ``final_score``, the mean of the last 10 champion tests (their ``Tracker``,
  ``conv_size = 10``), written by the trainer next to each champion test. It runs over
  the last 10 *tests*, not rows: a generation ranked by the surrogate logs no champion test
  (an empty ``champion_return``, and an empty ``final_score``) and is not in any window;
* raw champion test: ``champion_return``, the mean of 5 test episodes of each new champion;
* a curve: one of those columns, linearly interpolated between its logged points, onto a
  grid of frames that every seed of the group has reached (no extrapolation past a run's
  last frame; an unfinished run shortens its group's mean curve to its own length);
* frames to reach a score: the first logged frame at which the seed-mean curve is ``>=``
  the score (:func:`~torchrl_sc.lab.report.stats.mean_curve_reach`), and each seed's first
  logged point ``>=`` it (:func:`~torchrl_sc.lab.report.stats.first_reach`), with their mean
  when every seed got there; "not reached" says up to which frame it was checked, and an
  unfinished group's "not reached" is provisional;
* score at a budget: each run's running mean at the last champion test at or before the
  budget (:func:`~torchrl_sc.lab.report.stats.value_at`), mean over seeds with a percentile
  bootstrap 95% CI (:func:`~torchrl_sc.lab.report.stats.bootstrap_band`);
* area under a curve: the running-mean curve's mean over the frames both groups of a pair
  cover (:func:`~torchrl_sc.lab.report.stats.area_under`), one per run, compared by the
  two-sample Kolmogorov-Smirnov test (:func:`~torchrl_sc.lab.report.stats.ks_pvalue`);
* final score: ``summary.json``'s ``final_score`` (mean of the last 10 champion tests) of
  a completed run; for an unfinished run the same running mean at its last logged row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

import torchrl_sc.lab.report.stats as stats
from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.lab.report.paper import TABLE5_FRAMES, TABLE5_TARGETS, TRACKER_CSV_EVERY, env_name
from torchrl_sc.lab.report.runs import Group, Run

__all__ = [
    "BUDGET_FRACTIONS",
    "KS_PAIRS",
    "RAW",
    "SCORE",
    "Band",
    "band",
    "budget_scores",
    "budgets",
    "final_score",
    "final_scores",
    "ks_table",
    "reach_table",
    "run_time",
    "scalar_band",
    "score_band",
]

# the headline statistic: the running mean of the last 10 champion tests (the authors'
# Tracker), as the trainer logs it; and the raw 5-episode champion test
SCORE = "final_score"
RAW = "champion_return"

# the fixed budgets: these fractions of 1 M frames, or of the sweep's budget when smaller
BUDGET_FRACTIONS = (0.25, 0.5, 0.75, 1.0)
BUDGET_FULL = 1_000_000

# Table 4's pairs (method, baseline), per family; CEM-RL's by analogy (Appendix D)
KS_PAIRS = (
    ("serl-i", "erl"),
    ("serl-g", "erl"),
    ("serl-i", "serl-g"),
    ("spderl-i", "pderl"),
    ("spderl-g", "pderl"),
    ("spderl-i", "spderl-g"),
    ("scemrl-i", "cemrl"),
    ("scemrl-g", "cemrl"),
    ("scemrl-i", "scemrl-g"),
)


@dataclass
class Band:
    """A group's mean curve and bootstrap band, and its seeds' own curves.

    Attributes:
        grid: frames where every seed has data.
        mean, low, high: seed mean and its 95% bootstrap band on ``grid``.
        seeds: ``(frames, values)`` of each seed, as logged.
        used: how many of ``seeds`` the mean averages: those with a logged value (a seed
            that has just started has none yet and is left out).
    """

    grid: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeds: list[tuple[np.ndarray, np.ndarray]]
    used: int = 0


def band(curves: list[tuple[np.ndarray, np.ndarray]], *, points: int = 200, reps: int = 2000, seed: int = 0) -> Band:
    """:class:`Band` of ``(frames, values)`` curves, one per seed.

    Examples:
        >>> b = band([(np.array([0.0, 10.0]), np.array([1.0, 1.0]))] * 2, points=3)
        >>> b.grid.tolist(), b.mean.tolist(), b.high.tolist(), b.used
        ([0.0, 5.0, 10.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0], 2)
    """
    usable = [(f, v) for f, v in curves if np.isfinite(v).any()]
    grid = stats.common_grid(usable, points=points) if usable else np.empty(0)
    if grid.size == 0:
        empty = np.empty(0)
        return Band(empty, empty, empty, empty, curves, len(usable))
    mat = np.stack([stats.interpolate(f, v, grid) for f, v in usable])
    mean, lo, hi = stats.bootstrap_band(mat, reps=reps, seed=seed)
    return Band(grid, mean, lo, hi, curves, len(usable))


def score_band(group: Group, column: str = "champion_return", **kwargs: Any) -> Band:
    """:func:`band` of a ``progress.csv`` column over the group's seeds."""
    return band([r.curve(column) for r in group.runs], **kwargs)


def rl_frame_share(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """``(frames, share)``: the RL actor's exploration frames over all training frames so
    far, from ``progress.csv``'s cumulative ``rl_frames`` and ``frames``. With a replay
    buffer that has not wrapped (1e6 rows, at most 1 M frames) it is the share of the
    buffer's transitions the RL actor collected; the rest are the population's episodes.

    Examples:
        >>> class R:  # a run's progress.csv columns
        ...     progress = {"frames": np.array([100.0, 300.0]), "rl_frames": np.array([10.0, 60.0])}
        >>> rl_frame_share(R())[1].tolist()
        [0.1, 0.2]
    """
    f, rl = run.progress.get("frames"), run.progress.get("rl_frames")
    if f is None or rl is None:
        return np.empty(0), np.empty(0)
    keep = np.isfinite(f) & np.isfinite(rl) & (f > 0)
    return f[keep], rl[keep] / f[keep]


def rl_share_band(group: Group, **kwargs: Any) -> Band:
    """:func:`band` of :func:`rl_frame_share` over the group's seeds."""
    return band([rl_frame_share(r) for r in group.runs], **kwargs)


def scalar_band(group: Group, name: str, **kwargs: Any) -> Band:
    """:func:`band` of a logged scalar (``scalars/<name>.csv``) over the group's seeds."""
    return band([r.scalar(name) for r in group.runs], **kwargs)


def final_score(run: Run) -> float:
    """A run's final score: ``summary.json``'s for a completed run, else the running
    ``final_score`` of its last logged row (NaN when there is none yet)."""
    return final_score_at(run)[0]


def final_score_at(run: Run) -> tuple[float, int]:
    """:func:`final_score` and the frames it was taken at: the run's end for a completed
    run, else the row it came from (a surrogate generation logs no score: the last row with
    one, not the last row)."""
    if run.finished and run.summary and run.summary.get("final_score") is not None:
        return float(run.summary["final_score"]), run.frames
    f, v = run.curve("final_score")
    return (float(v[-1]), int(f[-1])) if v.size else (math.nan, run.frames)


def _reference(groups: list[Group], env: str, group: Group) -> Group | None:
    """``group``'s reference in ``env`` (its family's plain hybrid, :attr:`Group.reference`),
    ``None`` where the sweep has none, or where ``group`` is the reference itself."""
    ref = next((g for g in groups if g.env == env and g.baseline and g.algo == group.reference), None)
    return None if ref is group else ref


def _millions(frames: float | None) -> float | None:
    return None if frames is None else frames / 1e6


def _mean_or_none(frames: list[float | None]) -> float | None:
    return _millions(float(np.mean(frames))) if frames and None not in frames else None


def _reach(curves: list[tuple[np.ndarray, np.ndarray]], runs: list[Run], score: float) -> dict[str, Any]:
    """Frames (millions) to ``score``: the seed-mean curve's, each seed's, their mean
    (``None`` unless every seed reached it), and the same per-seed mean on the curve as the
    authors' Tracker writes it to its CSV (every :data:`TRACKER_CSV_EVERY`-th point)."""
    tested = [c for c in curves if c[1].size]  # a seed without a test yet has no curve to average
    hit, horizon = stats.mean_curve_reach(tested, score)
    per_seed = [stats.first_reach(f, v, score) for f, v in curves]
    k = TRACKER_CSV_EVERY
    written = [stats.first_reach(f[k - 1 :: k], v[k - 1 :: k], score) for f, v in curves]
    return {
        "frames": _millions(hit),
        "horizon": _millions(horizon) if math.isfinite(horizon) else None,
        "seeds": [_millions(s) for s in per_seed],
        "seed_horizons": [r.frames / 1e6 for r in runs],
        "seed_mean": _mean_or_none(per_seed),
        "reached": sum(s is not None for s in per_seed),
        "csv_seeds": [_millions(s) for s in written],
        "csv_seed_mean": _mean_or_none(written),
    }


def reach_table(groups: list[Group], env: str) -> dict[str, Any]:
    """The Table 5 analogue of ``env``: per group, frames (millions) to the paper's target
    on the running mean of the last 10 champion tests (the headline: the seed-mean curve's
    crossing and the mean of the per-seed crossings) and on the raw 5-episode champion test
    (second); the paper's value.

    Returns:
        ``{"target", "rows": [...]}``; ``target`` is ``None`` where the paper gives none
        (then every row's ``running`` and ``raw`` are ``None``); each row's ``used`` counts
        the seeds in its mean curve (those with a champion test).
    """
    name = env_name(env)
    target = TABLE5_TARGETS.get(name)
    rows = []
    for g in (g for g in groups if g.env == env):
        row: dict[str, Any] = {"group": g, "paper": TABLE5_FRAMES.get(name, {}).get(g.label)}
        row["used"] = sum(bool(r.curve(RAW)[1].size) for r in g.runs)
        for key, column in (("running", SCORE), ("raw", RAW)):
            row[key] = None if target is None else _reach([r.curve(column) for r in g.runs], g.runs, target)
        rows.append(row)
    return {"target": target, "rows": rows}


def budgets(groups: list[Group], env: str) -> list[int]:
    """The fixed budgets of ``env``: :data:`BUDGET_FRACTIONS` of 1 M frames, or of the
    largest frame budget its runs were configured for when that is smaller.

    Examples:
        >>> from pathlib import Path
        >>> budgets([Group("Hopper-v5", "erl", (), [Run(Path("r"), {"env": "Hopper-v5", "frames": 3000})])], "Hopper-v5")
        [750, 1500, 2250, 3000]
    """
    top = max((r.budget for g in groups if g.env == env for r in g.runs), default=0)
    full = min(BUDGET_FULL, top) if top > 0 else BUDGET_FULL
    return [round(f * full) for f in BUDGET_FRACTIONS]


def budget_scores(groups: list[Group], env: str, *, reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Each group's running mean of the last 10 champion tests at the fixed :func:`budgets`:
    per run the value at its last test at or before the budget, then the mean over the
    seeds that reached the budget with a percentile bootstrap 95% CI over seeds.

    Returns:
        ``{"budgets": [...], "rows": [{"group", "cells": [{"n", "mean", "low", "high",
        "values"}, ...]}]}``; a cell no seed reached has ``n = 0`` and NaN statistics.
    """
    marks = budgets(groups, env)
    rows = []
    for g in (g for g in groups if g.env == env):
        cells = []
        for b in marks:
            values = [v for v in (stats.value_at(*r.curve(SCORE), b) for r in g.runs) if math.isfinite(v)]
            if values:
                mean, lo, hi = (
                    float(a[0]) for a in stats.bootstrap_band(np.array(values)[:, None], reps=reps, seed=seed)
                )
            else:
                mean = lo = hi = math.nan
            cells.append({"n": len(values), "mean": mean, "low": lo, "high": hi, "values": values})
        rows.append({"group": g, "cells": cells})
    return {"budgets": marks, "rows": rows}


def ks_table(groups: list[Group], env: str) -> list[dict[str, Any]]:
    """The Table 4 analogue of ``env``: for each of :data:`KS_PAIRS` whose two groups are in
    the sweep (plain algorithms, no varied option), each run's area under its running-mean
    curve over the frames every run of the pair covers (the latest first test to the
    earliest last one), and the two-sample KS p-value of the two sets of areas, with the
    smallest p-value samples of those sizes can give.

    Returns:
        One dict per pair: ``method``, ``baseline`` (groups), ``low`` / ``high`` (the
        frame range), ``areas`` (two lists, per run, mean score over the range), ``p``,
        ``min_p``; ``p`` is ``None`` where the pair shares no frame range.
    """
    plain = {g.algo: g for g in groups if g.env == env and not g.options}
    out = []
    for a, b in KS_PAIRS:
        if a not in plain or b not in plain:
            continue
        runs = [*plain[a].runs, *plain[b].runs]
        curves = [r.curve(SCORE) for r in runs]
        row: dict[str, Any] = {"method": plain[a], "baseline": plain[b], "low": None, "high": None, "p": None}
        row["areas"] = [[], []]
        if all(v.size for _, v in curves):
            low, high = max(float(f[0]) for f, _ in curves), min(float(f[-1]) for f, _ in curves)
            if high > low:
                areas = [stats.area_under(f, v, low, high) for f, v in curves]
                row.update(low=low, high=high, areas=[areas[: len(plain[a].runs)], areas[len(plain[a].runs) :]])
                row["p"] = stats.ks_pvalue(*row["areas"])
        row["min_p"] = stats.ks_min_pvalue(len(plain[a].runs), len(plain[b].runs))
        out.append(row)
    return out


def reference_names(groups: list[Group]) -> str:
    """The names of the references ``groups`` are compared with (:attr:`Group.reference`),
    as the paper writes them (:attr:`~torchrl_sc.configs.algorithms.Algorithm.name`), in the
    algorithm table's order (ERL, PDERL, CEM-RL), joined by " / ".

    Args:
        groups: the groups of one env (their references need not be in the sweep).

    Examples:
        >>> reference_names([Group("Hopper-v5", a, (), []) for a in ("spderl-g", "serl-i", "pderl")])
        'ERL / PDERL'
    """
    refs = {g.reference for g in groups}
    return " / ".join(algo.name for key, algo in ALGORITHMS.items() if key in refs)


def mixed_references(groups: list[Group]) -> bool:
    """Whether ``groups`` are compared with more than one reference (a mixed-family sweep)."""
    return len({g.reference for g in groups}) > 1


def final_scores(groups: list[Group], env: str, *, reps: int = 2000, seed: int = 0) -> list[dict[str, Any]]:
    """Final scores of ``env``'s groups: per run (with the frames it reached: an unfinished
    run's score is its running one, at fewer frames), mean, std, IQM with its stratified
    bootstrap 95% CI, and the probability of improvement over its family's plain hybrid
    (ERL, PDERL or CEM-RL, :attr:`Group.reference`; ``None`` for that hybrid itself and
    where the sweep lacks it) with its CI (rliable)."""
    out = []
    for g in (g for g in groups if g.env == env):
        scored = [(s, f) for s, f in map(final_score_at, g.runs) if math.isfinite(s)]
        scores = [s for s, _ in scored]
        ref = _reference(groups, env, g)
        row: dict[str, Any] = {"group": g, "scores": scores, "frames": [f for _, f in scored], "iqm": None, "poi": None}
        if scores:
            row["mean"], row["std"] = float(np.mean(scores)), float(np.std(scores, ddof=1)) if len(scores) > 1 else 0.0
            row["iqm"] = stats.iqm_interval(scores, reps=reps, seed=seed)
            ref_scores = [s for s in (final_score(r) for r in ref.runs) if math.isfinite(s)] if ref else []
            if ref_scores:
                row["poi"] = stats.improvement_probability(scores, ref_scores, reps=reps, seed=seed)
        out.append(row)
    return out


def run_time(run: Run) -> dict[str, Any]:
    """Wall time (s), frames/s and the share of each timed stage: ``timing.json`` for a run
    that ended (completed, interrupted, failed), else the latest ``time/*`` scalars (a run
    resumed since keeps the previous session's ``timing.json`` until it ends again: its
    ``progress.csv`` is newer than its ``summary.json``)."""
    if run.timing and run.timing.get("wall_time_s") and (run.finished or not run.resumed_since_summary):
        wall = float(run.timing["wall_time_s"])
        share = dict(run.timing.get("time_share") or {})
        fps = float(run.timing.get("frames_per_s") or run.frames / max(wall, 1e-9))
        return {"wall_s": wall, "fps": fps, "share": share}
    steps, total = run.scalar("time/total")
    if not total.size:
        return {"wall_s": None, "fps": None, "share": {}}
    wall = float(total[-1])  # at frame steps[-1], which may lag progress.csv by a row
    share = {}
    for key in ("env", "updates", "surrogate", "accuracy", "evolution", "test", "logging"):
        _, v = run.scalar(f"time/{key}")
        if v.size:
            share[key] = float(v[-1]) / max(wall, 1e-9)
    return {"wall_s": wall, "fps": float(steps[-1]) / max(wall, 1e-9), "share": share}
