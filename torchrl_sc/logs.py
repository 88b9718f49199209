"""The run's CSV logs, resumable exactly to a checkpoint: TorchRL's scalar files
(:class:`ResumableCSVLogger`, ``RUN_DIR/scalars/``) and the generation curve
(:class:`ProgressCSV`, ``RUN_DIR/progress.csv``).

Each keeps its files' sizes as its checkpoint state; resuming truncates every file back to
that size, so the rows a killed run wrote after its last checkpoint are not duplicated
when the resumed run writes them again.
"""

from __future__ import annotations

import contextlib
import csv
import os
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

from torchrl.record.loggers.csv import CSVLogger

__all__ = ["ProgressCSV", "ResumableCSVLogger"]


class ResumableCSVLogger(CSVLogger):
    """TorchRL's :class:`~torchrl.record.loggers.csv.CSVLogger` whose files resume exactly.

    Its checkpoint state is the size of every scalar file; loading truncates each file back
    to it, so the rows a killed run wrote after its last checkpoint are not duplicated when
    the resumed run writes them again.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     log = ResumableCSVLogger("run", log_dir=tmp)
        ...     log.log_scalar("r", 1.0, step=1)
        ...     state = log.state_dict()
        ...     log.log_scalar("r", 2.0, step=2)
        ...     log.load_state_dict(state)
        ...     open(f"{tmp}/run/scalars/r.csv").read()
        '1,1.0\\n'
    """

    def _create_experiment(self) -> Any:
        experiment = super()._create_experiment()
        for name in ("videos", "texts"):  # made empty up front; add_video / add_text make them when used
            with contextlib.suppress(OSError):  # rmdir: only when empty
                (Path(experiment.log_dir) / name).rmdir()
        return experiment

    def _checkpoint_state(self) -> dict[str, Any]:
        sizes = {}
        for path, handle in self.experiment.files.items():
            handle.flush()
            sizes[os.path.relpath(path, self.experiment.log_dir)] = os.path.getsize(path)
        return {"sizes": sizes}

    def _load_checkpoint_state(self, state_dict: Mapping[str, Any]) -> None:
        sizes = dict(state_dict.get("sizes", {}))
        for folder in ("scalars", "texts"):
            root = Path(self.experiment.log_dir) / folder
            for path in root.glob("**/*") if root.is_dir() else ():
                if not path.is_file():
                    continue
                rel = os.path.relpath(path, self.experiment.log_dir)
                handle = self.experiment.files.pop(str(path), None)
                if handle is not None:
                    handle.close()
                if rel in sizes:
                    with open(path, "r+") as f:
                        f.truncate(int(sizes[rel]))
                else:  # written after the checkpoint only
                    path.unlink()


class ProgressCSV:
    """The ``progress.csv`` of a run, written by
    :class:`~torchrl_sc.trainers.reporting.GenerationLogHook`: :meth:`write` appends a
    generation's row (the header first, in a new file), flushed at once. A row has the
    generation's counters, whether it was ranked for real (``real``: 1 / 0), the real
    ``best_fitness`` (empty in a surrogate generation), the surrogate ``best_q`` (empty where
    none was computed) and the test results of that generation (empty when none ran).

    Its checkpoint state is the file's :meth:`size`; :meth:`resume` at that size drops the
    rows a killed run wrote after the checkpoint, and the next row is appended after it.

    Args:
        path: the file (its folder is made at the first row).

    Examples:
        >>> import tempfile
        >>> log = ProgressCSV(Path(tempfile.mkdtemp()) / "progress.csv")
        >>> metrics = {"train/generation": 1, "train/frames": 100, "train/pop_frames": 80, "train/rl_frames": 20}
        >>> log.write({**metrics, "train/real": 1, "pop/best_fitness": 3.5}, test={})
        >>> log.path.read_text().splitlines()[1]
        '1,100,80,20,0,1,3.5,,,,,'
    """

    FIELDS = (
        "generation",
        "frames",
        "pop_frames",
        "rl_frames",
        "updates",
        "real",
        "best_fitness",
        "best_q",
        "champion_return",
        "rl_return",
        "mu_return",
        "final_score",
    )

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file: IO[str] | None = None
        self._writer: csv.DictWriter | None = None
        self._resume_offset: int | None = None  # the file's size at the loaded checkpoint

    def write(self, metrics: dict[str, Any], test: dict[str, Any]) -> None:
        """Append the row of a generation's ``metrics`` (``train/*``, ``pop/best_fitness``,
        ``sc/best_q``) and of its ``test`` results (``eval/*``; empty: none ran)."""
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            resuming = self._resume_offset is not None
            if resuming:  # drop what a killed run wrote after its checkpoint, then append
                with open(self.path, "r+") as f:
                    f.truncate(self._resume_offset)
            self._file = open(self.path, "a" if resuming else "w", newline="")  # noqa: SIM115
            self._writer = csv.DictWriter(self._file, fieldnames=self.FIELDS)
            if not resuming:
                self._writer.writeheader()
        self._writer.writerow(
            {
                "generation": metrics["train/generation"],
                "frames": metrics["train/frames"],
                "pop_frames": metrics["train/pop_frames"],
                "rl_frames": metrics["train/rl_frames"],
                "updates": metrics.get("train/updates", 0),
                "real": metrics["train/real"],
                "best_fitness": metrics.get("pop/best_fitness", ""),
                "best_q": metrics.get("sc/best_q", ""),
                "champion_return": test.get("eval/champion_return", ""),
                "rl_return": test.get("eval/rl_return", ""),
                "mu_return": test.get("eval/mu_return", ""),
                "final_score": test.get("eval/final_score", ""),
            }
        )
        assert self._file is not None
        self._file.flush()

    def size(self) -> int | None:
        """The file's size in bytes, all rows written flushed (``None``: no file yet)."""
        if self._file is not None:
            self._file.flush()
        return self.path.stat().st_size if self.path.exists() else None

    def resume(self, size: int | None) -> None:
        """Continue after a checkpoint taken at :meth:`size` ``size``: the next row goes
        after its first ``size`` bytes (``None``: a new file, header first)."""
        self.close()
        self._resume_offset = None if size is None else int(size)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
            self._writer = None
