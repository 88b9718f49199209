"""Running a sweep: which runs to start, skip or resume, and the loop that starts them,
watches them and reports.

What each run is (its child command, its log) is :mod:`~torchrl_sc.lab.sweep.jobs`; the
runners that start them are :class:`~torchrl_sc.lab.sweep.local.LocalRunner` (``workers``
child processes at a time) and :class:`~torchrl_sc.lab.sweep.ray_tasks.RayRunner` (one Ray
task per run); ``sweep.json``'s history is :mod:`~torchrl_sc.lab.sweep.invocations`.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.faults import one_line
from torchrl_sc.lab.runfolder import LOCK_NAME, has_checkpoint, run_lock_holder, summary_status
from torchrl_sc.lab.sweep.grid import RunSpec, SweepPlan
from torchrl_sc.lab.sweep.invocations import record_ended, record_started, write_sweep_json
from torchrl_sc.lab.sweep.jobs import Job, make_job
from torchrl_sc.lab.sweep.local import LocalRunner
from torchrl_sc.lab.sweep.progress import STALE_S, format_table, read_run

__all__ = ["decide", "run_sweep", "start_order"]

SIGNAL_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


def decide(run_dir: Path, *, retry_failed: bool = False) -> str:
    """What a (re-)run of the sweep does with one run folder.

    ``skip`` (``summary.json`` says ``completed``), ``failed`` (``failed`` / ``diverged``:
    reported, not run again unless ``retry_failed``), ``resume`` (a checkpoint) or
    ``fresh`` (no folder, or one without a checkpoint).

    Examples:
        >>> decide(Path("no/such/run"))
        'fresh'
    """
    status = summary_status(run_dir)
    if status == "completed":
        return "skip"
    if status in ("failed", "diverged") and not retry_failed:
        return "failed"
    return "resume" if has_checkpoint(run_dir) else "fresh"


def _in_use(run_dir: Path) -> str | None:
    """The line to report when another process trains in ``run_dir`` (an earlier sweep's
    child outliving its driver, or a ``torchrl-sc train`` by hand): the sweep leaves it alone.

    A folder without a lock file was written by code older than the lock: it counts as in
    use while its logs are fresh (written in the last :data:`STALE_S` seconds, no newer
    ``summary.json``), the ``sweep status`` guess."""
    pid = run_lock_holder(run_dir)
    if pid is not None:
        who = f"process {pid}" if pid > 0 else "another process"
        return f"{run_dir.name}: being trained by {who}; not started here (run the sweep again once it ends)"
    if run_dir.is_dir() and not (run_dir / LOCK_NAME).exists() and read_run(run_dir, 0).status == "running":
        return (
            f"{run_dir.name}: its logs were written in the last {STALE_S / 60:.0f} min by code without a run-folder "
            "lock; not started here (stop that process, or run the sweep again once its logs are older)"
        )
    return None


def _next_job(plan: SweepPlan, run: RunSpec) -> tuple[Job | None, str, str]:
    """Decide again when a queued run's turn comes (another process may have completed,
    failed or started it meanwhile): ``(job, "", "")`` to start, or ``(None, state, line)``."""
    run_dir = plan.sweep_dir / run.name
    action = decide(run_dir, retry_failed=plan.retry_failed)
    if action == "skip":
        return None, "completed", f"completed {run.name} (elsewhere, meanwhile)"
    if action == "failed":
        status = str(summary_status(run_dir))
        return None, status, f"{run.name}: {status} elsewhere meanwhile, not run again (retry_failed=true runs it)"
    holder = _in_use(run_dir)
    if holder is None:
        try:
            return make_job(plan, run, action), "", ""
        except ConfigError:  # locked between the check and the cleanup
            holder = _in_use(run_dir) or f"{run.name}: being trained by another process; not started here"
    return None, "in use", holder


def _outcome(job: Job, rc: int) -> tuple[str, str | None]:
    """``(status, problem line or None)`` of a child that ended with ``rc``."""
    log = job.run_dir / "train.log"
    status = summary_status(job.run_dir)
    if rc == 0 and status == "completed":
        return "completed", None
    if rc in (130, 143) and status == "interrupted":
        return "interrupted", None
    if rc == 1 and status in ("failed", "diverged"):
        try:
            error = json.loads((job.run_dir / "summary.json").read_text()).get("error", "")
        except (OSError, ValueError):
            error = ""
        return status, f"{job.run.name}: {status}: {error} (log: {log})"
    how = f"exit code {rc}" if rc >= 0 else f"killed by signal {-rc}" if rc > -64 else "its Ray task died"
    return "died", f"{job.run.name}: died ({how}{_last_error(log)}); see {log}"


def _last_error(log: Path) -> str:
    """``: error: ...`` when the log's last lines hold the child's one-line error."""
    try:
        with open(log, "rb") as f:
            f.seek(0, 2)
            f.seek(max(f.tell() - 4096, 0))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return ""
    starts = [i for i, line in enumerate(lines) if line.startswith("== ") and " sweep: " in line]
    lines = lines[starts[-1] :] if starts else lines  # this session's lines only
    errors = [line for line in lines if line.startswith("error: ")]
    return f": {errors[-1]}" if errors else ""


def start_order(runs: list[RunSpec]) -> list[RunSpec]:
    """The order a sweep starts its runs in: seed by seed (every run of the first seed, in
    grid order, then every run of the next), so a sweep stopped part way, as one over several
    sessions is, holds every algorithm and option at the same seeds instead of all the seeds
    of the first algorithm. Seeds come in the order the grid first gives them.

    Examples:
        >>> runs = [RunSpec(f"Hopper-v5__{a}__{s}", ("env=Hopper-v5", f"algo={a}", f"seed={s}"))
        ...         for a in ("erl", "serl-g") for s in (0, 1)]
        >>> [r.name for r in start_order(runs)]
        ['Hopper-v5__erl__0', 'Hopper-v5__serl-g__0', 'Hopper-v5__erl__1', 'Hopper-v5__serl-g__1']
    """
    first = {seed: i for i, seed in enumerate(dict.fromkeys(run.options["seed"] for run in runs))}
    return sorted(runs, key=lambda run: first[run.options["seed"]])  # stable: grid order within a seed


def _pool(plan: SweepPlan) -> Any:
    """The runner ``plan`` names (Ray imported only for ``runner=ray``)."""
    if plan.runner == "ray":
        from torchrl_sc.lab.sweep.ray_tasks import RayRunner

        return RayRunner(plan)
    return LocalRunner(plan.workers)


class _Sweep:
    """One invocation of a sweep: the queue of runs to start, the state of every run that
    will not run here (and why), and the progress table."""

    def __init__(self, plan: SweepPlan, pool: Any, out: TextIO) -> None:
        self.plan, self.pool, self.out, self.tty = plan, pool, out, out.isatty()
        self.queue: list[tuple[RunSpec, str]] = []
        self.problems: list[str] = []
        self.states: dict[str, str] = {}
        self.stop: list[int] = []
        self.table_lines, self.last_table = 0, 0.0
        self.invocation: dict[str, Any] = {}

    def say(self, line: str) -> None:
        print(line, file=self.out, flush=True)

    def sort(self) -> None:
        """Decide for every run: skipped, failed earlier, in use elsewhere, or queued."""
        plan = self.plan
        for run in start_order(plan.runs):
            action = decide(plan.sweep_dir / run.name, retry_failed=plan.retry_failed)
            if action == "skip":
                self.states[run.name] = "completed"
            elif action == "failed":
                status = summary_status(plan.sweep_dir / run.name)
                self.states[run.name] = str(status)
                self.problems.append(
                    f"{run.name}: {status} earlier, not run again (retry_failed=true runs it); see {plan.sweep_dir / run.name / 'train.log'}"
                )
            elif (holder := _in_use(plan.sweep_dir / run.name)) is not None:
                self.states[run.name] = "in use"
                self.problems.append(holder)
            else:
                self.queue.append((run, action))

    def announce(self) -> None:
        plan, states = self.plan, self.states
        counts = {a: sum(1 for _, b in self.queue if b == a) for a in ("fresh", "resume")}
        done = sum(s == "completed" for s in states.values())
        failed = sum(s in ("failed", "diverged") for s in states.values())
        busy = sum(s == "in use" for s in states.values())
        self.say(
            f"sweep {plan.sweep_dir}: {len(plan.runs)} runs; {done} completed (skipped), "
            f"{counts['resume']} to resume, {counts['fresh']} to start, {failed} failed earlier"
            + (f", {busy} in use by another process" if busy else "")
            + f"; runner {plan.runner}"
            + (f", {plan.workers} at a time" if plan.runner == "local" else "")
        )
        for line in self.problems:
            self.say(line)

    def on_signal(self, signum: int, _frame: Any) -> None:
        if not self.stop:
            self.say(f"{signal.Signals(signum).name}: stopping the runs (each checkpoints and exits) ...")
        self.stop.append(signum)
        self.pool.stop()  # a second signal goes on too: the children stop at once

    def show(self, final: bool = False) -> None:
        rows = []
        for run in self.plan.runs:
            live = run.name in self.pool.procs
            row = read_run(self.plan.sweep_dir / run.name, self.plan.budgets.get(run.name, 0), live=live)
            if not live and run.name in self.states and self.states[run.name] not in ("completed",):
                row.status = self.states[run.name]
            rows.append(row)
        lines = format_table(rows)
        if self.tty and self.table_lines and not final:
            self.out.write(f"\x1b[{self.table_lines}F\x1b[J")  # redraw in place
        self.out.write("\n".join(lines) + "\n")
        self.out.flush()
        self.table_lines, self.last_table = (0 if final else len(lines)), time.monotonic()

    def start_queued(self) -> None:
        """Start queued runs while the runner has free slots (deciding again for each)."""
        while self.queue and not self.stop and len(self.pool.procs) < self.pool.slots:
            run, _ = self.queue.pop(0)
            job, state, line = _next_job(self.plan, run)
            if job is None:
                self.states[run.name] = state
                if state != "completed":
                    self.problems.append(line)
                self.say(line)
                continue
            self.pool.start(job)
            record_started(self.plan, self.invocation, run.name)
            self.table_lines = 0
            self.say(f"{job.action:>9} {run.name}  (log: {job.run_dir / 'train.log'})")

    def collect(self) -> None:
        """Report the runs that ended since the last look."""
        for job, rc in self.pool.poll():
            status, problem = _outcome(job, rc)
            if status == "interrupted" and not self.stop:  # stopped by someone else: not done
                problem = (
                    f"{job.run.name}: interrupted (a signal from outside the sweep); running the sweep again resumes it"
                )
            self.states[job.run.name] = status
            self.table_lines = 0
            self.say(f"{status:>9} {job.run.name}" if problem is None else problem)
            if problem is not None:
                self.problems.append(problem)

    def loop(self) -> None:
        while self.queue or self.pool.procs:
            self.start_queued()
            if self.stop and not self.pool.procs:
                break
            self.collect()
            if time.monotonic() - self.last_table >= self.plan.refresh:
                self.show()
            time.sleep(0.2)
        if self.table_lines == 0:  # something happened since the last table (or none was shown)
            self.show(final=True)


def run_sweep(plan: SweepPlan, *, out: TextIO | None = None) -> int:
    """Run ``plan``: skip completed runs, resume the ones with a checkpoint, start the others;
    print a progress table every ``plan.refresh`` seconds and one line per run that fails.

    Returns:
        0 when every run completed, 1 when one failed, diverged or died, 130 / 143 when
        SIGINT / SIGTERM stopped the sweep (its runs checkpointed; the same command resumes);
        2 when Ray cannot start (nothing written).
    """
    out = out or sys.stdout
    try:
        pool = _pool(plan)
    except Exception as err:  # Ray cannot start or reach the cluster: nothing was written
        print(f"error: runner: ray cannot start ({type(err).__name__}: {one_line(err, 300)})", file=sys.stderr)
        return 2
    plan.sweep_dir.mkdir(parents=True, exist_ok=True)
    sweep = _Sweep(plan, pool, out)
    sweep.invocation = write_sweep_json(plan)
    sweep.sort()
    sweep.announce()
    previous = {s: signal.signal(s, sweep.on_signal) for s in SIGNAL_EXIT}
    try:
        sweep.loop()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        pool.close()
        record_ended(plan, sweep.invocation)
    if sweep.stop:
        sweep.say(f"resume with: {plan.resume_command()}")
        return SIGNAL_EXIT[signal.Signals(sweep.stop[0])]
    return 1 if sweep.problems else 0
