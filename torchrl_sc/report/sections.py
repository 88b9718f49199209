"""The sections of ``report.md``: markdown tables and embedded figures, one section per
part of issue 16's report (learning curves, Table 5, final scores, SC diagnostics, wall
time, FLOPs)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import torchrl_sc.report.analysis as analysis
import torchrl_sc.report.figures as figures
from torchrl_sc.report.accounting import UnknownEnvSizes, paper_flops, run_flops
from torchrl_sc.report.paper import TABLE6, env_name
from torchrl_sc.report.runs import Group

__all__ = ["build_report", "table"]

_SC = ("serl-g", "serl-i", "spderl-g", "spderl-i", "scemrl-g", "scemrl-i")


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A markdown table.

    Examples:
        >>> print(table(["a", "b"], [[1, "x"]]))
        | a | b |
        |---|---|
        | 1 | x |
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in text)


def _num(x: float | None, fmt: str = ".1f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _m(x: float) -> str:
    """Millions of frames: 3 decimals (Table 5's), 3 significant digits below 0.01 M."""
    return f"{x:.3f}" if x >= 0.01 else f"{x:.3g}"


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "n/a"
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.2f} h"


def _reach(cell: dict[str, Any] | None, unfinished: bool) -> str:
    if cell is None:
        return "n/a"
    if cell["frames"] is not None:
        return f"**{_m(cell['frames'])}**"
    if cell["horizon"] is None:
        return "no common frames"
    return f"not reached by {_m(cell['horizon'])}" + (" (unfinished)" if unfinished else "")


def _seed_reach(cell: dict[str, Any] | None) -> str:
    if cell is None:
        return "n/a"
    return ", ".join(
        _m(f) if f is not None else f"n.r. ({_m(h)})" for f, h in zip(cell["seeds"], cell["seed_horizons"])
    )


def _n(used: int, runs: int) -> str:
    """The seeds a mean averages, of the group's runs (a just-started one has no data yet)."""
    return str(runs) if used == runs else f"{used} of {runs}"


def _status(group: Group) -> str:
    done = sum(r.finished for r in group.runs)
    if done == len(group.runs):
        return "finished"
    return f"{len(group.runs) - done} of {len(group.runs)} unfinished"


def _not_started(root: Path, read: set[str]) -> tuple[list[str], int]:
    """The runs ``root/sweep.json`` lists that are not among the run folders the report
    ``read`` (a sweep stopped before their turn), and how many it lists; ``([], 0)``
    without a ``sweep.json``.

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "sweep.json").write_text('{"runs": {"a": {}, "b": {}}}')
        >>> _not_started(d, {"a"})
        (['b'], 2)
    """
    try:
        listed = json.loads((root / "sweep.json").read_text())["runs"]
    except (OSError, ValueError, KeyError, TypeError):
        return [], 0
    if not isinstance(listed, dict):
        return [], 0
    return [name for name in listed if name not in read], len(listed)


def _header(root: Path, groups: list[Group], commits: list[str], commit_given: bool, title: str) -> str:
    runs = [r for g in groups for r in g.runs]
    missing, listed = _not_started(root, {r.path.relative_to(root).as_posix() for r in runs})
    unfinished = [r for r in runs if not r.finished]
    rows = [
        [
            g.env,
            g.label,
            ", ".join(map(str, g.seeds)),
            f"{max(r.budget for r in g.runs):,}",
            ", ".join(f"{r.frames:,}" for r in g.runs),
            _status(g),
        ]
        for g in groups
    ]
    if commits:
        commit = ", ".join(f"`{c}`" for c in commits) + (
            " (given with `commit=`, not recorded by the runs)" if commit_given else ""
        )
    else:
        commit = "not recorded in the run folders (give `commit=` to name it)"
    lines = [
        f"# {title}",
        "",
        f"- sweep folder: `{root}`",
        f"- code commit(s): {commit}",
        f"- runs: {len(runs)} in {len(groups)} groups; {len(runs) - len(unfinished)} finished, "
        f"{len(unfinished)} unfinished (read as far as they go, marked below)",
        *(
            [f"- not started yet: {len(missing)} of the {listed} runs `sweep.json` lists ({', '.join(missing)})"]
            if missing
            else []
        ),
        f"- envs: {', '.join(sorted({g.env for g in groups}))}; seeds: {', '.join(map(str, sorted({r.seed for r in runs})))}",
        "",
        table(["env", "group", "seeds", "frame budget", "frames reached", "status"], rows),
        "",
        "Definitions of every number below: `docs/reports.md`. A group is the runs of one env, "
        "algorithm and set of options; its seeds are the replicates.",
    ]
    return "\n".join(lines)


