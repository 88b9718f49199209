"""The tables of the scores' statistics: frames to the paper's target (Table 5 analogue),
scores at fixed budgets, and the KS test on the areas under the curves (Table 4 analogue)."""

from __future__ import annotations

from typing import Any

import torchrl_sc.lab.report.analysis as analysis
import torchrl_sc.lab.report.figures as figures
from torchrl_sc.lab.report.paper import TRACKER_CSV_EVERY
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.markdown import millions, seeds_used, table

__all__ = ["budget_section", "ks_section", "reach_section"]


def _seed_mean(cell: dict[str, Any] | None, key: str = "seed_mean") -> str:
    if cell is None:
        return "n/a"
    if cell[key] is not None:
        return millions(cell[key])
    seeds = cell["csv_seeds" if key == "csv_seed_mean" else "seeds"]
    return f"{sum(s is not None for s in seeds)} of {len(seeds)} seeds reached it"


def _reach(cell: dict[str, Any] | None, unfinished: bool) -> str:
    if cell is None:
        return "n/a"
    if cell["frames"] is not None:
        return f"**{millions(cell['frames'])}**"
    if cell["horizon"] is None:
        return "no common frames"
    return f"not reached by {millions(cell['horizon'])}" + (" (unfinished)" if unfinished else "")


def _seed_reach(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "n/a"
    return ", ".join(
        millions(f) if f is not None else f"n.r. ({millions(h)})" for f, h in zip(cell["seeds"], cell["seed_horizons"])
    )


def reach_section(env: str, groups: list[Group]) -> str:
    t = analysis.reach_table(groups, env)
    if t["target"] is None:
        return f"### {env}\n\nThe paper gives no target score for {env}: no Table 5 analogue."
    rows = []
    for row in t["rows"]:
        g = row["group"]
        run, raw = row["running"], row["raw"]
        rows.append(
            [
                g.label,
                seeds_used(row["used"], len(g.runs)),
                _reach(run, not g.finished),
                _seed_mean(run),
                _seed_reach(run),
                "n/a" if row["paper"] is None else f"{row['paper']:.3f}",
                _reach(raw, not g.finished),
                _seed_reach(raw),
                _seed_mean(run, "csv_seed_mean"),
            ]
        )
    header = [
        "group",
        "n",
        f"running mean to {t['target']:g}: seed-mean curve (M)",
        "running mean: mean of per-seed crossings (M)",
        "running mean, per seed (M)",
        "paper, Table 5 (M)",
        "raw champion test: seed-mean curve (M)",
        "raw, per seed (M)",
        f"running mean as the authors' Tracker writes it (every {TRACKER_CSV_EVERY}th test): mean of per-seed crossings (M)",
    ]
    return f"### {env}\n\n" + table(header, rows)


def _ci(cell: dict[str, Any], runs: int) -> str:
    if not cell["n"]:
        return "not reached"
    n = "" if cell["n"] == runs else f" ({cell['n']} of {runs} seeds got there)"
    return f"{cell['mean']:.1f} [{cell['low']:.1f}, {cell['high']:.1f}]{n}"


def budget_section(env: str, groups: list[Group], *, reps: int, seed: int) -> str:
    t = analysis.budget_scores(groups, env, reps=reps, seed=seed)
    scale, unit = figures.frame_unit(max(t["budgets"]))
    names = [f"{b / scale:g}{unit}" for b in t["budgets"]]
    rows = []
    for row in t["rows"]:
        g = row["group"]
        rows.append([g.label, *(_ci(c, len(g.runs)) for c in row["cells"])])
    header = ["group", *(f"at {n} frames: mean [95% CI]" for n in names)]
    return f"### {env}\n\n" + table(header, rows)


def _pvalue(p: float | None) -> str:
    return "n/a" if p is None else f"{p:.3g}"


def ks_section(env: str, groups: list[Group]) -> str:
    rows = analysis.ks_table(groups, env)
    if not rows:
        return f"### {env}\n\nNo pair of Table 4 (an S-variant and its baseline, or the two S-variants) in this env."
    body = []
    for r in rows:
        a, b = r["method"], r["baseline"]
        if r["low"] is None:
            span = "no common frames"
        else:
            scale, unit = figures.frame_unit(r["high"])
            span = f"{r['low'] / scale:.4g}-{r['high'] / scale:.4g}{unit}"
        body.append(
            [
                f"{a.label} vs {b.label}",
                f"{len(a.runs)} / {len(b.runs)}",
                span,
                ", ".join(f"{x:.1f}" for x in r["areas"][0]) or "n/a",
                ", ".join(f"{x:.1f}" for x in r["areas"][1]) or "n/a",
                _pvalue(r["p"]),
                _pvalue(r["min_p"]),
            ]
        )
    header = [
        "pair",
        "runs",
        "frames",
        "area per run, first (mean score over the range)",
        "area per run, second",
        "KS p-value",
        "smallest attainable p",
    ]
    return f"### {env}\n\n" + table(header, body)
