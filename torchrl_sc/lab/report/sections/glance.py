"""The report's first table per env: the headline number of each section below, one column
per group, as the README's "Results" tables show them (a README table is this one copied,
not numbers typed from the sections)."""

from __future__ import annotations

from typing import Any

import torchrl_sc.lab.report.analysis as analysis
import torchrl_sc.lab.report.figures as figures
from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.costs import flops_per_million
from torchrl_sc.lab.report.sections.markdown import (
    budget_cell,
    final_mean_cell,
    improvement_cell,
    millions,
    paper_cell,
    pvalue_cell,
    reach_cell,
    seed_reach_cell,
    table,
    versus,
)

__all__ = ["glance_section", "group_name"]


def group_name(group: Group) -> str:
    """A group's column name: the paper's name of a plain algorithm (``"SERL-G"``), else
    its label with the options; ``(k of n unfinished)`` where runs are still going.

    Examples:
        >>> group_name(Group("Hopper-v5", "spderl-g", (), [])), group_name(Group("Hopper-v5", "serl-g", (("sc.x", 0.2),), []))
        ('SPDERL-G', 'serl-g sc.x=0.2')
    """
    name = ALGORITHMS[group.algo].name if not group.options and group.algo in ALGORITHMS else group.label
    unfinished = sum(not r.finished for r in group.runs)
    return name + (f" ({unfinished} of {len(group.runs)} unfinished)" if unfinished else "")


def _per_seed(cell: dict[str, Any] | None) -> str:
    if cell is not None and cell["seed_mean"] is not None and len(cell["seeds"]) > 1:
        return f"{seed_reach_cell(cell)} (mean {millions(cell['seed_mean'])})"
    return seed_reach_cell(cell)


def _flops(group: Group) -> str:
    per_million = flops_per_million(group)
    return "n/a" if per_million is None else f"{per_million / 1e12:.1f} T"


def _ks_cells(groups: list[Group], env: str, mixed: bool) -> list[str]:
    """Each group's KS p-value against its reference (:attr:`Group.reference`): the pair of
    the KS section whose first is the group and whose second its reference."""
    pairs = {(r["method"].algo, r["baseline"].algo): r for r in analysis.ks_table(groups, env)}
    cells = []
    for g in groups:
        row = pairs.get((g.algo, g.reference)) if not g.options else None
        if row is None:
            cells.append("-")
            continue
        cells.append(pvalue_cell(row["p"]) + versus(g, mixed))
    return cells


def glance_section(env: str, groups: list[Group], *, reps: int, seed: int) -> str:
    """``env``'s at-a-glance table: rows are the sections' headline numbers (frames to the
    Table 5 target on the running mean, per seed, the paper's value, the raw test's
    crossing, the score at each fixed budget, the KS p-value against the family's plain
    hybrid, the final score, the probability of improvement, FLOPs per million frames),
    columns the groups, each cell the same number as in its section.

    Args:
        env: the env.
        groups: that env's groups, in the report's order.
        reps: bootstrap resamples (as the sections' own).
        seed: the bootstraps' seed (as the sections' own: the same numbers).
    """
    mixed = analysis.mixed_references(groups)
    sizes = {len(g.runs) for g in groups}
    corner = f"{env}, {len(groups[0].runs)} seeds" if len(sizes) == 1 else env
    rows: list[list[str]] = []
    if len(sizes) > 1:  # then each column says which seeds it has
        rows.append(["seeds", *(", ".join(map(str, g.seeds)) for g in groups)])
    reach = analysis.reach_table(groups, env)
    target = reach["target"]
    if target is not None:
        cells = reach["rows"]
        t = f"{target:,.0f}" if abs(target) >= 1000 else f"{target:g}"
        rows += [
            [
                f"**frames to {t}, running mean, seed-mean curve (M)**",
                *(reach_cell(c["running"], not c["group"].finished) for c in cells),
            ],
            [f"frames to {t}, running mean, per seed (M)", *(_per_seed(c["running"]) for c in cells)],
            [
                "the paper's Table 5, 6 runs (M)",
                *(paper_cell(c["paper"]) for c in cells),
            ],
            [
                f"second: frames to {t}, raw champion test, seed-mean curve (M)",
                *(reach_cell(c["raw"], not c["group"].finished, bold=False) for c in cells),
            ],
        ]
    budget = analysis.budget_scores(groups, env, reps=reps, seed=seed)
    scale, unit = figures.frame_unit(max(budget["budgets"]))
    for i, b in enumerate(budget["budgets"]):
        name = f"score at {b / scale:g}{unit} frames, mean [95% bootstrap CI]"
        rows.append([name, *(budget_cell(r["cells"][i], len(r["group"].runs)) for r in budget["rows"])])
    refs = analysis.reference_names(groups)
    rows.append(
        [f"Table 4 analogue: KS p-value of the areas under the curves, vs {refs}", *_ks_cells(groups, env, mixed)]
    )
    finals = analysis.final_scores(groups, env, reps=reps, seed=seed)
    reached = [f for r in finals for f in r["frames"]]
    at = f" (at {millions(min(reached) / 1e6)}-{millions(max(reached) / 1e6)} M)" if reached else ""
    rows.append([f"final score{at}, mean ± std", *(final_mean_cell(r) for r in finals)])
    rows.append(
        [
            f"P(improvement over {refs}) [95% CI]",
            *(improvement_cell(r, mixed) for r in finals),
        ]
    )
    rows.append(["FLOPs per million frames (Appendix C convention)", *(_flops(g) for g in groups)])
    return f"### {env}\n\n" + table([corner, *(group_name(g) for g in groups)], rows)
