"""How the run writes its files: whole-file replacement that a reader never sees half
done (:func:`atomic_write`), and the one-line fault of a full device
(:class:`DiskFullError`, :func:`disk_full`).

Exported models (:mod:`torchrl_sc.export`) and ``eval.json`` (:mod:`torchrl_sc.evaluate`)
are written with :func:`atomic_write`; a checkpoint (:mod:`torchrl_sc.checkpoint`) is a
folder staged and renamed the same way.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

from torchrl_sc.faults import TrainingFault

__all__ = ["DiskFullError", "atomic_write", "disk_full"]


def atomic_write(path: Path, write: Callable[[IO[bytes]], object]) -> None:
    """``write(file_object)`` into a temporary file next to ``path``, fsynced, then renamed
    onto ``path``: a reader sees the old file or the whole new one, never a part. The file
    is left readable by all (``0o644``); on any error the temporary file is removed.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "a.json"
        >>> atomic_write(path, lambda f: f.write(b"{}"))
        >>> path.read_text(), [p.name for p in path.parent.iterdir()]
        ('{}', ['a.json'])
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would make the run's files private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class DiskFullError(TrainingFault):
    """No space left where the run writes (a checkpoint, a log, a model file): one line
    naming the path and the space needed; the run stops as ``failed``, its previous
    checkpoint intact.

    Args:
        path: where the write was going.

    Keyword Args:
        needed: bytes the write needs (``None``: unknown).
        free: bytes free there (``None``: unknown).

    Examples:
        >>> print(DiskFullError("/runs/x/checkpoints", needed=5_400_000, free=1_000_000))
        no space left for /runs/x/checkpoints: needs 5.4 MB, 1.0 MB free (the previous checkpoint is kept; free space, then resume=RUN_DIR)
        >>> DiskFullError("/runs/x/progress.csv").status
        'failed'
    """

    def __init__(self, path: str | Path, *, needed: int | None = None, free: int | None = None) -> None:
        self.path, self.needed, self.free = Path(path), needed, free
        need = f"needs {_mb(needed)}, " if needed is not None else ""
        have = f"{_mb(free)} free" if free is not None else "the device is full"
        super().__init__(
            f"no space left for {path}: {need}{have} (the previous checkpoint is kept; free space, then resume=RUN_DIR)"
        )


def _mb(n: int | None) -> str:
    return "?" if n is None else f"{n / 1e6:.1f} MB"


_FULL = (errno.ENOSPC, errno.EDQUOT)


def disk_full(err: BaseException, path: str | Path | None = None) -> DiskFullError | None:
    """``err`` as a :class:`DiskFullError` when it is an ``OSError`` of a full device or
    quota (``ENOSPC``, ``EDQUOT``), naming its file (else ``path``); ``None`` otherwise.

    Examples:
        >>> disk_full(OSError(errno.ENOSPC, "No space left on device", "/runs/x/progress.csv")).path.name
        'progress.csv'
        >>> disk_full(OSError("other")) is None
        True
    """
    if isinstance(err, DiskFullError):
        return err
    if not isinstance(err, OSError) or err.errno not in _FULL:
        return None
    where = err.filename or path or "the run folder"
    free = None
    with contextlib.suppress(OSError):
        free = shutil.disk_usage(Path(where).parent if not Path(where).is_dir() else where).free
    return DiskFullError(where, free=free)
