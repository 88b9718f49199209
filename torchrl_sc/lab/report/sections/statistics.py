"""The tables of the scores' statistics: frames to the paper's target (Table 5 analogue),
scores at fixed budgets, and the KS test on the areas under the curves (Table 4 analogue)."""

from __future__ import annotations

import torchrl_sc.lab.report.analysis as analysis
import torchrl_sc.lab.report.figures as figures
from torchrl_sc.lab.report.paper import TRACKER_CSV_EVERY
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.markdown import (
    budget_cell,
    paper_cell,
    pvalue_cell,
    reach_cell,
    seed_mean_cell,
    seed_reach_cell,
    seeds_used,
    table,
)

__all__ = ["budget_section", "ks_section", "reach_section"]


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
                reach_cell(run, not g.finished),
                seed_mean_cell(run),
                seed_reach_cell(run),
                paper_cell(row["paper"]),
                reach_cell(raw, not g.finished),
                seed_reach_cell(raw),
                seed_mean_cell(run, "csv_seed_mean"),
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


def budget_section(env: str, groups: list[Group], *, reps: int, seed: int) -> str:
    t = analysis.budget_scores(groups, env, reps=reps, seed=seed)
    scale, unit = figures.frame_unit(max(t["budgets"]))
    names = [f"{b / scale:g}{unit}" for b in t["budgets"]]
    rows = []
    for row in t["rows"]:
        g = row["group"]
        rows.append([g.label, *(budget_cell(c, len(g.runs)) for c in row["cells"])])
    header = ["group", *(f"at {n} frames: mean [95% CI]" for n in names)]
    return f"### {env}\n\n" + table(header, rows)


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
                pvalue_cell(r["p"]),
                pvalue_cell(r["min_p"]),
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
