"""``torchrl-sc``: the command-line entry point.

``torchrl-sc train [key=value ...]`` validates every value, creates the run directory
``{log_dir}/{env}__{algo}__{seed}__{time}``, trains with a progress bar and ends with a
summary (also written to ``summary.json``). With no overrides it runs the embedded default:
a short ERL run on Hopper-v5.

``torchrl-sc eval RUN_DIR [episodes=10] [seed=0] [actor=champion|rl|mean] [video=false]
[device=cpu]`` tests a saved actor of a run folder (:mod:`torchrl_sc.evaluate`).

``torchrl-sc sweep ...`` runs a grid of runs (:mod:`torchrl_sc.lab.sweep`); ``torchrl-sc report
SWEEP_DIR`` reports on one (:mod:`torchrl_sc.lab.report`).

A run's folder and life (its name, ``resume=``, ``summary.json``) are
:mod:`torchrl_sc.lab.training`'s; this module parses the commands and dispatches them.
"""

from __future__ import annotations

import difflib
import platform
import sys
from pathlib import Path
from typing import Any

from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.options import EVAL_OPTIONS
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.faults import TrainingFault, one_line
from torchrl_sc.lab.training import check_run_dir, make_run_folder, resume_plan, train_in_run_dir

__all__ = [
    "error_exit",
    "eval_command",
    "main",
    "report_entry",
    "train",
    "train_command",
]

USAGE = (
    "usage: torchrl-sc train [key=value ...] | torchrl-sc eval RUN_DIR [key=value ...]"
    " | torchrl-sc sweep [key=a,b ...] | torchrl-sc report SWEEP_DIR [...]"
    "   (torchrl-sc --help for every option)"
)
COMMANDS = ("train", "eval", "sweep", "report")

# ``torchrl-sc train`` with no options: a short demo that finishes in a few minutes on a
# 2-core CPU. Table 3 uses 5 trials per individual on Hopper; once the population stands up
# (1,000-step episodes) one generation is then ~50k frames, i.e. ~50k gradient updates. The
# demo evaluates each individual once; any option given switches to the plain defaults.
DEMO_JOB = ["algo=serl-i", "env=Hopper-v5", "frames=20000", "trials=1"]


def _help() -> str:
    lines = [
        "torchrl-sc: evolutionary RL with a Surrogate-assisted Controller, on TorchRL.",
        "",
        USAGE,
        "",
        "commands:",
        "  train      train one run; prints progress and a summary, writes logs to the run dir.",
        "             With no options it runs the demo job: " + " ".join(DEMO_JOB) + ";",
        "             with any option, unset options take the defaults below (Table 3 presets).",
        "             train resume=RUN_DIR continues a run from its newest checkpoint (one with no",
        "             checkpoint yet starts over; a completed run is refused unless frames=N, a",
        "             larger budget, is given with resume= to extend it);",
        "             train run_dir=DIR ... writes the new run into DIR (absent, or holding no run yet)",
        "             instead of {log_dir}/{env}__{algo}__{seed}__{time}.",
        "  eval       eval RUN_DIR [key=value ...]: test a saved actor of a run folder (its",
        "             champion.pt + champion.json ...), print mean +- std, write RUN_DIR/eval.json:",
        *[f"               {key}=  {text}" for key, text in EVAL_OPTIONS.items()],
        "  sweep      sweep [experiment=NAME] [workers=N] [runner=local|ray] key=a,b ...: a grid of",
        "             runs (every comma list is an axis), one folder each, resumable by running it",
        "             again; sweep status SWEEP_DIR prints its progress (torchrl-sc sweep --help).",
        "  report     report SWEEP_DIR [...]: report.md and figures of a sweep (torchrl-sc report --help).",
        "",
        "algorithms (algo=...):",
        *[f"  {name:<9} {algo.description}" for name, algo in ALGORITHMS.items()],
        "",
        "options (key=value, defaults shown; None = from the paper's Table 3 for the env",
        "  or the algorithm family's default, see each option):",
        *TrainConfig.help_lines(),
        "",
        "metrics: train/frames, train/generation, train/pop_frames, train/rl_frames,",
        "  train/updates, train/real, pop/best_fitness, pop/mean_fitness (real returns, real",
        "  generations only), sc/best_q, sc/mean_q (surrogate), eval/champion_return,",
        "  eval/final_score, eval/rl_return, eval/mu_return (CEM mean), rl/explore_return,",
        "  rl/{elite,selected,discarded}_rate, sc/* (S-variants), cem/actor_loss, time/*.",
        "",
        "example: torchrl-sc train algo=erl env=Hopper-v5 frames=100000 seed=1",
    ]
    return "\n".join(lines)


