"""From groups of runs to the report's numbers: curves with bands, frames to a target,
final scores with rliable's intervals, SC diagnostics, wall time and FLOPs. Plain data out
(dicts and arrays), for :mod:`~torchrl_sc.report.figures` and
:mod:`~torchrl_sc.report.document`.

Definitions (also in ``docs/reports.md``):

* score curve: a run's champion test returns (``progress.csv``'s ``champion_return``: the
  mean of 5 test episodes of each new champion, as the paper's Fig. 5), linearly
  interpolated between tests, onto a grid of frames that every seed of the group has
  reached (no extrapolation past a run's last frame; an unfinished run shortens its
  group's mean curve to its own length);
* frames to reach a score: the first logged frame at which the seed-mean of those curves
  is ``>=`` the score (:func:`~torchrl_sc.report.stats.mean_curve_reach`); "not reached"
  says up to which frame it was checked, and an unfinished group's "not reached" is
  provisional;
* final score: ``summary.json``'s ``final_score`` (mean of the last 10 champion tests) of
  a completed run; for an unfinished run the same running mean at its last logged row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

import torchrl_sc.report.stats as stats
from torchrl_sc.report.paper import TABLE5_FRAMES, TABLE5_TARGETS, env_name
from torchrl_sc.report.runs import Group, Run

__all__ = ["Band", "band", "final_score", "final_scores", "reach_table", "run_time", "scalar_band", "score_band"]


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


def _baseline(groups: list[Group], env: str) -> Group | None:
    return next((g for g in groups if g.env == env and g.baseline), None)


def _millions(frames: float | None) -> float | None:
    return None if frames is None else frames / 1e6


def reach_table(groups: list[Group], env: str) -> dict[str, Any]:
    """The Table 5 analogue of ``env``: per group, frames (millions) for its seed-mean
    champion curve to reach the paper's target and ERL's final mean score; each seed's
    own frames; the paper's value.

    Returns:
        ``{"target", "erl_score", "erl_finished", "rows": [...]}``; ``target`` and
        ``erl_score`` are ``None`` where the paper gives no target / there is no plain ERL
        (or none of its runs has a score yet); each row's ``used`` counts the seeds in its
        mean curve (those with a champion test).
    """
    name = env_name(env)
    target = TABLE5_TARGETS.get(name)
    erl = _baseline(groups, env)
    erl_score = None
    if erl is not None:
        scores = [final_score(r) for r in erl.runs]
        scores = [s for s in scores if math.isfinite(s)]
        erl_score = float(np.mean(scores)) if scores else None
    rows = []
    for g in (g for g in groups if g.env == env):
        curves = [r.curve("champion_return") for r in g.runs]
        tested = [c for c in curves if c[1].size]
        row: dict[str, Any] = {"group": g, "paper": TABLE5_FRAMES.get(name, {}).get(g.label), "used": len(tested)}
        for key, score in (("target", target), ("erl", erl_score)):
            if score is None:
                row[key] = None
                continue
            # a seed without a champion test yet (just started) has no curve to average
            hit, horizon = stats.mean_curve_reach(tested, score)
            per_seed = [stats.first_reach(f, v, score) for f, v in curves]
            row[key] = {
                "frames": _millions(hit),
                "horizon": _millions(horizon) if math.isfinite(horizon) else None,
                "seeds": [_millions(s) for s in per_seed],
                "seed_horizons": [r.frames / 1e6 for r in g.runs],
            }
        rows.append(row)
    return {"target": target, "erl_score": erl_score, "erl_finished": erl is not None and erl.finished, "rows": rows}


def final_scores(groups: list[Group], env: str, *, reps: int = 2000, seed: int = 0) -> list[dict[str, Any]]:
    """Final scores of ``env``'s groups: per run (with the frames it reached: an unfinished
    run's score is its running one, at fewer frames), mean, std, IQM with its stratified
    bootstrap 95% CI, and the probability of improvement over plain ERL with its CI
    (rliable)."""
    erl = _baseline(groups, env)
    erl_scores = [s for s in (final_score(r) for r in erl.runs) if math.isfinite(s)] if erl else []
    out = []
    for g in (g for g in groups if g.env == env):
        scored = [(s, f) for s, f in map(final_score_at, g.runs) if math.isfinite(s)]
        scores = [s for s, _ in scored]
        row: dict[str, Any] = {"group": g, "scores": scores, "frames": [f for _, f in scored], "iqm": None, "poi": None}
        if scores:
            row["mean"], row["std"] = float(np.mean(scores)), float(np.std(scores, ddof=1)) if len(scores) > 1 else 0.0
            row["iqm"] = stats.iqm_interval(scores, reps=reps, seed=seed)
            if erl_scores and g is not erl:
                row["poi"] = stats.improvement_probability(scores, erl_scores, reps=reps, seed=seed)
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
