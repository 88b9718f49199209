"""The report's statistics: pure functions of arrays (no files, no plotting).

* :func:`interpolate`: one run's logged curve on a frame grid, without extrapolation.
* :func:`bootstrap_band`: mean over seeds and a percentile bootstrap band.
* :func:`first_reach` / :func:`mean_curve_reach`: frames to reach a score (Table 5).
* :func:`value_at`: a logged curve's value at a frame budget (the score at fixed budgets).
* :func:`area_under` / :func:`ks_pvalue` / :func:`ks_min_pvalue`: areas under learning
  curves and the two-sample Kolmogorov-Smirnov test on them (Table 4).
* :func:`iqm_interval` / :func:`improvement_probability`: rliable's IQM with stratified
  bootstrap CIs and probability of improvement (Agarwal et al., NeurIPS 2021).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "ReportDependencyError",
    "area_under",
    "bootstrap_band",
    "common_grid",
    "first_reach",
    "improvement_probability",
    "interpolate",
    "iqm_interval",
    "ks_min_pvalue",
    "ks_pvalue",
    "mean_curve_reach",
    "value_at",
]

RLIABLE_HINT = 'the report needs rliable: pip install -e ".[report]"'


class ReportDependencyError(RuntimeError):
    """An optional dependency of the report (the ``report`` extra) is missing."""


def interpolate(frames: Sequence[float], values: Sequence[float], grid: Sequence[float]) -> np.ndarray:
    """``values`` logged at ``frames``, linearly interpolated onto ``grid``; NaN before the
    first and after the last finite point (no extrapolation past a run's last frame).

    Args:
        frames: increasing frame counts of the logged points.
        values: the values there (NaN entries are skipped).
        grid: where to evaluate.

    Examples:
        >>> interpolate([10, 20], [1.0, 3.0], [5, 10, 15, 20, 25]).tolist()
        [nan, 1.0, 2.0, 3.0, nan]
    """
    x = np.asarray(frames, dtype=float)
    y = np.asarray(values, dtype=float)
    g = np.asarray(grid, dtype=float)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    out = np.full(g.shape, np.nan)
    if x.size == 0:
        return out
    inside = (g >= x[0]) & (g <= x[-1])
    out[inside] = np.interp(g[inside], x, y)
    return out


def common_grid(runs: Sequence[tuple[Sequence[float], Sequence[float]]], points: int | None = None) -> np.ndarray:
    """A frame grid where every run of ``runs`` (``(frames, values)`` pairs) has data: from
    the latest first point to the earliest last point. ``points=None``: the union of the
    runs' logged frames in that range (exact for :func:`mean_curve_reach`); else
    ``points`` evenly spaced frames. Empty when the runs share no range.

    Args:
        runs: ``(frames, values)`` per run.
        points: number of evenly spaced grid points, or ``None``.

    Examples:
        >>> common_grid([([0, 10, 20], [1, 2, 3]), ([5, 15, 30], [1, 2, 3])]).tolist()
        [5.0, 10.0, 15.0, 20.0]
        >>> common_grid([([0, 10], [1, 2]), ([0, 20], [1, 2])], points=3).tolist()
        [0.0, 5.0, 10.0]
    """
    spans = []
    for frames, values in runs:
        x = np.asarray(frames, dtype=float)
        x = x[np.isfinite(x) & np.isfinite(np.asarray(values, dtype=float))]
        if x.size == 0:
            return np.empty(0)
        spans.append(x)
    if not spans:
        return np.empty(0)
    lo, hi = max(x[0] for x in spans), min(x[-1] for x in spans)
    if lo > hi:
        return np.empty(0)
    if points is not None:
        return np.linspace(lo, hi, points)
    union = np.unique(np.concatenate(spans))
    return union[(union >= lo) & (union <= hi)]


def bootstrap_band(
    curves: np.ndarray, *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds of ``curves`` ``[seeds, grid]`` and its percentile bootstrap band
    (seeds resampled with replacement, ``reps`` times). A column with a NaN gives NaN; one
    seed gives a band of zero width.

    Args:
        curves: one row per seed, on a common grid.

    Keyword Args:
        reps: bootstrap resamples.
        confidence: the band's coverage (0.95: the 2.5 and 97.5 percentiles).
        seed: the resampling's random seed (the report is reproducible).

    Returns:
        ``(mean, low, high)``, each ``[grid]``.

    Examples:
        >>> mean, lo, hi = bootstrap_band(np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]]))
        >>> mean.tolist(), lo.tolist(), hi.tolist()
        ([1.0, 2.0], [1.0, 2.0], [1.0, 2.0])
    """
    c = np.asarray(curves, dtype=float)
    if c.ndim != 2 or c.shape[0] == 0:
        raise ValueError(f"curves must be a non-empty [seeds, grid] array, got shape {c.shape}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    bad = ~np.isfinite(c).all(0)
    c = np.where(bad, 0.0, c)
    mean = c.mean(0)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, c.shape[0], size=(reps, c.shape[0]))
    means = c[idx].mean(1)  # [reps, grid]
    tail = 100 * (1 - confidence) / 2
    lo, hi = np.percentile(means, [tail, 100 - tail], axis=0)
    lo, hi = np.minimum(lo, mean), np.maximum(hi, mean)  # float noise of constant columns
    for a in (mean, lo, hi):
        a[bad] = np.nan
    return mean, lo, hi


def first_reach(frames: Sequence[float], values: Sequence[float], target: float) -> float | None:
    """The first of ``frames`` whose value is ``>= target`` (a score: higher is better,
    also for negative targets such as Reacher's); ``None`` when none is.

    Args:
        frames: increasing frame counts.
        values: the curve there (NaN never reaches).
        target: the score to reach.

    Examples:
        >>> first_reach([0, 100, 200, 300], [0.0, 900.0, 2600.0, 2400.0], 2500)
        200.0
        >>> first_reach([0, 100], [0.0, 10.0], 2500) is None
        True
    """
    x = np.asarray(frames, dtype=float)
    y = np.asarray(values, dtype=float)
    hit = np.nonzero(np.isfinite(y) & (y >= target))[0]
    return float(x[hit[0]]) if hit.size else None


def mean_curve_reach(
    runs: Sequence[tuple[Sequence[float], Sequence[float]]], target: float
) -> tuple[float | None, float]:
    """Frames for the seed-mean curve to reach ``target``: each run's curve is linearly
    interpolated onto the union of the runs' logged frames within their common range
    (:func:`common_grid`), the seeds are averaged and :func:`first_reach` is taken.

    Args:
        runs: ``(frames, values)`` per seed.
        target: the score.

    Returns:
        ``(frames or None, horizon)``: the horizon is the last frame of the common range
        (where "not reached" was checked up to); NaN when the runs share no range.

    Examples:
        >>> mean_curve_reach([([0, 100, 200], [0.0, 2000.0, 3000.0]), ([0, 100, 200], [0.0, 3000.0, 3000.0])], 2500)
        (100.0, 200.0)
    """
    grid = common_grid(runs)
    if grid.size == 0:
        return None, float("nan")
    mean = np.mean([interpolate(f, v, grid) for f, v in runs], axis=0)
    return first_reach(grid, mean, target), float(grid[-1])


def value_at(frames: Sequence[float], values: Sequence[float], budget: float) -> float:
    """The last finite value logged at or before ``budget`` frames: what the run's log says
    its score was once it had spent ``budget`` frames (no interpolation: a score between
    two tests does not exist yet). NaN when the run never got to ``budget`` frames (its last
    logged frame is below it) or logged nothing by then.

    Args:
        frames: increasing frame counts of the logged points.
        values: the values there (NaN entries are skipped).
        budget: the frame budget.

    Examples:
        >>> value_at([100, 200, 300], [1.0, float("nan"), 3.0], 250)
        1.0
        >>> value_at([100, 200], [1.0, 2.0], 201)
        nan
    """
    x = np.asarray(frames, dtype=float)
    y = np.asarray(values, dtype=float)
    if x.size == 0 or x[-1] < budget:
        return float("nan")
    keep = np.isfinite(y) & (x <= budget)
    return float(y[keep][-1]) if keep.any() else float("nan")


def area_under(frames: Sequence[float], values: Sequence[float], low: float, high: float) -> float:
    """Area under the linearly interpolated curve between ``low`` and ``high`` frames
    (trapezoids over the logged frames in that range and its two ends), divided by
    ``high - low``: the curve's mean score over the range, in the score's units. NaN when
    the curve does not cover the range.

    Args:
        frames: increasing frame counts of the logged points.
        values: the values there (NaN entries are skipped).
        low: the range's first frame.
        high: its last frame (> ``low``).

    Examples:
        >>> area_under([0, 100, 200], [0.0, 100.0, 100.0], 0, 200)
        75.0
        >>> area_under([0, 100], [0.0, 100.0], 50, 150)
        nan
    """
    if not high > low:
        raise ValueError(f"high must be > low, got low={low}, high={high}")
    x = np.asarray(frames, dtype=float)
    y = np.asarray(values, dtype=float)
    x = x[np.isfinite(x) & np.isfinite(y)]
    grid = np.unique(np.concatenate([[low, high], x[(x > low) & (x < high)]]))
    curve = interpolate(frames, values, grid)
    if not np.isfinite(curve).all():
        return float("nan")
    return float(np.sum((curve[1:] + curve[:-1]) / 2 * np.diff(grid)) / (high - low))


def ks_pvalue(x: Sequence[float], y: Sequence[float]) -> float:
    """The two-sample Kolmogorov-Smirnov test's p-value of samples ``x`` and ``y``
    (``scipy.stats.ks_2samp``, two-sided, its default method: exact for small samples).

    Args:
        x: one value per run of the first method (e.g. areas under its runs' curves).
        y: the same of the second method.

    Examples:
        >>> round(ks_pvalue([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]), 3)
        0.1
    """
    from scipy.stats import ks_2samp

    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if a.size == 0 or b.size == 0:
        raise ValueError(f"x and y need one value each at least, got {a.size} and {b.size}")
    return float(ks_2samp(a, b).pvalue)


def ks_min_pvalue(n: int, m: int) -> float:
    """The smallest p-value :func:`ks_pvalue` can give for samples of sizes ``n`` and ``m``:
    that of two samples that do not overlap (every value of one above every value of the
    other). With 3 runs per side no difference can be significant below this.

    Args:
        n: size of the first sample, >= 1.
        m: size of the second, >= 1.

    Examples:
        >>> round(ks_min_pvalue(3, 3), 3), round(ks_min_pvalue(6, 6), 5)
        (0.1, 0.00216)
    """
    if n < 1 or m < 1:
        raise ValueError(f"n and m must be >= 1, got n={n}, m={m}")
    return ks_pvalue(np.arange(n, dtype=float), np.arange(n, n + m, dtype=float))


def _rliable() -> tuple[Any, Any]:
    try:
        from rliable import library, metrics
    except ImportError as err:
        raise ReportDependencyError(f"{RLIABLE_HINT} ({err})") from None
    return library, metrics


def _quiet_bootstrap(fn, *args, **kwargs):
    # arch >= 6 deprecates the RandomState that rliable 1.2 passes it; the warning is about
    # arch's API, not the numbers, and the seeded RandomState keeps the report reproducible
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
        return fn(*args, **kwargs)


def iqm_interval(scores: Sequence[float], *, reps: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Interquartile mean of ``scores`` (one final score per run) and its stratified
    bootstrap 95% CI (rliable; one task, so stratified = over runs). With fewer than four
    runs nothing is trimmed and the IQM is the mean.

    Args:
        scores: one value per run.

    Keyword Args:
        reps: bootstrap resamples.
        seed: the bootstrap's random seed.

    Returns:
        ``(iqm, low, high)``.

    Examples:
        >>> iqm_interval([5.0, 5.0, 5.0], reps=50)
        (5.0, 5.0, 5.0)
    """
    library, metrics = _rliable()
    x = np.asarray(scores, dtype=float).reshape(-1, 1)
    point, interval = _quiet_bootstrap(
        library.get_interval_estimates,
        {"m": x},
        lambda s: np.array([metrics.aggregate_iqm(s)]),
        reps=reps,
        random_state=np.random.RandomState(seed),
    )
    return float(point["m"][0]), float(interval["m"][0, 0]), float(interval["m"][1, 0])


def improvement_probability(
    x: Sequence[float], y: Sequence[float], *, reps: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """Probability of improvement ``P(X > Y)`` of runs ``x`` over runs ``y`` (Mann-Whitney
    U over all pairs, ties count 1/2) and its stratified bootstrap 95% CI (rliable).

    Args:
        x: final scores of the method.
        y: final scores of the baseline.

    Keyword Args:
        reps: bootstrap resamples.
        seed: the bootstrap's random seed.

    Returns:
        ``(probability, low, high)``.

    Examples:
        >>> improvement_probability([2.0, 3.0], [1.0, 1.5], reps=50)
        (1.0, 1.0, 1.0)
    """
    library, metrics = _rliable()
    a = np.asarray(x, dtype=float).reshape(-1, 1)
    b = np.asarray(y, dtype=float).reshape(-1, 1)
    point, interval = _quiet_bootstrap(
        library.get_interval_estimates,
        {"p": (a, b)},
        metrics.probability_of_improvement,
        reps=reps,
        random_state=np.random.RandomState(seed),
    )
    return float(point["p"]), float(interval["p"][0, 0]), float(interval["p"][1, 0])