def eval_command(args: list[str]) -> int:
    """``torchrl-sc eval RUN_DIR [key=value ...]``: prints ``champion on ENV: MEAN +- STD
    over N episodes`` and returns 0, or prints a one-line error and returns 2.

    Examples:
        >>> eval_command(["no/such/run"])  # stderr: error: run_dir: 'no/such/run' is not a folder
        2
    """
    from torchrl_sc.evaluate import EvalError, evaluate_run, format_result, parse_eval_args

    try:
        run_dir, options = parse_eval_args(args)
        result = evaluate_run(run_dir, **options)
    except EvalError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_result(result))
    if result["video"] is not None:
        print(
            f"video: {result['video']['path']} ({result['video']['steps']} steps, return {result['video']['return']:.1f})"
        )
    return 0


EXIT_CODES = {"completed": 0, "failed": 1, "SIGINT": 130, "SIGTERM": 143}


def error_exit(err: BaseException) -> tuple[int, str] | None:
    """The exit code and the one-line message of an error that ends ``torchrl-sc``:
    bad input (:class:`~torchrl_sc.configs.checks.ConfigError`, raised before anything
    is written; :class:`~torchrl_sc.checkpoint.CheckpointError`: a bad resume folder) exits 2, a fault during training
    (:class:`~torchrl_sc.faults.TrainingFault`: an env failed, the RL agent diverged, no
    space left: :class:`~torchrl_sc.files.DiskFullError`, as is an ``ENOSPC``
    ``OSError``) exits 1; ``None`` for anything else (a bug: its traceback is kept).

    Examples:
        >>> error_exit(ConfigError("frames: must be an integer > 0, got -5"))
        (2, 'error: frames: must be an integer > 0, got -5')
        >>> error_exit(KeyError("x")) is None
        True
    """
    if isinstance(err, ConfigError):  # before any import: bad input answers at once
        return 2, f"error: {one_line(err, 2000)}"
    from torchrl_sc.checkpoint import CheckpointError
    from torchrl_sc.files import disk_full

    if isinstance(err, CheckpointError):
        return 2, f"error: {one_line(err, 2000)}"
    if isinstance(err, TrainingFault):
        return 1, f"error: {one_line(err, 2000)}"
    full = disk_full(err)  # e.g. config.json or sessions.json on a full device
    if full is not None:
        return 1, f"error: {one_line(full, 2000)}"
    return None


def train(
    cfg: TrainConfig | None = None,
    *,
    resume: str | Path | None = None,
    run_dir: str | Path | None = None,
    frames: int | None = None,
) -> dict[str, Any]:
    """Validate ``cfg``, train, write ``config.json`` / ``summary.json`` / ``timing.json``;
    return the summary. With ``resume=RUN_DIR`` (and no ``cfg``), continue that run from its
    newest checkpoint in its own folder (:func:`~torchrl_sc.lab.training.resume_plan`: a completed run is refused
    unless ``frames``, a larger budget, extends it; a run with no checkpoint yet starts
    over; each said in one line on stderr). ``run_dir``: the new run's folder instead of
    ``{log_dir}/{env}__{algo}__{seed}__{time}`` (``log_dir`` becomes its parent); it must not
    hold a run yet (what ``torchrl-sc sweep`` uses). SIGINT / SIGTERM stop the run at the end of the
    current generation with a checkpoint (a second one stops at once, keeping the previous
    checkpoint); the summary's ``status`` says which (``completed``, ``interrupted``)."""
    if resume is not None and run_dir is not None:
        raise ConfigError("run_dir: give resume=RUN_DIR alone (the run continues in its own folder)")
    if frames is not None and resume is None:
        raise ConfigError("frames: the keyword extends a resumed run; for a new run give frames in the config")
    if resume is not None:
        run_dir = Path(resume).absolute()
        cfg = resume_plan(run_dir, frames).cfg.validate().resolved()
    elif cfg is None:
        raise ValueError("train: give a config or resume=RUN_DIR")
    else:
        cfg, run_dir = make_run_folder(cfg, run_dir)
    summary = train_in_run_dir(run_dir, cfg, resume=resume is not None, frames=frames)
    summary["run_dir"] = str(run_dir)
    summary["python"] = platform.python_version()
    return summary


