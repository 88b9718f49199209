"""The local runner: a sweep's runs as child processes on this machine, ``workers`` at a time."""

from __future__ import annotations

import signal
import subprocess
from typing import TextIO

from torchrl_sc.lab.sweep.jobs import Job, child_env, open_log

__all__ = ["LocalRunner"]


class LocalRunner:
    """Child processes on this machine, ``workers`` at a time, each in its own session so a
    terminal's Ctrl-C reaches the sweep only (which then sends SIGTERM to each child)."""

    def __init__(self, workers: int) -> None:
        self.slots = workers
        self.procs: dict[str, tuple[Job, subprocess.Popen, TextIO]] = {}

    def start(self, job: Job) -> None:
        log = open_log(job)
        proc = subprocess.Popen(
            job.command, stdout=log, stderr=subprocess.STDOUT, env=child_env(), start_new_session=True
        )
        self.procs[job.run.name] = (job, proc, log)

    def poll(self) -> list[tuple[Job, int]]:
        done = []
        for name, (job, proc, log) in list(self.procs.items()):
            rc = proc.poll()
            if rc is not None:
                log.close()
                del self.procs[name]
                done.append((job, rc))
        return done

    def stop(self) -> None:
        for _job, proc, _log in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)

    def close(self) -> None:
        pass
