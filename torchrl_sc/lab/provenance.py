"""Where a result came from: the code's commit, the library versions, and every session of a run.

A learning run over a million frames spans sessions (SIGTERM, then ``resume=``), possibly on
other machines and other commits. :func:`record_session` appends one entry per session to the
run folder's ``sessions.json`` (when it started, the commit and versions it ran, the frame
count it started from, the host and its CPU: floats round differently on another CPU, so a
run resumed on one is no longer the seeded run bit for bit), so a report can name the code
behind every curve and say when a run was resumed on different code or another CPU.
``torchrl-sc train`` calls it at every start; ``torchrl-sc sweep`` records every invocation
in ``sweep.json``'s ``history`` (its time and end, :func:`source_commit`, the dirty flag and
the runs it started or resumed).
:func:`session_ranges` turns a run's sessions into the frames each one wrote, and
:func:`invocations` reads a sweep's history, so a report can say which commit wrote which
frames of which run.

Examples:
    >>> import tempfile
    >>> from torchrl_sc.lab.provenance import record_session, run_commits
    >>> d = tempfile.mkdtemp()
    >>> entry = record_session(d, frames=0)
    >>> sorted(entry)
    ['commit', 'cpu', 'frames', 'host', 'python', 'started', 'versions']
    >>> _ = record_session(d, frames=5000)
    >>> [s["frames"] for s in json.load(open(f"{d}/sessions.json"))]
    [0, 5000]
    >>> run_commits(d) == ([entry["commit"]] if entry["commit"] else [])
    True
"""

from __future__ import annotations

import functools
import json
import os
import platform
import subprocess
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from torchrl_sc.versions import cpu, versions

SESSIONS_FILE = "sessions.json"
TIME_FORMAT = "%Y-%m-%dT%H:%M:%S%z"  # sessions.json's ``started``, sweep.json's ``time`` / ``ended``

__all__ = [
    "SESSIONS_FILE",
    "TIME_FORMAT",
    "invocations",
    "is_dirty",
    "parse_time",
    "record_session",
    "run_commits",
    "session_ranges",
    "source_commit",
]


@functools.cache
def source_commit() -> str | None:
    """The git commit of the ``torchrl_sc`` source that is running (``+dirty`` with local
    changes to tracked files), or ``None`` when the package is not a git checkout of its own
    (an installed wheel: a git repository that merely encloses ``site-packages`` is not
    taken for the source's)."""
    root = Path(__file__).resolve().parents[2]  # torchrl_sc/lab/provenance.py -> the checkout

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != root:
            return None
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def _read_sessions(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / SESSIONS_FILE
    if not path.exists():
        return []
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    return [s for s in data if isinstance(s, dict)] if isinstance(data, list) else []


def record_session(run_dir: str | Path, *, frames: int) -> dict[str, Any]:
    """Append this session's entry to ``run_dir/sessions.json`` (written atomically) and return it.

    Args:
        run_dir: the run folder (it must exist).
        frames: the frames the run had collected when this session started (0 for a new
            run, the checkpoint's count on resume).

    Examples:
        >>> import tempfile
        >>> record_session(tempfile.mkdtemp(), frames=0)["frames"]
        0
    """
    run_dir = Path(run_dir)
    entry = {
        "started": time.strftime(TIME_FORMAT),
        "frames": int(frames),
        "commit": source_commit(),
        "versions": versions(),
        "python": platform.python_version(),
        "host": platform.node(),
        "cpu": cpu(),
    }
    sessions = [*_read_sessions(run_dir), entry]
    tmp = run_dir / f".{SESSIONS_FILE}.tmp"
    tmp.write_text(json.dumps(sessions, indent=2))
    os.replace(tmp, run_dir / SESSIONS_FILE)
    return entry


def run_commits(run_dir: str | Path) -> list[str]:
    """The distinct commits the sessions of the run in ``run_dir`` ran, in order (empty where
    none was recorded)."""
    seen: list[str] = []
    for s in _read_sessions(Path(run_dir)):
        c = s.get("commit")
        if c and c not in seen:
            seen.append(str(c))
    return seen


def is_dirty(commit: str | None) -> bool:
    """Whether a commit as :func:`source_commit` writes it had local changes (``+dirty``).

    Examples:
        >>> is_dirty("abc123+dirty"), is_dirty("abc123"), is_dirty(None)
        (True, False, False)
    """
    return bool(commit) and str(commit).endswith("+dirty")


def parse_time(text: Any) -> datetime | None:
    """A :data:`TIME_FORMAT` time (``None`` for anything else).

    Examples:
        >>> parse_time("2026-12-17T14:32:26+0000").isoformat()
        '2026-12-17T14:32:26+00:00'
        >>> parse_time("yesterday") is None
        True
    """
    try:
        return datetime.strptime(str(text), TIME_FORMAT)
    except ValueError:
        return None


def session_ranges(run_dir: str | Path, frames: int) -> list[dict[str, Any]]:
    """The frames each session of the run in ``run_dir`` wrote, from its ``sessions.json``:
    a session starts at its recorded ``frames`` (0, or the checkpoint it resumed from) and
    its rows stand up to where the next session started (rows it wrote after its last
    checkpoint were written again by the next one), the last one up to ``frames``, the
    run's last logged frame. Empty without a readable ``sessions.json``.

    Args:
        run_dir: the run folder.
        frames: the frames the run reached (its last ``progress.csv`` row).

    Returns:
        One dict per session: ``started`` (its time as recorded), ``commit``, ``from``,
        ``to`` (frames).

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "sessions.json").write_text('[{"frames": 0, "commit": "a"}, {"frames": 500, "commit": "b"}]')
        >>> [(s["commit"], s["from"], s["to"]) for s in session_ranges(d, 900)]
        [('a', 0, 500), ('b', 500, 900)]
    """
    sessions = _read_sessions(Path(run_dir))
    out = []
    for i, s in enumerate(sessions):
        start = int(s.get("frames") or 0)
        end = int(sessions[i + 1].get("frames") or 0) if i + 1 < len(sessions) else int(frames)
        out.append({"started": s.get("started"), "commit": s.get("commit"), "from": start, "to": max(start, end)})
    return out


def invocations(sweep_dir: str | Path) -> list[dict[str, Any]]:
    """Every recorded invocation of the sweep in ``sweep_dir``, oldest first, from
    ``sweep.json``'s ``history``: ``time``, ``ended`` (``None`` where it was not recorded:
    written by older code, or the invocation was killed), ``commit``, ``dirty``, ``runs``
    (the names it started or resumed; ``None`` where not recorded). Empty without a
    readable ``sweep.json``.

    Args:
        sweep_dir: the sweep folder.

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "sweep.json").write_text('{"history": [{"time": "t0", "commit": "a+dirty"}]}')
        >>> [(i["commit"], i["dirty"], i["runs"]) for i in invocations(d)]
        [('a+dirty', True, None)]
    """
    try:
        history = json.loads((Path(sweep_dir) / "sweep.json").read_text()).get("history") or []
    except (OSError, ValueError, AttributeError):
        return []
    out = []
    for h in history if isinstance(history, list) else []:
        if not isinstance(h, dict):
            continue
        runs = h.get("runs")
        out.append(
            {
                "time": h.get("time"),
                "ended": h.get("ended"),
                "commit": h.get("commit"),
                "dirty": bool(h["dirty"]) if "dirty" in h else is_dirty(h.get("commit")),
                "runs": [str(r) for r in runs] if isinstance(runs, list) else None,
            }
        )
    return out
