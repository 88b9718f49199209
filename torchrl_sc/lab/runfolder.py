r"""A run folder is written by one process and read by others while it grows.

**One writer.** ``torchrl-sc train`` holds an exclusive lock on ``RUN_DIR/.train.lock``
(``flock``) while it trains there, fresh or resumed; the operating system drops it when the
process ends, however it ends (``kill -9`` included), so a stale lock never blocks a resume.
A second ``train`` on the same folder, or a sweep re-run while an earlier sweep's runs still
go on (its driver killed, its children alive), sees the lock and leaves the folder alone
instead of writing into it or clearing it. The file holds the holder's pid and host, for
the message. Across machines (Ray tasks on a shared filesystem) the lock is only as good as
the filesystem's: NFS passes ``flock`` on as a server-side lock (held until a crashed
client's lease expires), a mount with node-local locks (``local_lock=flock``, Lustre's
``localflock``) locks nothing across nodes, and no warning can tell.
(A process forked from the trainer, such as a user's ``ParallelEnv`` worker, shares the lock
while it lives; the default in-process batched env forks none.)
It needs ``fcntl`` (Linux, macOS); where that is missing (Windows) nothing is locked, and a
``RuntimeWarning`` says so once; on a filesystem that refuses locks (some network mounts) a
``RuntimeWarning`` says so for each folder.

**Readers** (``sweep status``, ``torchrl-sc report``) read its CSV logs while lines are
being appended: :func:`complete_lines` drops a last line the writer has not finished.
:func:`has_checkpoint` and :func:`summary_status` say how far a run got (what a sweep and
``train resume=`` decide on); :func:`clear_run_outputs` empties a folder whose run starts over.

Examples:
    >>> import tempfile
    >>> d = Path(tempfile.mkdtemp())
    >>> with hold_run_lock(d, "run_dir"):
    ...     run_lock_holder(d) == os.getpid()
    True
    >>> run_lock_holder(d) is None
    True
    >>> complete_lines("frames,score\n100,26.5\n200,26")
    'frames,score\n100,26.5\n'
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

from torchrl_sc.configs.checks import ConfigError

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "CHECKPOINTS",
    "LOCK_NAME",
    "RUN_OUTPUTS",
    "clear_run_outputs",
    "complete_lines",
    "has_checkpoint",
    "hold_run_lock",
    "refuse_if_held",
    "run_lock_holder",
    "summary_status",
]

LOCK_NAME = ".train.lock"
CHECKPOINTS = "checkpoints"  # torchrl_sc.checkpoint.CHECKPOINT_DIR, named here without importing torch
# what a run writes into its folder, all of it removed before a run without a checkpoint
# starts over (config.json stays; a sweep's train.log and anything else are left alone)
RUN_OUTPUTS = (
    "progress.csv",
    "sessions.json",
    "timing.json",
    "summary.json",
    "eval.json",
    "scalars",
    "texts",
    "videos",
)
_warned: list[bool] = []


def _no_fcntl() -> bool:
    if fcntl is None:
        if not _warned:
            warnings.warn(
                "torchrl_sc: no fcntl on this platform; run folders are not locked", RuntimeWarning, stacklevel=3
            )
            _warned.append(True)
        return True
    return False


def _read(fd: int) -> tuple[int | None, str | None]:
    """``(pid, host)`` the holder wrote (``None`` where unreadable)."""
    try:
        pid, _, host = os.pread(fd, 300, 0).decode(errors="replace").strip().partition(" ")
        return int(pid), host or None
    except (OSError, ValueError):
        return None, None


def _holder(fd: int) -> str:
    pid, host = _read(fd)
    if pid is None:
        return ""
    return f"pid {pid}" + ("" if host in (None, socket.gethostname()) else f" on {host}")


def _exclusive(fd: int, tries: int = 20) -> None:
    """``LOCK_EX``, retried for ~1 s: a reader (:func:`run_lock_holder`) holds a shared lock
    for an instant, which must not turn a start away."""
    for attempt in range(tries):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if attempt == tries - 1:
                raise
            time.sleep(0.05)


@contextlib.contextmanager
def hold_run_lock(run_dir: str | Path, option: str) -> Iterator[None]:
    """Hold ``run_dir``'s lock for the ``with`` block.

    Args:
        run_dir: an existing run folder.
        option: the option that named it (``run_dir`` or ``resume``), for the error.

    Raises:
        ConfigError: another process holds it (one line, naming its pid, and its host when
            another, where known), or the lock file cannot be written.
    """
    if _no_fcntl():
        yield
        return
    path = Path(run_dir) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise ConfigError(f"{option}: cannot write {str(path)!r}: {err.strerror or err}") from None
    try:
        try:
            _exclusive(fd)
        except BlockingIOError:
            holder = _holder(fd)
            raise ConfigError(
                f"{option}: {str(Path(run_dir))!r} is being trained by another process"
                + (f" ({holder})" if holder else "")
                + "; one process at a time per run folder"
            ) from None
        except OSError as err:  # a filesystem without locks (some network mounts: ENOLCK)
            warnings.warn(
                f"torchrl_sc: cannot lock {path} ({err.strerror or err}); it is not locked",
                RuntimeWarning,
                stacklevel=3,
            )
        else:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def run_lock_holder(run_dir: str | Path) -> int | None:
    """The pid of the process that holds ``run_dir``'s lock (``-1`` when its pid cannot be
    read), or ``None`` when no process holds it (or the folder has no lock file)."""
    if _no_fcntl():
        return None
    try:
        fd = os.open(Path(run_dir) / LOCK_NAME, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            pid, _ = _read(fd)
            return -1 if pid is None else pid
        except OSError:  # no locks on this filesystem: nothing can hold one
            return None
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def refuse_if_held(run_dir: str | Path, option: str) -> None:
    """Raise :func:`hold_run_lock`'s one-line error when another process holds
    ``run_dir``'s lock, without taking it (a check that must write nothing; this process's
    own lock passes).

    Args:
        run_dir: the run folder.
        option: the option that named it, for the error.

    Raises:
        ConfigError: another process trains there.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> refuse_if_held(d, "resume")
        >>> with hold_run_lock(d, "resume"):
        ...     refuse_if_held(d, "resume")  # this process's own lock
    """
    pid = run_lock_holder(run_dir)
    if pid is None or pid == os.getpid():
        return
    raise ConfigError(
        f"{option}: {str(Path(run_dir))!r} is being trained by another process"
        + (f" (pid {pid})" if pid > 0 else "")
        + "; one process at a time per run folder"
    )


def complete_lines(text: str) -> str:
    """``text`` up to its last newline: what a writer has finished of a log it appends to
    (a line cut inside its last field would otherwise parse, with a truncated number)."""
    return text[: text.rfind("\n") + 1]


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a checkpoint (a ``checkpoints/checkpoint-*`` folder).

    Examples:
        >>> has_checkpoint("no/such/run")
        False
    """
    folder = Path(run_dir) / CHECKPOINTS
    return folder.is_dir() and any(p.is_dir() and p.name.startswith("checkpoint-") for p in folder.iterdir())


def summary_status(run_dir: str | Path) -> str | None:
    """The ``status`` its ``summary.json`` records (``completed``, ``interrupted``,
    ``failed``, ``diverged``), or ``None`` without a readable one.

    Examples:
        >>> summary_status("no/such/run") is None
        True
    """
    try:
        return str(json.loads((Path(run_dir) / "summary.json").read_text()).get("status"))
    except (OSError, ValueError, AttributeError):
        return None


def clear_run_outputs(run_dir: str | Path) -> None:
    """Remove what a run that never reached a checkpoint wrote (:data:`RUN_OUTPUTS`, the
    exported models, checkpoint staging folders), keeping ``config.json``."""
    import shutil

    from torchrl_sc.export import MODEL_FILES

    models = [n for f in MODEL_FILES.values() for n in (f, f.replace(".pt", ".json"))]
    for name in (*RUN_OUTPUTS, CHECKPOINTS, *models):
        path = Path(run_dir) / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
