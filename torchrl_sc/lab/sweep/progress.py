"""The progress table of a sweep, read from its run folders.

Each run folder is read as written by ``torchrl-sc train``: ``summary.json`` (``status``),
``progress.csv`` (one row per generation: ``frames``, ``champion_return``, ...;
:class:`~torchrl_sc.trainers.reporting.GenerationLogHook`), ``timing.json``
(``frames_per_s`` of a run that ended) and ``scalars/time/fps.csv`` (the running rate).
Nothing is written.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

from torchrl_sc.lab.runfolder import LOCK_NAME, complete_lines, run_lock_holder

__all__ = ["RunProgress", "format_table", "read_run"]

_ENDED = ("completed", "failed", "diverged")  # no frames left to run (a failed run waits for retry_failed)
_TAIL = 16_384  # bytes read from the end of progress.csv (its newest rows)
STALE_S = 600.0  # a progress.csv / train.log untouched this long belongs to no live run


@dataclass
class RunProgress:
    """What the table shows of one run.

    Args:
        name: the run's folder name.
        status: ``pending`` (no folder yet), ``running``, ``stopped`` (started, not
            running, no summary), or the ``status`` of its ``summary.json``: ``completed``,
            ``interrupted``, ``failed``, ``diverged``.
        frames: training frames done (the newest ``progress.csv`` row).
        budget: the run's frame budget.
        champion: the newest champion test return.
        fps: training frames per second (over the run's sessions).
    """

    name: str
    status: str
    frames: int
    budget: int
    champion: float | None = None
    fps: float | None = None

    @property
    def eta_s(self) -> float | None:
        """Seconds left at the current rate (``None`` when it ended or the rate is unknown)."""
        if self.status in ("completed", "failed", "diverged") or not self.fps:
            return None
        return max(self.budget - self.frames, 0) / self.fps


def _last_line_value(path: Path) -> float | None:
    """The value column of the last row of a TorchRL ``CSVLogger`` file (``step,value``)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            f.seek(max(f.tell() - 256, 0))
            lines = complete_lines(f.read().decode(errors="replace")).strip().splitlines()
        return float(lines[-1].split(",")[1]) if lines else None
    except (OSError, ValueError, IndexError):
        return None


def _progress_rows(path: Path) -> list[dict[str, str]]:
    """The newest rows of ``progress.csv`` (its header and last few kB)."""
    try:
        with open(path, "rb") as f:
            header = f.readline().decode(errors="replace")
            f.seek(0, 2)
            size = f.tell()
            start = max(size - _TAIL, len(header))
            f.seek(start)
            body = f.read().decode(errors="replace")
    except OSError:
        return []
    if start > len(header):  # the first line of the tail may be cut
        body = body.split("\n", 1)[1] if "\n" in body else ""
    rows = list(csv.DictReader(io.StringIO(header + complete_lines(body))))
    return [r for r in rows if r.get("frames")]


def _number(text: str | None) -> float | None:
    try:
        value = float(text) if text not in (None, "") else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


def _last_activity(run_dir: Path) -> float | None:
    """The newest modification time of the files a running run keeps writing."""
    times = [p.stat().st_mtime for p in (run_dir / "progress.csv", run_dir / "train.log") if p.exists()]
    return max(times) if times else None


def _run_status(run_dir: Path, live: bool | None, summary: dict | None, status: str | None) -> tuple[bool, str]:
    """``(running, status)`` of :func:`read_run`'s folder, ``status`` being its
    ``summary.json``'s (``None`` without one)."""
    activity = _last_activity(run_dir)
    fresh = activity is not None and time.time() - activity < STALE_S
    resumed = (  # its summary.json is the previous session's until it ends again
        live is None
        and summary is not None
        and status != "completed"
        and fresh
        and activity > (run_dir / "summary.json").stat().st_mtime
    )
    if live or resumed:
        return True, "running"
    if status is None:
        status = (
            "running" if live is None and fresh else ("stopped" if (run_dir / "config.json").exists() else "pending")
        )
    return False, status


def read_run(run_dir: Path, budget: int, *, live: bool | None = None) -> RunProgress:
    """Read one run folder.

    Args:
        run_dir: the run folder (it need not exist yet).
        budget: its frame budget (``config.json``'s ``frames`` wins when there is one).

    Keyword Args:
        live: whether a process is running it; ``None`` (``sweep status``): read from
            the folder's lock (:mod:`torchrl_sc.lab.runfolder`; ``train`` leaves its lock file
            when it ends): ``running`` exactly when a process holds it, whatever the files'
            times. Only a folder without a lock file (a run of code older than the lock) is
            guessed from the age of ``progress.csv`` and ``train.log``: untouched for 10
            minutes: ``stopped``; a ``summary.json`` older than fresh activity in them: a
            resumed run, ``running``.

    Examples:
        >>> read_run(Path("no/such/run"), 1000).status
        'pending'
    """
    name = run_dir.name
    if not run_dir.is_dir():
        return RunProgress(name, "running" if live else "pending", 0, budget)
    if live is None and (run_dir / LOCK_NAME).exists():  # train of lock-aware code ran here: ask the lock
        live = run_lock_holder(run_dir) is not None
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        budget = int(json.loads((run_dir / "config.json").read_text())["frames"])
    rows = _progress_rows(run_dir / "progress.csv")
    frames = int(_number(rows[-1]["frames"]) or 0) if rows else 0
    champion = next((v for r in reversed(rows) if (v := _number(r.get("champion_return"))) is not None), None)
    status = None
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        status = str(summary.get("status"))
        frames = max(frames, int(summary.get("frames") or 0))
    except (OSError, ValueError, TypeError, AttributeError):
        summary = None
    running, status = _run_status(run_dir, live, summary, status)
    fps = None
    if not running and summary is not None:
        try:
            fps = float(json.loads((run_dir / "timing.json").read_text())["frames_per_s"])
        except (OSError, ValueError, KeyError, TypeError):
            fps = None
    if fps is None:
        fps = _last_line_value(run_dir / "scalars" / "time" / "fps.csv")
    return RunProgress(name, status, frames, budget, champion, fps)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(seconds)
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s"


def format_table(rows: list[RunProgress]) -> list[str]:
    """The table's lines: a header, one line per run, a count per status, and, while runs
    are running, the frames the sweep has left and how long they take at the running runs'
    combined frames/s (as many at a time as now run; each run's rate is over its sessions).

    Examples:
        >>> lines = format_table([RunProgress("Hopper-v5__erl__0", "running", 2500, 10000, 312.5, 25.0),
        ...                       RunProgress("Hopper-v5__erl__1", "pending", 0, 10000)])
        >>> lines[1].split()
        ['Hopper-v5__erl__0', 'running', '2,500', '/', '10,000', '25%', '312.5', '25', '5m00s']
        >>> lines[-2:]
        ['2 runs: 1 running, 1 pending', 'sweep: 17,500 frames left, ~11m40s at 25 frames/s (the 1 running run)']
    """
    width = max([len("run"), *(len(r.name) for r in rows)])
    lines = [f"{'run':<{width}}  {'status':<11} {'frames / budget':>25}  {'champion':>9} {'fps':>7} {'ETA':>8}"]
    for r in rows:
        share = f"{100 * r.frames / r.budget:.0f}%" if r.budget else "-"
        frames = f"{r.frames:,} / {r.budget:,} {share:>4}"
        champion = "-" if r.champion is None else f"{r.champion:.1f}"
        fps = "-" if r.fps is None else f"{r.fps:.0f}"
        lines.append(f"{r.name:<{width}}  {r.status:<11} {frames:>25}  {champion:>9} {fps:>7} {_duration(r.eta_s):>8}")
    counts: dict[str, int] = {}
    for r in rows:
        counts[r.status] = counts.get(r.status, 0) + 1
    lines.append(f"{len(rows)} runs: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    left = sum(max(r.budget - r.frames, 0) for r in rows if r.status not in _ENDED)
    rates = [r.fps for r in rows if r.status == "running" and r.fps]
    if left and rates:
        rate = sum(rates)
        runs = f"the {len(rates)} running run{'s' if len(rates) > 1 else ''}"
        lines.append(f"sweep: {left:,} frames left, ~{_duration(left / rate)} at {rate:.0f} frames/s ({runs})")
    return lines
