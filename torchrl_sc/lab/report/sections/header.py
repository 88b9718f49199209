"""The report's header: the sweep folder, the commits, and every group's runs and status."""

from __future__ import annotations

import json
import os
from pathlib import Path

from torchrl_sc.lab.report.runs import Group
from torchrl_sc.lab.report.sections.markdown import group_status, table

__all__ = ["header"]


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


def header(root: Path, out: Path, groups: list[Group], commits: list[str], commit_given: bool, title: str) -> str:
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
            group_status(g),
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
            [
                f"- not here: {len(missing)} of the {listed} runs `sweep.json` lists have no readable run "
                f"folder (not started yet, or left out of a snapshot while running): {', '.join(missing)}"
            ]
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
