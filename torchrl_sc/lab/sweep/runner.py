"""Running a sweep: which runs to start, skip or resume, and the two runners.

Every run is the same child process, ``python -m torchrl_sc.cli train run_dir=RUN ...``
for a fresh start or ``... train resume=RUN`` for a run with a checkpoint, its stdout and
stderr appended to ``RUN/train.log``. The local runner starts ``workers`` of them at a
time; the Ray runner runs each inside a Ray task (``num_cpus=threads``, ``num_gpus=1`` on
CUDA), so the run folders must be on a filesystem every Ray worker sees.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import torchrl_sc
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.faults import one_line
from torchrl_sc.lab.provenance import TIME_FORMAT, is_dirty
from torchrl_sc.lab.runfolder import LOCK_NAME, hold_run_lock, run_lock_holder
from torchrl_sc.lab.sweep.grid import RunSpec, SweepPlan
from torchrl_sc.lab.sweep.progress import STALE_S, format_table, read_run

__all__ = ["Job", "LocalRunner", "RayRunner", "decide", "run_sweep"]

STOP_FILE = ".stop"  # in the sweep folder: asks the Ray tasks' children to stop (SIGTERM)
SIGNAL_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


@dataclass
class Job:
    """A run to start: its spec, folder, the action (``fresh`` or ``resume``) and command."""

    run: RunSpec
    run_dir: Path
    action: str
    command: list[str]


def _has_checkpoint(run_dir: Path) -> bool:
    folder = run_dir / "checkpoints"
    return folder.is_dir() and any(p.is_dir() and p.name.startswith("checkpoint-") for p in folder.iterdir())


def _status(run_dir: Path) -> str | None:
    try:
        return str(json.loads((run_dir / "summary.json").read_text()).get("status"))
    except (OSError, ValueError, AttributeError):
        return None


def decide(run_dir: Path, *, retry_failed: bool = False) -> str:
    """What a (re-)run of the sweep does with one run folder.

    ``skip`` (``summary.json`` says ``completed``), ``failed`` (``failed`` / ``diverged``:
    reported, not run again unless ``retry_failed``), ``resume`` (a checkpoint) or
    ``fresh`` (no folder, or one without a checkpoint).

    Examples:
        >>> decide(Path("no/such/run"))
        'fresh'
    """
    status = _status(run_dir)
    if status == "completed":
        return "skip"
    if status in ("failed", "diverged") and not retry_failed:
        return "failed"
    return "resume" if _has_checkpoint(run_dir) else "fresh"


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


def _child_env() -> dict[str, str]:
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
        if run_dir.is_dir() and not _has_checkpoint(run_dir):
            with hold_run_lock(run_dir, "run_dir"):  # never clears a folder a process trains in
                for p in run_dir.iterdir():
                    if p.name not in ("train.log", LOCK_NAME):
                        shutil.rmtree(p) if p.is_dir() else p.unlink()
        given = {o.split("=", 1)[0] for o in run.overrides}
        extra = [] if "progress_bar" in given else ["progress_bar=false"]
        command = [*train, f"run_dir={run_dir}", *run.overrides, *extra]
    return Job(run, run_dir, action, command)


def _next_job(plan: SweepPlan, run: RunSpec) -> tuple[Job | None, str, str]:
    """Decide again when a queued run's turn comes (another process may have completed,
    failed or started it meanwhile): ``(job, "", "")`` to start, or ``(None, state, line)``."""
    run_dir = plan.sweep_dir / run.name
    action = decide(run_dir, retry_failed=plan.retry_failed)
    if action == "skip":
        return None, "completed", f"completed {run.name} (elsewhere, meanwhile)"
    if action == "failed":
        status = str(_status(run_dir))
        return None, status, f"{run.name}: {status} elsewhere meanwhile, not run again (retry_failed=true runs it)"
    holder = _in_use(run_dir)
    if holder is None:
        try:
            return make_job(plan, run, action), "", ""
        except ConfigError:  # locked between the check and the cleanup
            holder = _in_use(run_dir) or f"{run.name}: being trained by another process; not started here"
    return None, "in use", holder


def _open_log(job: Job) -> TextIO:
    job.run_dir.mkdir(parents=True, exist_ok=True)
    log = open(job.run_dir / "train.log", "a")  # noqa: SIM115 (closed when the child ends)
    log.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} sweep: {job.action}: {' '.join(job.command)}\n")
    log.flush()
    return log


class LocalRunner:
    """Child processes on this machine, ``workers`` at a time, each in its own session so a
    terminal's Ctrl-C reaches the sweep only (which then sends SIGTERM to each child)."""

    def __init__(self, workers: int) -> None:
        self.slots = workers
        self.procs: dict[str, tuple[Job, subprocess.Popen, TextIO]] = {}

    def start(self, job: Job) -> None:
        log = _open_log(job)
        proc = subprocess.Popen(
            job.command, stdout=log, stderr=subprocess.STDOUT, env=_child_env(), start_new_session=True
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


def task_resources(config: dict[str, Any]) -> tuple[int, int]:
    """``(num_cpus, num_gpus)`` of a run's Ray task, from its resolved config: its
    ``threads``, and one GPU when its device is CUDA (:func:`~torchrl_sc.lab.sweep.grid.ray_device`).

    Examples:
        >>> task_resources({"threads": 2, "device": "cuda"}), task_resources({"device": "cpu"})
        ((2, 1), (1, 0))
    """
    return int(config.get("threads", 1)), 1 if str(config.get("device", "cpu")).startswith("cuda") else 0


def _ray_child(command: list[str], log_path: str, stop_path: str, env_extra: dict[str, str]) -> int:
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
        env = _child_env()
        self.env_extra = {"PYTHONPATH": env["PYTHONPATH"]} if env.get("PYTHONPATH") else {}

    def start(self, job: Job) -> None:
        _open_log(job).close()
        need = task_resources(self.plan.configs.get(job.run.name, {}))
        if need not in self.tasks:
            self.tasks[need] = self.ray.remote(num_cpus=need[0], num_gpus=need[1])(_ray_child)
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


def _outcome(job: Job, rc: int) -> tuple[str, str | None]:
    """``(status, problem line or None)`` of a child that ended with ``rc``."""
    log = job.run_dir / "train.log"
    status = _status(job.run_dir)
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


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _write_sweep_json(plan: SweepPlan) -> dict[str, Any]:
    """``sweep.json``: this invocation's grid, plus every invocation in ``history`` (a sweep
    run over days may span commits): its start ``time``, ``commit``, ``dirty`` flag and
    ``command``, the ``runs`` it started or resumed (:func:`_record_started`) and when it
    ``ended`` (:func:`_record_ended`; missing where the invocation was killed). The frames
    each run advanced over are in the run's ``sessions.json``
    (:func:`torchrl_sc.lab.provenance.session_ranges`), which the report matches to the
    invocation by run name and time. Returns this invocation's entry."""
    path = plan.sweep_dir / "sweep.json"
    meta = plan.to_json()
    try:
        history = list(json.loads(path.read_text()).get("history", []))
    except (OSError, ValueError, AttributeError, TypeError):
        history = []
    entry = {
        "time": time.strftime(TIME_FORMAT),
        "commit": meta["commit"],
        "dirty": is_dirty(meta["commit"]),
        "command": meta["command"],
        "runs": [],
    }
    _write_json(path, meta | {"history": [*history, entry]})
    return entry


def _update_invocation(plan: SweepPlan, entry: dict[str, Any]) -> None:
    """Write ``entry`` (this invocation's, changed) over its copy in ``sweep.json``'s history
    (the last one with its start time and commit); the rest of the file is kept."""
    path = plan.sweep_dir / "sweep.json"
    try:
        data = json.loads(path.read_text())
        history = list(data.get("history", []))
    except (OSError, ValueError, AttributeError, TypeError):
        return
    for i in range(len(history) - 1, -1, -1):
        h = history[i]
        if isinstance(h, dict) and (h.get("time"), h.get("commit")) == (entry["time"], entry["commit"]):
            history[i] = entry
            _write_json(path, data | {"history": history})
            return


def _record_started(plan: SweepPlan, entry: dict[str, Any], name: str) -> None:
    if name not in entry["runs"]:
        entry["runs"].append(name)
        _update_invocation(plan, entry)


def _record_ended(plan: SweepPlan, entry: dict[str, Any]) -> None:
    entry["ended"] = time.strftime(TIME_FORMAT)
    _update_invocation(plan, entry)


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


def run_sweep(plan: SweepPlan, *, out: TextIO | None = None) -> int:
    """Run ``plan``: skip completed runs, resume the ones with a checkpoint, start the others;
    print a progress table every ``plan.refresh`` seconds and one line per run that fails.

    Returns:
        0 when every run completed, 1 when one failed, diverged or died, 130 / 143 when
        SIGINT / SIGTERM stopped the sweep (its runs checkpointed; the same command resumes).
    """
    out = out or sys.stdout
    tty = out.isatty()
    try:
        pool: LocalRunner | RayRunner = RayRunner(plan) if plan.runner == "ray" else LocalRunner(plan.workers)
    except Exception as err:  # Ray cannot start or reach the cluster: nothing was written
        print(f"error: runner: ray cannot start ({type(err).__name__}: {one_line(err, 300)})", file=sys.stderr)
        return 2
    plan.sweep_dir.mkdir(parents=True, exist_ok=True)
    invocation = _write_sweep_json(plan)
    queue, problems, states = [], [], {}
    for run in start_order(plan.runs):
        action = decide(plan.sweep_dir / run.name, retry_failed=plan.retry_failed)
        if action == "skip":
            states[run.name] = "completed"
        elif action == "failed":
            status = _status(plan.sweep_dir / run.name)
            states[run.name] = str(status)
            problems.append(
                f"{run.name}: {status} earlier, not run again (retry_failed=true runs it); see {plan.sweep_dir / run.name / 'train.log'}"
            )
        elif (holder := _in_use(plan.sweep_dir / run.name)) is not None:
            states[run.name] = "in use"
            problems.append(holder)
        else:
            queue.append((run, action))
    counts = {a: sum(1 for _, b in queue if b == a) for a in ("fresh", "resume")}
    done = sum(s == "completed" for s in states.values())
    failed = sum(s in ("failed", "diverged") for s in states.values())
    busy = sum(s == "in use" for s in states.values())
    print(
        f"sweep {plan.sweep_dir}: {len(plan.runs)} runs; {done} completed (skipped), "
        f"{counts['resume']} to resume, {counts['fresh']} to start, {failed} failed earlier"
        + (f", {busy} in use by another process" if busy else "")
        + f"; runner {plan.runner}"
        + (f", {plan.workers} at a time" if plan.runner == "local" else ""),
        file=out,
        flush=True,
    )
    for line in problems:
        print(line, file=out, flush=True)
    stop: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        if not stop:
            print(
                f"{signal.Signals(signum).name}: stopping the runs (each checkpoints and exits) ...",
                file=out,
                flush=True,
            )
        stop.append(signum)
        pool.stop()  # a second signal goes on too: the children stop at once

    previous = {s: signal.signal(s, on_signal) for s in SIGNAL_EXIT}
    table_lines, last_table = 0, 0.0

    def show(final: bool = False) -> None:
        nonlocal table_lines, last_table
        rows = []
        for run in plan.runs:
            live = run.name in pool.procs
            row = read_run(plan.sweep_dir / run.name, plan.budgets.get(run.name, 0), live=live)
            if not live and run.name in states and states[run.name] not in ("completed",):
                row.status = states[run.name]
            rows.append(row)
        lines = format_table(rows)
        if tty and table_lines and not final:
            out.write(f"\x1b[{table_lines}F\x1b[J")  # redraw in place
        out.write("\n".join(lines) + "\n")
        out.flush()
        table_lines, last_table = (0 if final else len(lines)), time.monotonic()

    try:
        while queue or pool.procs:
            while queue and not stop and len(pool.procs) < pool.slots:
                run, _ = queue.pop(0)
                job, state, line = _next_job(plan, run)
                if job is None:
                    states[run.name] = state
                    if state != "completed":
                        problems.append(line)
                    print(line, file=out, flush=True)
                    continue
                pool.start(job)
                _record_started(plan, invocation, run.name)
                table_lines = 0
                print(f"{job.action:>9} {run.name}  (log: {job.run_dir / 'train.log'})", file=out, flush=True)
            if stop and not pool.procs:
                break
            for job, rc in pool.poll():
                status, problem = _outcome(job, rc)
                if status == "interrupted" and not stop:  # stopped by someone else: not done
                    problem = f"{job.run.name}: interrupted (a signal from outside the sweep); running the sweep again resumes it"
                states[job.run.name] = status
                table_lines = 0
                print(f"{status:>9} {job.run.name}" if problem is None else problem, file=out, flush=True)
                if problem is not None:
                    problems.append(problem)
            if time.monotonic() - last_table >= plan.refresh:
                show()
            time.sleep(0.2)
        if table_lines == 0:  # something happened since the last table (or none was shown)
            show(final=True)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        pool.close()
        _record_ended(plan, invocation)
    if stop:
        print(f"resume with: {plan.resume_command()}", file=out, flush=True)
        return SIGNAL_EXIT[signal.Signals(stop[0])]
    return 1 if problems else 0