def _curves(env: str, groups: list[Group], figs: Path, colour: dict, *, points: int, reps: int, seed: int) -> str:
    kw = {"points": points, "reps": reps, "seed": seed}
    champion = {g.label: analysis.score_band(g, "champion_return", **kw) for g in groups}
    final = {g.label: analysis.score_band(g, "final_score", **kw) for g in groups}
    target = analysis.TABLE5_TARGETS.get(env_name(env))
    unfinished = [g.label for g in groups if not g.finished]
    name = f"curves_{_slug(env)}.png"
    figures.learning_curves(figs / name, env, champion, final, colour, target=target, unfinished=unfinished)
    return f"### {env}\n\n![{env} learning curves](figures/{name})"


def _reach_section(env: str, groups: list[Group]) -> str:
    t = analysis.reach_table(groups, env)
    target = "no target in the paper" if t["target"] is None else f"{t['target']:g}"
    erl = (
        "no plain ERL group"
        if t["erl_score"] is None
        else f"{t['erl_score']:.1f}" + ("" if t["erl_finished"] else " (ERL unfinished: its score so far)")
    )
    rows = []
    for row in t["rows"]:
        g = row["group"]
        rows.append(
            [
                g.label,
                _n(row["used"], len(g.runs)),
                _reach(row["target"], not g.finished),
                _seed_reach(row["target"]),
                "n/a" if row["paper"] is None else f"{row['paper']:.3f}",
                _reach(row["erl"], not g.finished),
                _seed_reach(row["erl"]),
            ]
        )
    header = [
        "group",
        "n",
        f"to target {target} (M)",
        "per seed (M)",
        "paper, Table 5 (M)",
        f"to ERL's final {erl} (M)",
        "per seed (M)",
    ]
    return f"### {env}\n\n" + table(header, rows)


def _final_section(env: str, groups: list[Group], figs: Path, colour: dict, *, reps: int, seed: int) -> str:
    rows = analysis.final_scores(groups, env, reps=reps, seed=seed)
    name = f"final_scores_{_slug(env)}.png"
    figures.final_scores_figure(figs / name, env, rows, colour)
    body = []
    for r in rows:
        iqm = "n/a" if r["iqm"] is None else f"{r['iqm'][0]:.1f} [{r['iqm'][1]:.1f}, {r['iqm'][2]:.1f}]"
        poi = "—" if r["poi"] is None else f"{r['poi'][0]:.2f} [{r['poi'][1]:.2f}, {r['poi'][2]:.2f}]"
        mean = "n/a" if not r["scores"] else f"{r['mean']:.1f}" + (f" ± {r['std']:.1f}" if len(r["scores"]) > 1 else "")
        body.append(
            [
                r["group"].label,
                _n(len(r["scores"]), len(r["group"].runs)),
                mean,
                iqm,
                poi,
                ", ".join(f"{s:.1f} ({_m(f / 1e6)} M)" for s, f in zip(r["scores"], r["frames"])),
                _status(r["group"]),
            ]
        )
    header = [
        "group",
        "n",
        "mean ± std",
        "IQM [95% CI]",
        "P(improvement over ERL) [95% CI]",
        "runs (at frames)",
        "status",
    ]
    return f"### {env}\n\n" + table(header, body) + f"\n\n![{env} final scores](figures/{name})"


