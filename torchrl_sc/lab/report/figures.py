"""The report's figures: matplotlib ``Figure`` objects rendered to PNG by the Agg canvas
(no pyplot, no global backend state), from the plain data of
:mod:`~torchrl_sc.lab.report.analysis`. Colours follow the group's position in the sweep, so a
group has the same colour in every figure."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

import torchrl_sc.lab.report.analysis as analysis
from torchrl_sc.lab.report.analysis import Band

__all__ = [
    "colours",
    "final_scores_figure",
    "flops_figure",
    "frame_unit",
    "learning_curves",
    "rl_rates_figure",
    "sc_figure",
]

_DPI = 110


def colours(labels: Sequence[str]) -> dict[str, Any]:
    """One colour per label (matplotlib's ``tab10`` cycle, in order).

    Examples:
        >>> list(colours(["erl", "serl-i"]))
        ['erl', 'serl-i']
    """
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {label: cmap(i % 10) for i, label in enumerate(labels)}


def frame_unit(largest: float) -> tuple[float, str]:
    """``(scale, suffix)`` to write frame counts up to ``largest`` in: millions (``" M"``) from
    1 M frames, thousands (``"k"``) from 10k, else plain frames (``""``).

    Args:
        largest: the largest frame count to show.

    Examples:
        >>> frame_unit(1_011_414), frame_unit(300_000), frame_unit(3_000)
        ((1000000.0, ' M'), (1000.0, 'k'), (1.0, ''))
    """
    if largest >= 1e6:
        return 1e6, " M"
    if largest >= 1e4:
        return 1e3, "k"
    return 1.0, ""


def _axis_name(scale: float) -> str:
    return {1e6: "frames (millions)", 1e3: "frames (thousands)"}.get(scale, "frames")


def _largest_frame(bands: Mapping[str, Band]) -> float:
    return max([1.0, *(float(f[-1]) for b in bands.values() for f, v in b.seeds if v.size)])


def _target_line(axes: Sequence[Any], target: float) -> bool:
    """The paper's target as a dashed line on ``axes`` (sharing their y-range), only where
    it does not squash the curves: when it lies within a quarter of the drawn range's span
    of that range; else a note on the first panel says where it is. Returns whether it drew."""
    lo, hi = axes[0].get_ylim()
    margin = 0.25 * (hi - lo)
    if lo - margin <= target <= hi + margin:
        for ax in axes:
            ax.axhline(target, color="k", ls="--", lw=1, label=f"paper's Table 5 target ({target:g})")
        return True
    above = target > hi
    axes[0].text(
        0.99,
        0.98 if above else 0.02,
        f"paper's target {target:g}: far {'above' if above else 'below'} these curves (not drawn)",
        transform=axes[0].transAxes,
        ha="right",
        va="top" if above else "bottom",
        fontsize=8,
        color="0.3",
    )
    return False


def _legend(ax: Any, **kwargs: Any) -> None:
    if ax.get_legend_handles_labels()[0]:  # matplotlib warns on a legend of nothing
        ax.legend(**kwargs)


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI)
    return path


def _band_axes(
    ax: Any,
    bands: Mapping[str, Band],
    colour: Mapping[str, Any],
    *,
    unfinished: Sequence[str] = (),
    scale: float | None = None,
) -> None:
    """Seed mean over the seeds' common frames with its band, and every seed faintly over
    its own frames (so a seed that ran further than the others stays visible); x in the unit
    :func:`frame_unit` picks for the longest seed (or ``scale``)."""
    scale = scale or frame_unit(_largest_frame(bands))[0]
    for label, b in bands.items():
        c = colour[label]
        for f, v in b.seeds:
            if v.size:
                ax.plot(f / scale, v, color=c, alpha=0.25, lw=0.8)
        n = len(b.seeds)
        count = f"n={b.used}" + (f" of {n}" if b.used < n else "")  # a just-started seed is not in the mean yet
        tag = f"{label} ({count}{', unfinished' if label in unfinished else ''})"
        if b.grid.size:
            ax.plot(b.grid / scale, b.mean, color=c, lw=2, label=tag)
            if b.used > 1:
                ax.fill_between(b.grid / scale, b.low, b.high, color=c, alpha=0.2, lw=0)
        elif any(v.size for _, v in b.seeds):
            ax.plot([], [], color=c, lw=2, label=f"{tag} (no common frames)")
    ax.grid(alpha=0.3)
    ax.set_xlabel(_axis_name(scale))
    ax.set_xlim(left=0)


def learning_curves(
    path: Path,
    env: str,
    champion: Mapping[str, Band],
    final: Mapping[str, Band],
    colour: Mapping[str, Any],
    *,
    target: float | None = None,
    unfinished: Sequence[str] = (),
) -> Path:
    """Fig. 5 analogue for ``env``: the running mean of the last 10 champion tests (left, the
    headline statistic) and the raw champion test return (right) vs frames, seed mean with
    its 95% bootstrap band and each seed faintly; the paper's ``target`` as a dashed line
    where it does not squash the curves (:func:`_target_line`)."""
    fig = Figure(figsize=(12, 4.6), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    scale = frame_unit(max(_largest_frame(champion), _largest_frame(final)))[0]
    for ax, bands, title in (
        (axes[0], final, "running mean of the last 10 champion tests (the authors' score; Table 5)"),
        (axes[1], champion, "raw champion test return (5 episodes per new champion)"),
    ):
        _band_axes(ax, bands, colour, unfinished=unfinished, scale=scale)
        ax.set_title(title, fontsize=10)
    if target is not None:  # after both panels are drawn: the shared y-range is the data's
        _target_line(axes, target)
    axes[0].set_ylabel("return")
    _legend(axes[0], fontsize=8, loc="upper left")
    fig.suptitle(f"{env}: learning curves (mean over seeds, 95% bootstrap band; thin: single seeds)", fontsize=11)
    return _save(fig, path)


def final_scores_figure(path: Path, env: str, rows: Sequence[Mapping[str, Any]], colour: Mapping[str, Any]) -> Path:
    """IQM of the final scores with stratified bootstrap 95% CIs and the runs (left), and
    the probability of improvement over the family's plain hybrid with its CI (right; rows
    of :func:`~torchrl_sc.lab.report.analysis.final_scores`)."""
    fig = Figure(figsize=(11, 1.4 + 0.55 * max(2, len(rows))), layout="constrained")
    left, right = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    labels = [r["group"].label for r in rows]
    y = np.arange(len(rows))[::-1]
    for yi, r in zip(y, rows):
        c = colour[r["group"].label]
        if r["iqm"] is not None:
            m, lo, hi = r["iqm"]
            left.errorbar(m, yi, xerr=[[m - lo], [hi - m]], fmt="o", color=c, ms=8, capsize=4, lw=2)
            left.scatter(r["scores"], [yi - 0.2] * len(r["scores"]), color=c, marker="x", s=25, alpha=0.7)
        if r["group"].baseline:
            name = analysis.reference_names([r["group"]])
            right.text(0.25, yi, f"{name}: the baseline", ha="center", va="center", fontsize=8, color="0.35")
        if r["poi"] is not None:
            p, lo, hi = r["poi"]
            right.errorbar(p, yi, xerr=[[p - lo], [hi - p]], fmt="s", color=c, ms=7, capsize=4, lw=2)
    for ax in (left, right):
        ax.set_yticks(y, labels)
        ax.set_ylim(-0.7, len(rows) - 0.3)
        ax.grid(axis="x", alpha=0.3)
    left.set_xlabel("final score: IQM, 95% stratified bootstrap CI (x: single runs)")
    right.axvline(0.5, color="k", ls="--", lw=1)
    right.set_xlim(-0.02, 1.02)
    names = analysis.reference_names([r["group"] for r in rows])
    mixed = analysis.mixed_references([r["group"] for r in rows])
    right.set_xlabel(f"P(score > {'its family hybrid' if mixed else names}'s score), 95% CI")
    if not any(r["poi"] is not None for r in rows):
        refs = [r for r in rows if r["group"].baseline]
        unscored = analysis.reference_names([r["group"] for r in refs if not r["scores"]])
        if not refs:
            why = f"no plain {names} group to compare with"
        elif unscored:
            why = f"{unscored} has no final score yet"
        else:
            why = f"no scored group to compare with {names}"
        right.text(0.5, 0.5, why, ha="center", va="center", transform=right.transAxes)
    fig.suptitle(f"{env}: final scores (rliable)", fontsize=11)
    return _save(fig, path)


def sc_figure(
    path: Path,
    env: str,
    spearman: Mapping[str, Band],
    share: Mapping[str, Band],
    colour: Mapping[str, Any],
    *,
    unfinished: Sequence[str] = (),
) -> Path:
    """Fig. 3 analogue (Spearman's rho between surrogate and real fitness, Eq. 6) and the
    share of surrogate-ranked generations, vs frames, for the S-variants."""
    fig = Figure(figsize=(12, 4.4), layout="constrained")
    a, b = fig.subplots(1, 2)
    _band_axes(a, spearman, colour, unfinished=unfinished)
    a.axhline(0, color="k", lw=0.8)
    a.set_ylim(-1.05, 1.05)
    a.set_ylabel("Spearman's rho (Eq. 6)")
    a.set_title("surrogate accuracy on what was evaluated for real (Fig. 3)", fontsize=10)
    _band_axes(b, share, colour, unfinished=unfinished)
    b.set_ylim(-0.03, 1.03)
    b.set_ylabel("share of generations ranked by the surrogate")
    b.set_title("surrogate share (running, IC: always 0)", fontsize=10)
    _legend(a, fontsize=8, loc="lower right")
    fig.suptitle(f"{env}: SC diagnostics (mean over seeds, 95% bootstrap band; thin: single seeds)", fontsize=11)
    return _save(fig, path)


def rl_rates_figure(
    path: Path,
    env: str,
    rates: Mapping[str, Mapping[str, Band]],
    colour: Mapping[str, Any],
    *,
    returns: Mapping[str, Band] | None = None,
    shares: Mapping[str, Band] | None = None,
    unfinished: Sequence[str] = (),
) -> Path:
    """Fig. 8 analogue: accumulated rates of the synchronised RL actor being an elite,
    selected or discarded by the GA, vs frames; with ``returns``, a panel of the RL actor's
    own test return (what the GA was offered), with ``shares`` one of the RL actor's share
    of the training frames (the replay buffer's data, while it has not wrapped)."""
    extra = [p for p in (returns, shares) if p]
    fig = Figure(figsize=(13 + 4 * len(extra), 4.2), layout="constrained")
    axes = fig.subplots(1, 3 + len(extra))
    for ax, role in zip(axes, ("elite", "selected", "discarded")):
        _band_axes(ax, {label: r[role] for label, r in rates.items()}, colour, unfinished=unfinished)
        ax.set_title(f"RL actor {role}", fontsize=10)
        ax.set_ylim(-0.03, 1.03)
        if ax is not axes[0]:
            ax.tick_params(labelleft=False)
    axes[0].set_ylabel("accumulated rate")
    _legend(axes[0], fontsize=8, loc="upper right")
    if returns:
        _band_axes(axes[3], returns, colour, unfinished=unfinished)
        axes[3].set_title("RL actor test return (its test episodes each generation)", fontsize=10)
        axes[3].set_ylabel("return")
    if shares:
        ax = axes[-1]
        _band_axes(ax, shares, colour, unfinished=unfinished)
        ax.set_title("RL actor's share of the training frames (buffer)", fontsize=10)
        ax.set_ylabel("rl_frames / frames")
        ax.set_ylim(bottom=0)
    fig.suptitle(
        f"{env}: how the GA ranked the synchronised RL actor (Fig. 8; mean over seeds; thin: single seeds)", fontsize=11
    )
    return _save(fig, path)


def flops_figure(
    path: Path, paper: Sequence[tuple[str, Mapping[str, float]]], ours: Sequence[tuple[str, Mapping[str, float]]]
) -> Path:
    """Stacked FLOPs per million training frames (acting, RL updates, surrogate):
    Appendix C's Eqs. 7-9 with Table 6 (left) and what the runs spent as far as each went (right, mean
    over seeds); each bar's ``frames`` entry is what it is divided by."""
    parts = (("acting", "actor forwards (frames)"), ("learning", "RL updates"), ("surrogate", "surrogate (SC)"))
    shades = ("#9ecae1", "#3182bd", "#e6550d")
    fig = Figure(figsize=(12, 5), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    for ax, bars, title in (
        (axes[0], paper, "Appendix C, Eqs. 7-9, Table 6 (Walker2d networks, 3 M frames)"),
        (axes[1], ours, "these runs, counted from their logs (as far as each went)"),
    ):
        x = np.arange(len(bars))
        bottom = np.zeros(len(bars))
        per = np.array([max(b["frames"], 1.0) for _, b in bars], dtype=float) / 1e6
        for (key, name), shade in zip(parts, shades):
            h = np.array([b[key] for _, b in bars], dtype=float) / 1e12 / per
            ax.bar(x, h, bottom=bottom, color=shade, label=name, width=0.6)
            bottom += h
        for xi, top in zip(x, bottom):
            ax.text(xi, top, f"{top:.4g}", ha="center", va="bottom", fontsize=8)
        ax.set_xticks(x, [f"{label}\n{b['frames'] / 1e6:.3g} M frames" for label, b in bars], fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    top = max([1e-9, *(p.get_y() + p.get_height() for ax in axes for p in ax.patches)])
    axes[0].set_ylim(0, top * 1.12)
    axes[0].set_ylabel("TFLOPs (10^12) per million training frames")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=3, fontsize=9)
    fig.suptitle("FLOPs accounting (Appendix C convention), per million training frames", fontsize=11)
    return _save(fig, path)
