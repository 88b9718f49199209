"""``torchrl-sc sweep``: a grid of training runs, one folder each, resumable.

``torchrl-sc sweep [experiment=NAME] [sweep_dir=...] [workers=N] [runner=local|ray]
[address=...] [seeds=N] key=a,b ...`` (every comma list is a grid axis);
``torchrl-sc sweep status SWEEP_DIR`` prints the progress table and runs nothing;
``torchrl-sc sweep experiment=list`` lists the named experiments.
"""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.lab.sweep.experiments import experiment_lines
from torchrl_sc.lab.sweep.grid import (
    SweepPlan,
    check_run_folders,
    check_same_sweep,
    option_dict,
    parse_sweep_args,
)
from torchrl_sc.lab.sweep.jobs import child_env
from torchrl_sc.lab.sweep.options import SWEEP_OPTIONS
from torchrl_sc.lab.sweep.progress import format_table, read_run

__all__ = ["sweep_command", "sweep_help", "sweep_status", "validated_plan", "validation_child"]


def sweep_help() -> str:
    """The ``torchrl-sc sweep --help`` text."""
    return "\n".join(
        [
            "usage: torchrl-sc sweep [experiment=NAME] [sweep_dir=DIR] [workers=N] [runner=local|ray] key=a,b ...",
            "       torchrl-sc sweep status SWEEP_DIR      (or sweep_dir=SWEEP_DIR: the progress table, from the files; runs nothing)",
            "",
            "Every train option is accepted (torchrl-sc --help); a comma list is a grid axis. One run",
            "folder per combination, SWEEP_DIR/{env}__{algo}__{seed}[__key=value ...]. Running the same",
            "command again skips completed runs, resumes interrupted ones from their checkpoint and",
            "starts the rest; failed / diverged runs are reported (retry_failed=true runs them again).",
            "",
            "sweep options:",
            *[f"  {k + '=':<14} {v}" for k, v in SWEEP_OPTIONS.items()],
            "",
            "experiments (experiment=NAME; frames=, seeds=, env= and other options scale them):",
            *[f"  {line}" for line in experiment_lines()],
            "",
            "example: torchrl-sc sweep experiment=paper-main env=Hopper-v5 frames=1000000 seeds=3 workers=2",
        ]
    )


def sweep_status(sweep_dir: str | Path) -> list[str]:
    """The progress table of a sweep folder, read from its ``sweep.json`` and run folders.

    Raises:
        ConfigError: ``sweep_dir`` holds no readable ``sweep.json``.

    Examples:
        >>> sweep_status("no/such/sweep")
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: sweep_dir: no/such/sweep has no sweep.json (not a sweep folder)
    """
    path = Path(sweep_dir) / "sweep.json"
    if not path.is_file():
        raise ConfigError(f"sweep_dir: {sweep_dir} has no sweep.json (not a sweep folder)")
    try:
        runs = json.loads(path.read_text())["runs"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"sweep_dir: {path} cannot be read ({err})") from None
    rows = []
    for name, entry in runs.items():
        budget = int(option_dict(entry.get("options", [])).get("frames", 0) or 0)
        rows.append(read_run(Path(sweep_dir) / name, budget))
    return format_table(rows)


_CHILD = "from torchrl_sc.lab.sweep.command import validation_child; validation_child()"


def validated_plan(args: list[str]) -> SweepPlan:
    """:func:`~torchrl_sc.lab.sweep.grid.parse_sweep_args` of ``args``, computed where torch
    already is: in this process when it has imported torch, else in a short-lived child.

    Checking every run's config imports torch, TorchRL and gymnasium (the env ids, the
    devices), 750-900 MB that a sweep's parent would otherwise hold for the whole sweep
    while it only starts and watches its runs; the child checks and exits and the parent
    stays at ~100 MB. The plan, the messages and the exit codes are the same either way.

    Raises:
        ConfigError: the child's one-line error (bad input).
        RuntimeError: the child failed otherwise (its output is on stderr).

    Examples:
        >>> [r.name for r in validated_plan(["algo=erl", "env=Hopper-v5", "seeds=2", "frames=3000"]).runs]
        ['Hopper-v5__erl__0', 'Hopper-v5__erl__1']
    """
    if "torch" in sys.modules:
        return parse_sweep_args(args)

    with tempfile.TemporaryDirectory(prefix="torchrl_sc_sweep_") as tmp:
        result = Path(tmp) / "plan.pickle"
        done = subprocess.run(
            [sys.executable, "-c", _CHILD, str(result)],
            input=json.dumps(list(args)),
            capture_output=True,
            text=True,
            env=child_env(),  # the same torchrl_sc as this process
            check=False,
        )
        outcome = pickle.loads(result.read_bytes()) if result.is_file() else None
    if outcome is None:
        sys.stderr.write(done.stdout + done.stderr)
        raise RuntimeError(f"sweep: checking the options in a child process failed (exit {done.returncode})")
    sys.stderr.write(done.stderr)  # the checks' warnings, as if they had run here
    kind, value = outcome
    if kind == "error":
        raise ConfigError(value)
    return value


def validation_child() -> None:
    """The child of :func:`validated_plan`: ``args`` as JSON on stdin; writes
    ``("plan", plan)`` or ``("error", message)`` to the file named by ``argv[1]``."""
    args = json.loads(sys.stdin.read())
    try:
        outcome: tuple[str, object] = ("plan", parse_sweep_args(args))
    except ConfigError as err:
        outcome = ("error", str(err))
    Path(sys.argv[1]).write_bytes(pickle.dumps(outcome))


def sweep_command(args: list[str]) -> int:
    """``torchrl-sc sweep ...``: returns the exit code (2 on bad input, nothing written).

    With no option at all it prints the usage (:func:`sweep_help`) and returns 2, as
    ``torchrl-sc`` alone does: it never starts a grid nobody named. The options are checked
    by :func:`validated_plan`, so a sweep started from the command line never imports
    torch itself (its runs do, each in its own process).

    Examples:
        >>> sweep_command(["workers=two"])  # stderr: error: workers: must be an integer >= 1, got 'two'
        2
    """
    if any(a in ("-h", "--help", "help") for a in args):
        print(sweep_help())
        return 0
    if not args:  # a sweep names its grid: a bare one would train train's defaults under sweeps/grid
        print(sweep_help())
        return 2
    if "experiment=list" in [a.replace(" ", "") for a in args]:
        print("\n".join(experiment_lines()))
        return 0
    try:
        if args and args[0] == "status":
            if len(args) != 2:
                raise ConfigError("status: give torchrl-sc sweep status SWEEP_DIR")
            # sweep_dir=SWEEP_DIR as well: how the sweep itself was started
            print("\n".join(sweep_status(args[1].removeprefix("sweep_dir="))))
            return 0
        plan = validated_plan(args)  # torch-free here: a child checks what needs torch
        check_same_sweep(plan)
        check_run_folders(plan)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from torchrl_sc.lab.sweep.runner import run_sweep

    return run_sweep(plan)
