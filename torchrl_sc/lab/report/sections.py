"""The sections of ``report.md``: markdown tables and embedded figures, one section per
part of the report (learning curves, Table 5 on the running mean, scores at fixed budgets,
Table 4's KS test, final scores, SC diagnostics, wall time, FLOPs, provenance)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import torchrl_sc.lab.provenance as provenance
import torchrl_sc.lab.report.analysis as analysis
import torchrl_sc.lab.report.figures as figures
import torchrl_sc.lab.report.stats as stats
from torchrl_sc.lab.report.accounting import UnknownEnvSizes, paper_flops, run_flops
from torchrl_sc.lab.report.paper import TABLE6, TRACKER_CSV_EVERY, env_name
from torchrl_sc.lab.report.runs import Group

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


def _relative(path: Path, out: Path) -> str:
    """``path`` relative to the folder ``out`` the report is written in (``.`` for that
    folder itself), so a report names no folder of the machine that wrote it.

    Examples:
        >>> _relative(Path("/a/sweep"), Path("/a/sweep")), _relative(Path("/a/sweep"), Path("/a/reports/r1"))
        ('.', '../../sweep')
    """
    return Path(os.path.relpath(path.resolve(), out.resolve())).as_posix()


def _header(root: Path, out: Path, groups: list[Group], commits: list[str], commit_given: bool, title: str) -> str:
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
        f"- sweep folder: `{_relative(root, out)}` (relative to this report)",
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


def _seed_mean(cell: dict[str, Any] | None, key: str = "seed_mean") -> str:
    if cell is None:
        return "n/a"
    if cell[key] is not None:
        return _m(cell[key])
    seeds = cell["csv_seeds" if key == "csv_seed_mean" else "seeds"]
    return f"{sum(s is not None for s in seeds)} of {len(seeds)} seeds reached it"


def _reach_section(env: str, groups: list[Group]) -> str:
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
                _n(row["used"], len(g.runs)),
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


def _budget_section(env: str, groups: list[Group], *, reps: int, seed: int) -> str:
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


def _ks_section(env: str, groups: list[Group]) -> str:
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
        shares = {g.label: analysis.rl_share_band(g, **kw) for g in rl}
        name = f"rl_rates_{_slug(env)}.png"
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
            f"{_num(float(np.mean(a)) if a else None, '.0f')} / {_num(100 * float(np.mean(b)) if b else None, '.1f')}%"
            for a, b in zip(quarters, shares)
        ]
        rows.append([g.label, str(len(g.runs)), *cells])
    head = ["group", "n", *(f"quarter {q}: RL test return / RL share of frames" for q in range(1, 5))]
    return "RL actor by quarter of each run's frames (seed means):\n\n" + table(head, rows)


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


def _short(commit: str | None) -> str:
    if not commit:
        return "not recorded"
    sha, _, rest = str(commit).partition("+")
    return f"`{sha[:10]}`" + (f" +{rest}" if rest else "")


def _invocation_of(name: str, started: Any, history: list[dict[str, Any]]) -> str:
    """The invocation (``#k``, 1-based) of ``history`` that started the session of run
    ``name`` at ``started``: the last one that began at or before it, had not ended by then
    (one without a recorded end counts as ended when the next one began), and lists the
    run (``#k (by time)`` where it lists no runs: recorded by older code)."""
    t = provenance.parse_time(started)
    if t is None:
        return "session time not recorded"
    for k in range(len(history), 0, -1):
        h = history[k - 1]
        begun = provenance.parse_time(h["time"])
        ended = provenance.parse_time(h["ended"])
        if ended is None and k < len(history):
            ended = provenance.parse_time(history[k]["time"])
        if begun is None or begun > t or (ended is not None and ended < t):
            continue
        if h["runs"] is None:
            return f"#{k} (by time)"
        if name in h["runs"]:
            return f"#{k}"
    return "no recorded invocation (started by hand?)"


def _provenance_section(root: Path, groups: list[Group]) -> str:
    history = provenance.invocations(root)
    lines = []
    if history:
        rows = [
            [
                f"#{k}",
                h["time"] or "n/a",
                h["ended"] or "not recorded",
                _short(h["commit"]),
                "yes" if h["dirty"] else "no",
                "not recorded" if h["runs"] is None else (", ".join(h["runs"]) or "none"),
            ]
            for k, h in enumerate(history, 1)
        ]
        lines += [
            f"`sweep.json` records {len(history)} invocation(s) of the sweep:",
            "",
            table(["invocation", "started", "ended", "commit", "dirty", "runs it started or resumed"], rows),
            "",
        ]
    else:
        lines += ["No `sweep.json` history here: no sweep invocation is recorded.", ""]
    by_commit: dict[str, list[list[str]]] = {}
    missing = []
    for g in groups:
        for r in g.runs:
            rel = r.path.relative_to(root).as_posix()
            ranges = provenance.session_ranges(r.path, r.frames)
            if not ranges:
                missing.append(rel)
            for s in ranges:
                by_commit.setdefault(str(s["commit"]), []).append(
                    [
                        _short(s["commit"]),
                        rel,
                        f"{s['from']:,}-{s['to']:,}",
                        str(s["started"] or "n/a"),
                        _invocation_of(rel, s["started"], history),
                    ]
                )
    if by_commit:
        lines += [
            "Which commit wrote which frames of which run (each run's `sessions.json`: a session writes "
            "from the frames it started at, 0 or its checkpoint's, to where the next session started, "
            "the last one to the run's last row):",
            "",
            table(
                ["commit", "run", "frames written", "session started", "invocation"],
                [row for rows in by_commit.values() for row in rows],
            ),
            "",
        ]
    if missing:
        runs = sum(len(g.runs) for g in groups)
        who = f"All {runs} runs have" if len(missing) == runs else f"{len(missing)} of the {runs} runs have"
        lines.append(
            f"{who} no `sessions.json`, the trainer's record of each session's commit and starting frames "
            f"({', '.join(missing)}), so which commit wrote which of their frames is not in these files"
            + (": only the invocations above are." if history else ".")
        )
    return "\n".join(lines).rstrip()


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
        _header(root, figs.parent, groups, commits, commit_given, title),
        "## Learning curves (Fig. 5 analogue)\n\nLeft: the running mean of the last 10 champion tests (the "
        "authors' logged score, the final score's statistic); right: the raw champion test return (mean of "
        "5 test episodes of each new champion); vs training frames. "
        "Mean over seeds where every seed has data, with a 95% bootstrap band over seeds; thin lines are "
        "single seeds, as far as each went.",
        *(_curves(env, gs, figs, colour, **kw) for env, gs in by_env.items()),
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
        "that is provisional. The paper's values are means over 6 runs with 3-6 M frame budgets.",
        *(_reach_section(env, gs) for env, gs in by_env.items()),
        "## Score at fixed budgets\n\nEach run's running mean of the last 10 champion tests at its last "
        "test at or before the budget (1/4, 1/2, 3/4 and all of 1 M frames, or of the sweep's frame budget "
        "when it is smaller); mean over the seeds that reached the budget with a 95% percentile bootstrap "
        "CI over seeds (with 3 seeds it spans little more than the seeds' own range).",
        *(_budget_section(env, gs, reps=reps, seed=seed) for env, gs in by_env.items()),
        "## KS test on the areas under the learning curves (Table 4 analogue)\n\nPer run, the area under "
        "its running-mean curve over the frames every run of the pair covers, divided by that range (the "
        "curve's mean score there); the two-sample Kolmogorov-Smirnov test (`scipy.stats.ks_2samp`, "
        "two-sided, exact for these sizes) on the two sets of areas, for each pair Table 4 reports that "
        f"is in the sweep. With n runs per side the smallest p-value it can give is that of two sets that "
        f"do not overlap: {stats.ks_min_pvalue(3, 3):.3g} for 3 against 3 (the last column gives it for "
        f"each pair's sizes), so with 3 seeds no difference can be significant at the paper's 0.01 level. "
        f"With the paper's 6 runs per side it is {stats.ks_min_pvalue(6, 6):.3g}; Table 4 prints p-values "
        "many orders of magnitude below that, which a KS test on 6 against 6 areas cannot give: the "
        "paper's test must have compared more than one value per run.",
        *(_ks_section(env, gs) for env, gs in by_env.items()),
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
        "## Provenance: which code wrote which frames\n\n" + _provenance_section(root, groups),
    ]
    return "\n\n".join(parts) + "\n"