def _print_summary(summary: dict[str, Any]) -> None:
    def fmt(v: Any) -> str:
        return "n/a" if v is None else f"{v:.1f}"

    share = summary["time_share"]
    print(
        "\n".join(
            [
                f"== {summary['algo']} on {summary['env']}, seed {summary['seed']} ==",
                f"frames           {summary['frames']} (population {summary['pop_frames']}, RL {summary['rl_frames']}; test episodes {summary['test_frames']}, not counted)",
                f"generations      {summary['generations']}   gradient updates {summary['updates']}",
                f"final score      {fmt(summary['final_score'])} (mean of the last {summary['final_score_window']} champion tests)   "
                f"last test {fmt(summary['final_test_return'])}   RL actor {fmt(summary['final_rl_return'])}",
                f"time             {summary['wall_time_s']:.1f} s   {summary['frames_per_s']:.0f} frames/s   "
                + "  ".join(f"{k} {100 * v:.0f}%" for k, v in share.items()),
                f"logs             {summary['run_dir']}  (progress.csv, scalars/, summary.json, timing.json, checkpoints/)",
            ]
        )
    )


def job_overrides(options: list[str]) -> list[str]:
    """The overrides ``train`` runs with: the demo job when no option is given."""
    return list(options) if options else list(DEMO_JOB)


def report_entry(args: list[str]) -> int:
    """``torchrl-sc report SWEEP_DIR [...]``: :func:`torchrl_sc.lab.report.report_command`,
    imported only when asked for (it needs matplotlib and rliable); one line and exit code 2
    when it cannot be imported."""
    try:
        from torchrl_sc.lab.report import report_command
    except ImportError as err:
        print(f"error: report: cannot import torchrl_sc.lab.report ({one_line(err, 300)})", file=sys.stderr)
        return 2
    return int(report_command(args))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_help())
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command == "sweep":
        from torchrl_sc.lab.sweep import sweep_command

        return sweep_command(rest)
    if command == "report":
        return report_entry(rest)
    if command == "eval":
        if any(a in ("-h", "--help") for a in rest):
            print(_help())
            return 0
        return eval_command(rest)
    if command != "train":
        close = difflib.get_close_matches(command, COMMANDS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        print(f"error: unknown command {command!r}{hint}; {USAGE}", file=sys.stderr)
        return 2
    return train_command(rest)


def _train_args(rest: list[str]) -> dict[str, Any]:
    """:func:`train`'s arguments from ``torchrl-sc train``'s options, all checked (a resume
    decided, reading only); nothing is written.

    Raises:
        ConfigError: bad options.
        CheckpointError: a bad resume folder.
    """
    resume = [a.split("=", 1)[1] for a in rest if a.split("=", 1)[0].strip() == "resume"]
    run_dirs = [a.split("=", 1)[1] for a in rest if a.split("=", 1)[0].strip() == "run_dir"]
    if resume:
        others = [a for a in rest if a.split("=", 1)[0].strip() not in ("resume", "frames")]
        budgets = [a for a in rest if a.split("=", 1)[0].strip() == "frames"]
        if others or len(resume) > 1 or len(budgets) > 1:
            raise ConfigError(
                "resume: give resume=RUN_DIR alone (the run continues with its own config.json),"
                " or with frames=N to extend it to N frames"
            )
        frames = parse_overrides(budgets).frames if budgets else None
        resume_plan(Path(resume[0]), frames)
        return {"cfg": None, "resume": resume[0], "run_dir": None, "frames": frames}
    if len(run_dirs) > 1 or (run_dirs and not run_dirs[0].strip()):
        raise ConfigError("run_dir: give one non-empty run_dir=PATH")
    if run_dirs:
        check_run_dir(Path(run_dirs[0]).absolute())
    cfg = parse_overrides([a for a in rest if a.split("=", 1)[0].strip() != "run_dir"]).validate()
    return {"cfg": cfg, "resume": None, "run_dir": run_dirs[0] if run_dirs else None, "frames": None}


def train_command(rest: list[str]) -> int:
    """``torchrl-sc train [key=value ...]``: trains, prints the summary and returns the exit
    code (0; 2 on bad input, 1 on a fault in training, 130 / 143 when a signal stopped it)."""
    if any(a in ("-h", "--help") for a in rest):
        print(_help())
        return 0
    if not rest:
        print("demo job: " + " ".join(DEMO_JOB) + "  (give any option for the paper presets)")
    try:
        summary = train(**_train_args(job_overrides(rest)))
    except Exception as err:
        code_line = error_exit(err)
        if code_line is None:
            raise
        print(code_line[1], file=sys.stderr)
        return code_line[0]
    _print_summary(summary)
    if summary["status"] == "interrupted":
        print(
            f"interrupted ({summary.get('signal', 'a second signal')}) at generation {summary['generations']}; "
            f"resume with: torchrl-sc train resume={summary['run_dir']}",
            file=sys.stderr,
        )
        return EXIT_CODES.get(summary.get("signal", "SIGINT"), 130)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
