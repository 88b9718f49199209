"""A sweep's jobs: the child command of one run, the environment and the log it runs with.

Every run is the same child process, ``python -m torchrl_sc.cli train run_dir=RUN ...``
for a fresh start or ``... train resume=RUN`` for a run with a checkpoint, its stdout and
stderr appended to ``RUN/train.log``.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import torchrl_sc
from torchrl_sc.lab.runfolder import LOCK_NAME, has_checkpoint, hold_run_lock
from torchrl_sc.lab.sweep.grid import RunSpec, SweepPlan

__all__ = ["Job", "child_env", "make_job", "open_log"]


@dataclass
class Job:
    """A run to start: its spec, folder, the action (``fresh`` or ``resume``) and command."""

    run: RunSpec
    run_dir: Path
    action: str
    command: list[str]


def child_env() -> dict[str, str]:
    """The children import the same ``torchrl_sc`` as the sweep (a source checkout first
    on ``PYTHONPATH``)."""
    env = dict(os.environ)
    root = str(Path(torchrl_sc.__file__).resolve().parents[1])
    if "site-packages" not in root:
        env["PYTHONPATH"] = os.pathsep.join([root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    return env


def make_job(plan: SweepPlan, run: RunSpec, action: str) -> Job:
    """The child command of one run; a ``fresh`` start first clears what a start that never
    reached a checkpoint left (``train.log`` is kept and appended to), holding the folder's
    lock meanwhile.

    Raises:
        ConfigError: another process holds the folder's lock (the run is in use).
    """
    run_dir = plan.sweep_dir / run.name
    train = [sys.executable, "-m", "torchrl_sc.cli", "train"]
    if action == "resume":
        command = [*train, f"resume={run_dir}"]
    else:
        if run_dir.is_dir() and not has_checkpoint(run_dir):
            with hold_run_lock(run_dir, "run_dir"):  # never clears a folder a process trains in
                for p in run_dir.iterdir():
                    if p.name not in ("train.log", LOCK_NAME):
                        shutil.rmtree(p) if p.is_dir() else p.unlink()
        given = {o.split("=", 1)[0] for o in run.overrides}
        extra = [] if "progress_bar" in given else ["progress_bar=false"]
        command = [*train, f"run_dir={run_dir}", *run.overrides, *extra]
    return Job(run, run_dir, action, command)


def open_log(job: Job) -> TextIO:
    job.run_dir.mkdir(parents=True, exist_ok=True)
    log = open(job.run_dir / "train.log", "a")  # noqa: SIM115 (closed when the child ends)
    log.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} sweep: {job.action}: {' '.join(job.command)}\n")
    log.flush()
    return log
