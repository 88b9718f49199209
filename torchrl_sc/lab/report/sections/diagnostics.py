"""SC diagnostics (Figs. 3 and 8 analogues): the surrogate's rank correlation and share,
and the RL actor's rates and returns."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import torchrl_sc.lab.report.analysis as analysis
import torchrl_sc.lab.report.figures as figures
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.markdown import num, slug, table

__all__ = ["sc_section"]

_SC = ("serl-g", "serl-i", "spderl-g", "spderl-i", "scemrl-g", "scemrl-i")


def _last_quarter_means(group: Group, scalar: str) -> list[float]:
    """Per run of ``group`` that logged ``scalar``: the mean over the last quarter of its logs."""
    series = [r.scalar(scalar)[1] for r in group.runs]
    return [float(np.nanmean(v[len(v) * 3 // 4 :])) for v in series if v.size]


def _sc_row(g: Group) -> list:
    """One S-variant group's row: Spearman's rho late in the runs, the surrogate's share,
    the frames it saved, the fallbacks and IC's kept candidates."""
    late, kept_late = (_last_quarter_means(g, name) for name in ("sc/spearman", "sc/kept_candidates"))

    def last(name: str) -> list[float]:
        return [float(r.scalar(name)[1][-1]) for r in g.runs if r.scalar(name)[1].size]

    return [
        g.label,
        len(g.runs),
        _num_mean(late, ".2f"),
        _num_mean(last("sc/surrogate_share"), ".2f"),
        _num_mean(last("sc/real_frames_saved"), ",.0f"),
        _num_mean(last("sc/fallback"), ".0f"),
        _num_mean(kept_late, ".1f"),
    ]


def _num_mean(values: list[float], fmt: str) -> str:
    return num(float(np.mean(values)) if values else None, fmt)


def sc_section(env: str, groups: list[Group], figs: Path, colour: dict, *, points: int, reps: int, seed: int) -> str:
    kw = {"points": points, "reps": reps, "seed": seed}
    sc = [g for g in groups if g.algo in _SC]
    rl = [g for g in groups if any(r.scalar("rl/elite_rate")[0].size for r in g.runs)]
    out = [f"### {env}"]
    unfinished = [g.label for g in groups if not g.finished]
    if sc:
        spearman = {g.label: analysis.scalar_band(g, "sc/spearman", **kw) for g in sc}
        share = {g.label: analysis.scalar_band(g, "sc/surrogate_share", **kw) for g in sc}
        name = f"sc_{slug(env)}.png"
        figures.sc_figure(figs / name, env, spearman, share, colour, unfinished=unfinished)
        rows = [_sc_row(g) for g in sc]
        out += [
            table(
                [
                    "group",
                    "n",
                    "Spearman rho, last quarter of its logs",
                    "surrogate share (end)",
                    "real frames saved (GC estimate)",
                    "fallbacks",
                    "IC: candidates kept per generation, last quarter",
                ],
                rows,
            ),
            f"![{env} SC diagnostics](figures/{name})",
        ]
    else:
        out.append("No S-variant in this env: no surrogate diagnostics.")
    if rl:
        rates = {
            g.label: {
                role: analysis.scalar_band(g, f"rl/{role}_rate", **kw) for role in ("elite", "selected", "discarded")
            }
            for g in rl
        }
        returns = {g.label: analysis.score_band(g, "rl_return", **kw) for g in rl}
        shares = {g.label: analysis.rl_share_band(g, **kw) for g in rl}
        name = f"rl_rates_{slug(env)}.png"
        figures.rl_rates_figure(figs / name, env, rates, colour, returns=returns, shares=shares, unfinished=unfinished)
        out += [_rl_actor_table(rl), f"![{env} RL actor rates](figures/{name})"]
    return "\n\n".join(out)


def _rl_actor_table(groups: list[Group]) -> str:
    """The RL actor by quarter of each run's frames: its noise-free test return (mean over
    the quarter's generations, then over seeds) and its share of the training frames at the
    quarter's end (the buffer's data while it has not wrapped), so that an RL actor that
    stays weak in one hybrid and not in another can be read next to the data it learns from."""
    rows = []
    for g in groups:
        quarters: list[list[float]] = [[] for _ in range(4)]
        shares: list[list[float]] = [[] for _ in range(4)]
        for r in g.runs:
            f, v = r.curve("rl_return")
            sf, sv = analysis.rl_frame_share(r)
            if not f.size or not sf.size:
                continue
            edges = np.linspace(0.0, float(f[-1]), 5)
            for q in range(4):
                inside = (f > edges[q]) & (f <= edges[q + 1]) if q else (f <= edges[1])
                if inside.any():
                    quarters[q].append(float(np.mean(v[inside])))
                upto = sv[sf <= edges[q + 1]]
                if upto.size:
                    shares[q].append(float(upto[-1]))
        cells = [
            f"{num(float(np.mean(a)) if a else None, '.0f')} / {num(100 * float(np.mean(b)) if b else None, '.1f')}%"
            for a, b in zip(quarters, shares)
        ]
        rows.append([g.label, str(len(g.runs)), *cells])
    head = ["group", "n", *(f"quarter {q}: RL test return / RL share of frames" for q in range(1, 5))]
    return "RL actor by quarter of each run's frames (seed means):\n\n" + table(head, rows)
