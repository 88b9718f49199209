"""What the runs cost: wall time and frames/s, and FLOPs (Appendix C)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import torchrl_sc.lab.report.analysis as analysis
import torchrl_sc.lab.report.figures as figures
from torchrl_sc.lab.report.accounting import UnknownEnvSizes, paper_flops, run_flops
from torchrl_sc.lab.report.paper import TABLE6
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.markdown import duration, num, table

__all__ = ["flops_per_million", "flops_section", "group_flops", "time_section"]


def time_section(groups: list[Group]) -> str:
    rows = []
    for g in groups:
        for r in g.runs:
            t = analysis.run_time(r)
            share = " / ".join(
                f"{100 * t['share'].get(k, 0.0):.0f}" for k in ("env", "updates", "surrogate", "evolution", "test")
            )
            rows.append(
                [
                    g.env,
                    g.label,
                    r.seed,
                    r.status,
                    f"{r.frames:,}",
                    duration(t["wall_s"]),
                    num(t["fps"], ".0f"),
                    share,
                ]
            )
    return table(
        [
            "env",
            "group",
            "seed",
            "status",
            "frames",
            "wall time",
            "frames/s",
            "time % env / updates / surrogate / evolution / test",
        ],
        rows,
    )


_SWAPPED = (
    "**Eqs. 8 and 9: the labels are swapped.** The paper prints Eq. 8 (`G_s n k`) as SERL-I and "
    "Eq. 9 (`G n_c k`) as SERL-G. By the definitions, the generation-based control (Alg. 2, SERL-G) "
    "ranks a whole generation of `n` individuals by the surrogate in the `G_s` generations it draws "
    "(probability `x`), and the individual-based control (Alg. 3, SERL-I) scores `n_c = n + alpha n` "
    "candidates by the surrogate in every one of its `G` generations. Table 6's `G_s = 390 > G = 240` "
    "agrees: surrogate generations cost no frames, so SERL-G runs more generations in 3 M frames. "
    "The counts of these runs below (surrogate generations / all generations) show the same pattern: "
    "a GC run scores `n` in its surrogate generations, an IC run `n_c` in nearly all of its generations."
)
_CONVENTION = (
    "FLOPs these runs spent, as far as each went, counted from their logs in the same convention (mean over seeds; "
    "`A_f`, `C_f` from `torchrl_sc.flops` on the networks each config builds; acting = training frames x "
    "A_f, test episodes not counted; RL updates = `updates` x b (2 A_f + 3 C_f + C_b + A_b); surrogate = "
    "individuals x min(k, buffer) states x (A_f + C_f) in SC's own evaluations; accuracy tracking for "
    "Eq. 6 is not part of SC and is listed apart, not in the total; PDERL's genetic operators and "
    "CEM-RL's TD3 are not in Appendix C and not counted):"
)
_RUN_HEADER = [
    "env",
    "group",
    "n",
    "frames",
    "updates",
    "SC gens / gens",
    "A_f / C_f",
    "acting FLOPs",
    "update FLOPs",
    "surrogate FLOPs",
    "surrogate share",
    "total FLOPs",
    "accuracy tracking FLOPs",
]


def _analytic_rows(p: dict[str, float]) -> list[list[str]]:
    """Appendix C's equations with Table 6's values (``p``: :func:`paper_flops`)."""
    return [
        ["Eq. 7, ERL: T (A_f + b (2 A_f + 3 C_f + C_b + A_b))", f"{p['F_ERL']:.4e}", "—", "ERL"],
        [
            "Eq. 8: F_ERL + G_s n k (A_f + C_f)",
            f"{p['F_eq8']:.4e}",
            f"{p['eq8_surrogate']:.4e}",
            "printed SERL(I); by Alg. 2 SERL-G",
        ],
        [
            "Eq. 9: F_ERL + G n_c k (A_f + C_f)",
            f"{p['F_eq9']:.4e}",
            f"{p['eq9_surrogate']:.4e}",
            "printed SERL(G); by Alg. 3 SERL-I",
        ],
    ]


def _group_row(g: Group, m: dict[str, float], n: int) -> list[str]:
    """One group's row of the counted FLOPs (``m``: the means over its ``n`` counted runs)."""
    share = m["surrogate"] / m["total"] if m["total"] else 0.0
    return [
        g.env,
        g.label,
        n,
        f"{m['frames']:,.0f}",
        f"{m['updates']:,.0f}",
        f"{m['sc_generations']:.0f} / {m['generations']:.0f}",
        f"{m['A_f']:,.0f} / {m['C_f']:,.0f}",
        f"{m['acting']:.3e}",
        f"{m['learning']:.3e}",
        f"{m['surrogate']:.3e}",
        f"{100 * share:.1f}%",
        f"{m['total']:.3e}",
        f"{m['accuracy']:.2e}",
    ]


