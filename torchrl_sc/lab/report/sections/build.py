"""The whole ``report.md``: the header, then every section in order under its heading and
the paragraph that says what its numbers are."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torchrl_sc.lab.report.figures as figures
import torchrl_sc.lab.report.stats as stats
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.costs import flops_section, time_section
from torchrl_sc.lab.report.sections.curves import curves_section, final_section
from torchrl_sc.lab.report.sections.diagnostics import sc_section
from torchrl_sc.lab.report.sections.glance import glance_section
from torchrl_sc.lab.report.sections.header import header
from torchrl_sc.lab.report.sections.provenance import provenance_section
from torchrl_sc.lab.report.sections.statistics import budget_section, ks_section, reach_section

__all__ = ["build_report"]


_GLANCE = (
    "## At a glance\n\nPer env, the headline number of each section below, one column per group "
    "(the README's Results tables are this table): frames to the paper's target on the running mean "
    "of the last 10 champion tests, the score at fixed budgets (that running mean at the last test by "
    "each budget), the KS test against the family's plain hybrid, the final score, the probability "
    "of improvement over that hybrid and the FLOPs per million frames (the FLOPs figure's bars). Each "
    "number is defined in its section."
)
_CURVES = (
    "## Learning curves (Fig. 5 analogue)\n\nLeft: the running mean of the last 10 champion tests (the "
    "authors' logged score, the final score's statistic); right: the raw champion test return (mean of "
    "5 test episodes of each new champion); vs training frames. "
    "Mean over seeds where every seed has data, with a 95% bootstrap band over seeds; thin lines are "
    "single seeds, as far as each went."
)
_REACH = (
    "## Frames to reach the paper's target (Table 5 analogue)\n\nMillions of frames until the "
    "paper's Table 5 target is reached on **the running mean of the last 10 champion tests** (the "
    "authors' logged score, their `Tracker`, and the curve Table 5 is read from): first the "
    "**seed-mean curve**'s crossing (each seed's running mean interpolated onto the seeds' logged "
    "frames in their common range, averaged, first frame `>=` the target), then the **mean of the "
    "per-seed crossings** (each seed's first logged running mean `>=` the target; given when every "
    "seed reached it). The running mean is over the last 10 champion *tests*, not rows: a generation "
    "ranked by the surrogate has no test and is in no window. Second, labelled: the same on the raw "
    "5-episode champion test (what earlier versions of this report headlined). Last: the per-seed "
    "mean on the running mean sampled as the authors' `Tracker` writes its CSV, every 4th test. "
    '"not reached by F": not within the F million frames all seeds have; for an unfinished group '
    "that is provisional. The paper's values are means over 6 runs with 3-6 M frame budgets."
)
_BUDGETS = (
    "## Score at fixed budgets\n\nEach run's running mean of the last 10 champion tests at its last "
    "test at or before the budget (1/4, 1/2, 3/4 and all of 1 M frames, or of the sweep's frame budget "
    "when it is smaller); mean over the seeds that reached the budget with a 95% percentile bootstrap "
    "CI over seeds (with 3 seeds it spans little more than the seeds' own range)."
)
_FINAL = (
    "## Final scores\n\nFinal score per run: mean of its last 10 champion tests (unfinished: so far). "
    "IQM with a stratified bootstrap 95% CI and probability of improvement over the family's plain "
    "hybrid (ERL for SERL-G/I, DDPG and the GA; PDERL for SPDERL-G/I; CEM-RL for SCEM-RL-G/I, TD3 and "
    "sep-CEM), P(X > Y) over all run pairs, with its CI (rliable; with fewer than 4 runs the IQM trims "
    "nothing and is the mean)."
)
_SC = (
    "## SC diagnostics (Figs. 3 and 8 analogues)\n\nSpearman's rho (Eq. 6) between surrogate and "
    "real fitness of what was evaluated for real; the running share of generations ranked by the "
    "surrogate (GC; IC evaluates every generation for real); the accumulated rates at which the GA "
    "made the synchronised RL actor an elite, selected it or discarded it."
)
_TIME = (
    "## Wall time and frames/s\n\nFrom `timing.json` (finished runs) or the latest `time/*` "
    "scalars (unfinished); the time shares are of the wall time.\n\n"
)


def _ks_intro() -> str:
    return (
        "## KS test on the areas under the learning curves (Table 4 analogue)\n\nPer run, the area under "
        "its running-mean curve over the frames every run of the pair covers, divided by that range (the "
        "curve's mean score there); the two-sample Kolmogorov-Smirnov test (`scipy.stats.ks_2samp`, "
        "two-sided, exact for these sizes) on the two sets of areas, for each pair Table 4 reports that "
        f"is in the sweep. With n runs per side the smallest p-value it can give is that of two sets that "
        f"do not overlap: {stats.ks_min_pvalue(3, 3):.3g} for 3 against 3 (the last column gives it for "
        f"each pair's sizes), so with 3 seeds no difference can be significant at the paper's 0.01 level. "
        f"With the paper's 6 runs per side it is {stats.ks_min_pvalue(6, 6):.3g}; Table 4 prints p-values "
        "many orders of magnitude below that, which a KS test on 6 against 6 areas cannot give: the "
        "paper's test must have compared more than one value per run."
    )


def build_report(
    root: Path,
    groups: list[Group],
    figs: Path,
    *,
    reps: int,
    points: int,
    seed: int,
    commits: list[str],
    commit_given: bool,
    title: str,
) -> str:
    """The whole ``report.md`` text; writes its figures into ``figs``."""
    colour = figures.colours(list(dict.fromkeys(g.label for g in groups)))
    envs = list(dict.fromkeys(g.env for g in groups))
    by_env = {env: [g for g in groups if g.env == env] for env in envs}
    kw = {"points": points, "reps": reps, "seed": seed}
    boot = {"reps": reps, "seed": seed}
    per_env: list[tuple[str, Callable[[str, list[Group]], str]]] = [  # a heading, then one section per env
        (_GLANCE, lambda env, gs: glance_section(env, gs, **boot)),
        (_CURVES, lambda env, gs: curves_section(env, gs, figs, colour, **kw)),
        (_REACH, reach_section),
        (_BUDGETS, lambda env, gs: budget_section(env, gs, **boot)),
        (_ks_intro(), ks_section),
        (_FINAL, lambda env, gs: final_section(env, gs, figs, colour, **boot)),
        (_SC, lambda env, gs: sc_section(env, gs, figs, colour, **kw)),
    ]
    parts = [header(root, figs.parent, groups, commits, commit_given, title)]
    for intro, section in per_env:
        parts += [intro, *(section(env, gs) for env, gs in by_env.items())]
    parts += [
        _TIME + time_section(groups),
        "## FLOPs (Appendix C)\n\n" + flops_section(groups, figs),
        "## Provenance: which code wrote which frames\n\n" + provenance_section(root, groups),
    ]
    return "\n\n".join(parts) + "\n"