def _last_quarter_means(group: Group, scalar: str) -> list[float]:
    """Per run of ``group`` that logged ``scalar``: the mean over the last quarter of its logs."""
    series = [r.scalar(scalar)[1] for r in group.runs]
    return [float(np.nanmean(v[len(v) * 3 // 4 :])) for v in series if v.size]


def _sc_section(env: str, groups: list[Group], figs: Path, colour: dict, *, points: int, reps: int, seed: int) -> str:
    kw = {"points": points, "reps": reps, "seed": seed}
    sc = [g for g in groups if g.algo in _SC]
    rl = [g for g in groups if any(r.scalar("rl/elite_rate")[0].size for r in g.runs)]
    out = [f"### {env}"]
    unfinished = [g.label for g in groups if not g.finished]
    if sc:
        spearman = {g.label: analysis.scalar_band(g, "sc/spearman", **kw) for g in sc}
        share = {g.label: analysis.scalar_band(g, "sc/surrogate_share", **kw) for g in sc}
        name = f"sc_{_slug(env)}.png"
        figures.sc_figure(figs / name, env, spearman, share, colour, unfinished=unfinished)
        rows = []
        for g in sc:
            late, kept_late = (_last_quarter_means(g, name) for name in ("sc/spearman", "sc/kept_candidates"))
            last = lambda name: [float(r.scalar(name)[1][-1]) for r in g.runs if r.scalar(name)[1].size]  # noqa: B023
            rows.append(
                [
                    g.label,
                    len(g.runs),
                    _num(float(np.mean(late)) if late else None, ".2f"),
                    _num(float(np.mean(last("sc/surrogate_share"))) if last("sc/surrogate_share") else None, ".2f"),
                    _num(
                        float(np.mean(last("sc/real_frames_saved"))) if last("sc/real_frames_saved") else None, ",.0f"
                    ),
                    _num(float(np.mean(last("sc/fallback"))) if last("sc/fallback") else None, ".0f"),
                    _num(float(np.mean(kept_late)) if kept_late else None, ".1f"),
                ]
            )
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
        name = f"rl_rates_{_slug(env)}.png"
        figures.rl_rates_figure(figs / name, env, rates, colour, returns=returns, unfinished=unfinished)
        out.append(f"![{env} RL actor rates](figures/{name})")
    return "\n\n".join(out)


def _time_section(groups: list[Group]) -> str:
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
                    _duration(t["wall_s"]),
                    _num(t["fps"], ".0f"),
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


def _flops_section(groups: list[Group], figs: Path) -> str:
    p = paper_flops()
    t = TABLE6
    analytic = [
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
    symbols = ", ".join(f"{k} = {v:,}" for k, v in t.items())
    per_group, bars, unknown = [], [], []
    for g in groups:
        counted = []
        for r in g.runs:
            try:
                c = run_flops(r)
            except UnknownEnvSizes as err:
                unknown.append(str(err))
                continue
            if c is not None:
                counted.append(c)
        if not counted:
            continue
        m = {k: float(np.mean([c[k] for c in counted])) for k in counted[0]}
        bars.append((f"{g.label} ({g.env})", m))
        share = m["surrogate"] / m["total"] if m["total"] else 0.0
        per_group.append(
            [
                g.env,
                g.label,
                len(counted),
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
        )
    name = "flops.png"
    base = {"frames": t["T"], "acting": t["T"] * t["A_f"], "learning": p["F_ERL"] - t["T"] * t["A_f"]}
    paper_bars = [
        ("ERL (Eq. 7)", {**base, "surrogate": 0.0}),
        ("SERL-G (Eq. 8, printed I)", {**base, "surrogate": p["eq8_surrogate"]}),
        ("SERL-I (Eq. 9, printed G)", {**base, "surrogate": p["eq9_surrogate"]}),
    ]
    figures.flops_figure(figs / name, paper_bars, bars)
    lines = [
        "Appendix C, with Table 6's values (" + symbols + "):",
        "",
        table(["equation", "FLOPs", "surrogate term", "label"], analytic),
        "",
        "**Eqs. 8 and 9: the labels are swapped.** The paper prints Eq. 8 (`G_s n k`) as SERL-I and "
        "Eq. 9 (`G n_c k`) as SERL-G. By the definitions, the generation-based control (Alg. 2, SERL-G) "
        "ranks a whole generation of `n` individuals by the surrogate in the `G_s` generations it draws "
        "(probability `x`), and the individual-based control (Alg. 3, SERL-I) scores `n_c = n + alpha n` "
        "candidates by the surrogate in every one of its `G` generations. Table 6's `G_s = 390 > G = 240` "
        "agrees: surrogate generations cost no frames, so SERL-G runs more generations in 3 M frames. "
        "The counts of these runs below (surrogate generations / all generations) show the same pattern: "
        "a GC run scores `n` in its surrogate generations, an IC run `n_c` in nearly all of its generations.",
        "",
        "FLOPs these runs spent, as far as each went, counted from their logs in the same convention (mean over seeds; "
        "`A_f`, `C_f` from `torchrl_sc.flops` on the networks each config builds; acting = training frames x "
        "A_f, test episodes not counted; RL updates = `updates` x b (2 A_f + 3 C_f + C_b + A_b); surrogate = "
        "individuals x min(k, buffer) states x (A_f + C_f) in SC's own evaluations; accuracy tracking for "
        "Eq. 6 is not part of SC and is listed apart, not in the total; PDERL's genetic operators and "
        "CEM-RL's TD3 are not in Appendix C and not counted):",
        "",
        table(
            [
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
            ],
            per_group,
        )
        if per_group
        else "No run of a DDPG-based family: nothing counted.",
        "",
        *(
            [f"Left out (no exported model yet, and the env does not load here): {'; '.join(unknown)}", ""]
            if unknown
            else []
        ),
        f"![FLOPs](figures/{name})",
    ]
    return "\n".join(lines)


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
    parts = [
        _header(root, groups, commits, commit_given, title),
        "## Learning curves (Fig. 5 analogue)\n\nChampion test return (mean of 5 test episodes of each new "
        "champion) and final score (running mean of the last 10 champion tests) vs training frames. "
        "Mean over seeds where every seed has data, with a 95% bootstrap band over seeds; thin lines are "
        "single seeds, as far as each went.",
        *(_curves(env, gs, figs, colour, **kw) for env, gs in by_env.items()),
        "## Frames to reach a score (Table 5 analogue)\n\nMillions of frames until the **seed-mean "
        "champion curve** (interpolated onto the seeds' logged frames in their common range) first "
        "reaches the paper's Table 5 target, and ERL's final mean score; per seed: the first logged "
        'champion test at or above it. "not reached by F": not within the F million frames all seeds '
        "have; for an unfinished group that is provisional. The paper's values are means over 6 runs "
        "to 3-6 M frames.",
        *(_reach_section(env, gs) for env, gs in by_env.items()),
        "## Final scores\n\nFinal score per run: mean of its last 10 champion tests (unfinished: so far). "
        "IQM with a stratified bootstrap 95% CI and probability of improvement over plain ERL, "
        "P(X > Y) over all run pairs, with its CI (rliable; with fewer than 4 runs the IQM trims "
        "nothing and is the mean).",
        *(_final_section(env, gs, figs, colour, reps=reps, seed=seed) for env, gs in by_env.items()),
        "## SC diagnostics (Figs. 3 and 8 analogues)\n\nSpearman's rho (Eq. 6) between surrogate and "
        "real fitness of what was evaluated for real; the running share of generations ranked by the "
        "surrogate (GC; IC evaluates every generation for real); the accumulated rates at which the GA "
        "made the synchronised RL actor an elite, selected it or discarded it.",
        *(_sc_section(env, gs, figs, colour, **kw) for env, gs in by_env.items()),
        "## Wall time and frames/s\n\nFrom `timing.json` (finished runs) or the latest `time/*` "
        "scalars (unfinished); the time shares are of the wall time.\n\n" + _time_section(groups),
        "## FLOPs (Appendix C)\n\n" + _flops_section(groups, figs),
    ]
    return "\n\n".join(parts) + "\n"
