"""The figures of the scores: learning curves (Fig. 5 analogue) and final scores (rliable)."""

from __future__ import annotations

from pathlib import Path

import torchrl_sc.lab.report.analysis as analysis
import torchrl_sc.lab.report.figures as figures
from torchrl_sc.lab.report.paper import env_name
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.markdown import (
    final_mean_cell,
    group_status,
    improvement_cell,
    iqm_cell,
    millions,
    seeds_used,
    slug,
    table,
)

__all__ = ["curves_section", "final_section"]


def curves_section(
    env: str, groups: list[Group], figs: Path, colour: dict, *, points: int, reps: int, seed: int
) -> str:
    kw = {"points": points, "reps": reps, "seed": seed}
    champion = {g.label: analysis.score_band(g, "champion_return", **kw) for g in groups}
    final = {g.label: analysis.score_band(g, "final_score", **kw) for g in groups}
    target = analysis.TABLE5_TARGETS.get(env_name(env))
    unfinished = [g.label for g in groups if not g.finished]
    name = f"curves_{slug(env)}.png"
    figures.learning_curves(figs / name, env, champion, final, colour, target=target, unfinished=unfinished)
    return f"### {env}\n\n![{env} learning curves](figures/{name})"


def final_section(env: str, groups: list[Group], figs: Path, colour: dict, *, reps: int, seed: int) -> str:
    rows = analysis.final_scores(groups, env, reps=reps, seed=seed)
    name = f"final_scores_{slug(env)}.png"
    figures.final_scores_figure(figs / name, env, rows, colour)
    body = []
    mixed = analysis.mixed_references(groups)  # then each cell names its reference
    for r in rows:
        body.append(
            [
                r["group"].label,
                seeds_used(len(r["scores"]), len(r["group"].runs)),
                final_mean_cell(r),
                iqm_cell(r),
                improvement_cell(r, mixed),
                ", ".join(f"{s:.1f} ({millions(f / 1e6)} M)" for s, f in zip(r["scores"], r["frames"])),
                group_status(r["group"]),
            ]
        )
    header = [
        "group",
        "n",
        "mean ± std",
        "IQM [95% CI]",
        f"P(improvement over {analysis.reference_names(groups)}) [95% CI]",
        "runs (at frames)",
        "status",
    ]
    return f"### {env}\n\n" + table(header, body) + f"\n\n![{env} final scores](figures/{name})"
