"""The Ray runner: each run of a sweep inside a Ray task (``num_cpus=threads``,
``num_gpus=1`` on CUDA), so the run folders must be on a filesystem every Ray worker sees.
Ray is imported only when a sweep asks for ``runner=ray``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Any

from torchrl_sc.lab.sweep.grid import SweepPlan
from torchrl_sc.lab.sweep.jobs import Job, child_env, open_log

__all__ = ["STOP_FILE", "RayRunner", "ray_child", "task_resources"]

STOP_FILE = ".stop"  # in the sweep folder: asks the Ray tasks' children to stop (SIGTERM)


def task_resources(config: dict[str, Any]) -> tuple[int, int]:
    """``(num_cpus, num_gpus)`` of a run's Ray task, from its resolved config: its
    ``threads``, and one GPU when its device is CUDA (:func:`~torchrl_sc.lab.sweep.grid.ray_device`).

    Examples:
        >>> task_resources({"threads": 2, "device": "cuda"}), task_resources({"device": "cpu"})
        ((2, 1), (1, 0))
    """
    return int(config.get("threads", 1)), 1 if str(config.get("device", "cpu")).startswith("cuda") else 0


def ray_child(command: list[str], log_path: str, stop_path: str, env_extra: dict[str, str]) -> int:
    """A Ray task: run one child with the worker's own Python, with ``CUDA_VISIBLE_DEVICES``
    naming the GPUs the task reserved (so ``device=cuda`` is that GPU), and forward a stop
    request (the sweep's stop file) as SIGTERM."""
    import ray

    command = [sys.executable, *command[1:]]  # the driver's interpreter path need not exist on the worker
    env = dict(os.environ) | env_extra
    gpus = ray.get_gpu_ids()
    if gpus:  # the task's own GPUs, also where RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES keeps Ray from saying so
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(i) for i in gpus)
    with open(log_path, "a") as log:
        proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        signalled = False
        while proc.poll() is None:
            if not signalled and os.path.exists(stop_path):
                proc.send_signal(signal.SIGTERM)
                signalled = True
            time.sleep(0.5)
    return proc.returncode


class RayRunner:
    """One Ray task per run (``num_cpus=threads``, ``num_gpus=1`` when the run's device is
    CUDA); Ray's scheduler decides how many run at once. ``address``: an existing cluster,
    else a local instance. A stop asks every task's child to checkpoint and exit through
    ``SWEEP_DIR/.stop`` (the folder is shared with the workers, like the run folders)."""

    def __init__(self, plan: SweepPlan) -> None:
        import ray

        self.ray = ray
        self.started_ray = not ray.is_initialized()
        if self.started_ray:
            kwargs: dict[str, Any] = {"include_dashboard": False}
            if plan.address:
                kwargs["address"] = plan.address
            ray.init(**kwargs)
        self.plan = plan
        self.slots = 1 << 30
        self.refs: dict[Any, Job] = {}
        self.tasks: dict[tuple[int, int], Any] = {}  # one remote function per (CPUs, GPUs)
        self.stop_path = plan.sweep_dir / STOP_FILE
        if self.stop_path.exists():  # left by a sweep that was killed
            self.stop_path.unlink()
        env = child_env()
        self.env_extra = {"PYTHONPATH": env["PYTHONPATH"]} if env.get("PYTHONPATH") else {}

    def start(self, job: Job) -> None:
        open_log(job).close()
        need = task_resources(self.plan.configs.get(job.run.name, {}))
        if need not in self.tasks:
            self.tasks[need] = self.ray.remote(num_cpus=need[0], num_gpus=need[1])(ray_child)
        task = self.tasks[need]
        ref = task.remote(job.command, str(job.run_dir / "train.log"), str(self.stop_path), self.env_extra)
        self.refs[ref] = job

    def poll(self) -> list[tuple[Job, int]]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=0)
        done = []
        for ref in ready:
            job = self.refs.pop(ref)
            try:
                rc = int(self.ray.get(ref))
            except Exception:  # the task itself died (worker lost): report it like a dead child
                rc = -1
            done.append((job, rc))
        return done

    @property
    def procs(self) -> dict[str, Any]:
        return {job.run.name: ref for ref, job in self.refs.items()}

    def stop(self) -> None:
        self.stop_path.touch()

    def close(self) -> None:
        self.stop_path.unlink(missing_ok=True)
        if self.started_ray:
            self.ray.shutdown()
