"""Where a result came from: the code's commit, the library versions, and every session of a run.

A learning run over a million frames spans sessions (SIGTERM, then ``resume=``), possibly on
other machines and other commits. :func:`record_session` appends one entry per session to the
run folder's ``sessions.json`` (when it started, the commit and versions it ran, the frame
count it started from, the host), so a report can name the code behind every curve and say
when a run was resumed on different code. ``torchrl-sc train`` calls it at every start;
``torchrl-sc sweep`` records :func:`source_commit` in ``sweep.json``.

Examples:
    >>> import tempfile
    >>> from torchrl_sc.provenance import record_session, run_commits
    >>> d = tempfile.mkdtemp()
    >>> entry = record_session(d, frames=0)
    >>> sorted(entry)
    ['commit', 'frames', 'host', 'python', 'started', 'versions']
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
from pathlib import Path
from typing import Any

SESSIONS_FILE = "sessions.json"


@functools.cache
def source_commit() -> str | None:
    """The git commit of the ``torchrl_sc`` source that is running (``+dirty`` with local
    changes to tracked files), or ``None`` when the package is not a git checkout of its own
    (an installed wheel: a git repository that merely encloses ``site-packages`` is not
    taken for the source's)."""
    root = Path(__file__).resolve().parents[1]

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


def versions() -> dict[str, str]:
    """The versions of ``torchrl_sc``, torch, TorchRL and tensordict that are running."""
    import tensordict
    import torch
    import torchrl

    import torchrl_sc

    return {
        "torchrl_sc": torchrl_sc.__version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
    }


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
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "frames": int(frames),
        "commit": source_commit(),
        "versions": versions(),
        "python": platform.python_version(),
        "host": platform.node(),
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