def group_flops(group: Group) -> tuple[dict[str, float] | None, int, list[str]]:
    """The FLOPs ``group``'s runs spent (:func:`~torchrl_sc.lab.report.accounting.run_flops`),
    each quantity the mean over its counted runs (``None`` where none was counted: the
    CEM-RL family, or no env sizes), how many runs were counted, and why a run was left out."""
    counted, unknown = [], []
    for r in group.runs:
        try:
            c = run_flops(r)
        except UnknownEnvSizes as err:
            unknown.append(str(err))
            continue
        if c is not None:
            counted.append(c)
    if not counted:
        return None, 0, unknown
    return {k: float(np.mean([c[k] for c in counted])) for k in counted[0]}, len(counted), unknown


def flops_per_million(group: Group) -> float | None:
    """``group``'s FLOPs per million training frames: its mean total over its mean frames,
    the height of its bar in the FLOPs figure (``None`` where nothing was counted)."""
    m, _, _ = group_flops(group)
    return m["total"] / max(m["frames"], 1.0) * 1e6 if m else None


def _counted(groups: list[Group]) -> tuple[list[list[str]], list[tuple[str, dict[str, float]]], list[str]]:
    """The FLOPs the runs spent: the table's rows, the figure's bars (one per group, the
    means over its counted runs) and why a run was left out."""
    per_group, bars, unknown = [], [], []
    for g in groups:
        m, n, left_out = group_flops(g)
        unknown += left_out
        if m is None:
            continue
        bars.append((f"{g.label} ({g.env})", m))
        per_group.append(_group_row(g, m, n))
    return per_group, bars, unknown


def _paper_bars(p: dict[str, float]) -> list[tuple[str, dict[str, float]]]:
    t = TABLE6
    base = {"frames": t["T"], "acting": t["T"] * t["A_f"], "learning": p["F_ERL"] - t["T"] * t["A_f"]}
    return [
        ("ERL (Eq. 7)", {**base, "surrogate": 0.0}),
        ("SERL-G (Eq. 8, printed I)", {**base, "surrogate": p["eq8_surrogate"]}),
        ("SERL-I (Eq. 9, printed G)", {**base, "surrogate": p["eq9_surrogate"]}),
    ]


def flops_section(groups: list[Group], figs: Path) -> str:
    p = paper_flops()
    symbols = ", ".join(f"{k} = {v:,}" for k, v in TABLE6.items())
    per_group, bars, unknown = _counted(groups)
    name = "flops.png"
    figures.flops_figure(figs / name, _paper_bars(p), bars)
    lines = [
        "Appendix C, with Table 6's values (" + symbols + "):",
        "",
        table(["equation", "FLOPs", "surrogate term", "label"], _analytic_rows(p)),
        "",
        _SWAPPED,
        "",
        _CONVENTION,
        "",
        table(_RUN_HEADER, per_group) if per_group else "No run of a DDPG-based family: nothing counted.",
        "",
        *(
            [f"Left out (no exported model yet, and the env does not load here): {'; '.join(unknown)}", ""]
            if unknown
            else []
        ),
        f"![FLOPs](figures/{name})",
    ]
    return "\n".join(lines)
