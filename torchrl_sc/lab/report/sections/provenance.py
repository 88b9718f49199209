"""Provenance: the sweep's invocations (``sweep.json``) and which commit wrote which frames
of which run (each run's ``sessions.json``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torchrl_sc.lab.provenance as provenance
from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.markdown import table

__all__ = ["provenance_section"]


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


def _invocation_lines(history: list[dict[str, Any]]) -> list[str]:
    """The table of the sweep's invocations (``sweep.json``'s history)."""
    if not history:
        return ["No `sweep.json` history here: no sweep invocation is recorded.", ""]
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
    return [
        f"`sweep.json` records {len(history)} invocation(s) of the sweep:",
        "",
        table(["invocation", "started", "ended", "commit", "dirty", "runs it started or resumed"], rows),
        "",
    ]


def _session_rows(root: Path, groups: list[Group], history: list[dict[str, Any]]) -> tuple[list[list[str]], list[str]]:
    """Every run's sessions (``sessions.json``) as rows, grouped by commit, and the runs
    without a ``sessions.json``."""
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
    return [row for rows in by_commit.values() for row in rows], missing


def provenance_section(root: Path, groups: list[Group]) -> str:
    history = provenance.invocations(root)
    lines = _invocation_lines(history)
    rows, missing = _session_rows(root, groups, history)
    if rows:
        lines += [
            "Which commit wrote which frames of which run (each run's `sessions.json`: a session writes "
            "from the frames it started at, 0 or its checkpoint's, to where the next session started, "
            "the last one to the run's last row):",
            "",
            table(["commit", "run", "frames written", "session started", "invocation"], rows),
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
