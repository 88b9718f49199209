"""``torchrl-sc``: the command-line entry point.

``torchrl-sc train [key=value ...]`` validates every value, creates the run directory
``{log_dir}/{env}__{algo}__{seed}__{time}``, trains with a progress bar and ends with a
summary (also written to ``summary.json``). With no overrides it runs the embedded default:
a short ERL run on Hopper-v5.

``torchrl-sc eval RUN_DIR [episodes=10] [seed=0] [actor=champion|rl|mean] [video=false]
[device=cpu]`` tests a saved actor of a run folder (:mod:`torchrl_sc.evaluate`).

``torchrl-sc sweep ...`` runs a grid of runs (:mod:`torchrl_sc.lab.sweep`); ``torchrl-sc report
SWEEP_DIR`` reports on one (:mod:`torchrl_sc.lab.report`).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.options import EVAL_OPTIONS
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.configs.train import TrainConfig, check_log_dir
from torchrl_sc.faults import TrainingFault, one_line

__all__ = [
    "ResumePlan",
    "error_exit",
    "eval_command",
    "main",
    "report_entry",
    "resume_plan",
    "summarize",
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


def _make_logger(cfg: TrainConfig, run_name: str) -> Any:
    if cfg.logger == "none":
        return None
    if cfg.logger == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=run_name, log_dir=cfg.log_dir)
    if cfg.logger == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=run_name, log_dir=cfg.log_dir)
    from torchrl.record.loggers.wandb import WandbLogger

    return WandbLogger(exp_name=run_name, save_dir=os.path.join(cfg.log_dir, run_name), project="torchrl_sc")


def _run_dir(cfg: TrainConfig) -> tuple[str, Path]:
    """A new run folder name: an existing folder is never reused (a ``-2``, ``-3`` ... suffix)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    env = cfg.env.replace(":", "-").replace("/", "-")  # module:EnvId, namespace/EnvId
    base = f"{env}__{cfg.algo}__{cfg.seed}__{stamp}"
    name, k = base, 1
    while (Path(cfg.log_dir) / name).exists():
        k += 1
        name = f"{base}-{k}"
    return name, Path(cfg.log_dir) / name


# summary.json holds what the run produced: with the same seed and options it is the same,
# file for file, whether or not the run was interrupted and resumed. How long it took (which
# never repeats) goes to timing.json.
TIMING_KEYS = ("wall_time_s", "frames_per_s", "time_s", "time_share", "untimed_s")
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


def summarize(trainer: Any, wall_time: float) -> dict[str, Any]:
    """The summary of a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer`, at the end of
    its run or in the middle of it (what it has done so far; ``wall_time``: seconds the run
    took, all sessions together)."""
    from torchrl_sc.trainers.reporting import run_timings

    spent = run_timings(trainer)
    hist = trainer.test_hook.history
    timings = {k: round(v, 3) for k, v in spent.items()}
    parts = sum(spent.values())
    evolution = trainer.evolution
    return {
        "algo": trainer.config.algo,
        "env": trainer.config.env,
        "seed": trainer.config.seed,
        "frames": int(trainer.collected_frames),
        "pop_frames": trainer.log_hook.total_pop_frames,
        "rl_frames": trainer.log_hook.total_rl_frames,
        "test_frames": int(trainer.test_frames),
        "generations": trainer.generation,
        "updates": trainer.updates_done,
        # the headline: mean of the last champion tests (the authors' Tracker averages 10);
        # the maximum over tests is biased upwards and kept only for reference
        "final_score": trainer.test_hook.final_score,
        "final_score_window": min(trainer.test_hook.final_window, len(trainer.test_hook.champion_tests)),
        "champion_tests": len(trainer.test_hook.champion_tests),
        "max_test_return": trainer.test_hook.max_champion_return,
        "final_test_return": trainer.test_hook.champion_tests[-1] if trainer.test_hook.champion_tests else None,
        "final_rl_return": hist[-1].get("eval/rl_return") if hist else None,
        "final_mu_return": hist[-1].get("eval/mu_return") if hist else None,
        "rl_selection": dict(evolution.rl_roles)
        if evolution is not None
        else dict.fromkeys(("elite", "selected", "discarded"), 0),
        "wall_time_s": round(wall_time, 2),
        "frames_per_s": round(trainer.collected_frames / max(wall_time, 1e-9), 1),
        "time_s": timings,
        "time_share": {k: round(v / max(wall_time, 1e-9), 3) for k, v in spent.items()},
        "untimed_s": round(wall_time - parts, 3),
    }


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_summary(run_dir: Path, summary: dict[str, Any]) -> None:
    """``summary.json`` (results and ``status``) and ``timing.json`` (wall-clock figures)."""
    result = {k: v for k, v in summary.items() if k not in TIMING_KEYS and k != "run_dir"}
    timing = {k: summary[k] for k in TIMING_KEYS if k in summary}
    _atomic_write(run_dir / "summary.json", json.dumps(result, indent=2))
    _atomic_write(run_dir / "timing.json", json.dumps(timing, indent=2))


@dataclasses.dataclass(frozen=True)
class ResumePlan:
    """What ``train resume=RUN_DIR`` does with a run folder (:func:`resume_plan`).

    Attributes:
        cfg: the config to train with (the folder's ``config.json``, ``frames`` raised
            when extending).
        action: ``"resume"`` (from the newest checkpoint), ``"extend"`` (the same, to a
            larger ``frames``), ``"finish"`` (the newest checkpoint already reached the
            budget: write the summary, train no more), or ``"restart"`` (no checkpoint yet
            and no results: start the run over from its ``config.json``).
        note: the one line said about it (``None`` for a plain resume).
    """

    cfg: TrainConfig
    action: str
    note: str | None = None


def _checkpoint_frames(path: Path) -> int:
    """The frames a checkpoint was taken at (its manifest; else its folder name)."""
    from torchrl.checkpoint import Checkpoint

    try:
        return int(Checkpoint.manifest(path)["metadata"]["frames"])
    except Exception:
        return int(path.name.rsplit("-", 1)[-1])


def resume_plan(run_dir: str | Path, frames: int | None = None) -> ResumePlan:
    """Decide what ``train resume=RUN_DIR [frames=N]`` does, reading only (nothing is
    written, whatever the answer).

    A run whose newest checkpoint reached its ``frames`` is finished: with a
    ``summary.json`` saying ``completed`` it is never changed (a one-line error) unless a
    larger ``frames`` is given to extend it; without one (stopped between the final
    checkpoint and the summary) its summary is written and it trains no more. A folder
    with a ``config.json``, no checkpoint yet and no ``summary.json`` (killed before its
    first checkpoint) starts over.

    Args:
        run_dir: the run folder.
        frames: a new, larger budget (``frames=`` given with ``resume=``), or ``None``.

    Raises:
        CheckpointError: not a run folder, ``config.json`` unreadable, a damaged newest
            checkpoint, a completed run and no larger ``frames``; one line.
        ConfigError: ``frames`` is not above the run's budget, or another process trains
            in the folder.

    Examples:
        >>> import tempfile
        >>> try:
        ...     resume_plan(tempfile.mkdtemp())
        ... except ValueError as err:
        ...     "has no checkpoint" in str(err)
        True
    """
    from torchrl_sc.checkpoint import CheckpointError, latest_checkpoint
    from torchrl_sc.lab.runfolder import has_checkpoint, refuse_if_held

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"resume: {run_dir} is not a folder")
    refuse_if_held(run_dir, "resume")  # what it holds is another process's to change
    checkpointed = has_checkpoint(run_dir)
    if not checkpointed and ((run_dir / "summary.json").exists() or not (run_dir / "config.json").exists()):
        latest_checkpoint(run_dir)  # the one-line "no checkpoint" error
    cfg = _resume_config(run_dir, frames)
    if not checkpointed:
        return ResumePlan(
            cfg,
            "restart",
            f"resume: {run_dir} has no checkpoint yet (stopped before its first) and no results; starting it over from its config.json",
        )
    return _checkpointed_plan(run_dir, cfg, frames)


def _resume_config(run_dir: Path, frames: int | None) -> TrainConfig:
    """The run's ``config.json``, ``frames`` raised to a larger budget when given."""
    from torchrl_sc.checkpoint import CheckpointError

    if not (run_dir / "config.json").exists():
        raise CheckpointError(f"resume: {run_dir} has no config.json (not a run folder)")
    try:
        cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
    except (OSError, ValueError, TypeError) as err:
        raise CheckpointError(f"resume: {run_dir}/config.json cannot be read ({one_line(err, 300)})") from None
    if frames is not None:
        if isinstance(frames, bool) or not isinstance(frames, int) or frames <= cfg.frames:
            raise ConfigError(
                f"frames: with resume= it extends the run, so it must be an integer > the run's frames={cfg.frames}, got {frames!r}"
            )
        cfg = dataclasses.replace(cfg, frames=frames).validate()
    return cfg


def _checkpointed_plan(run_dir: Path, cfg: TrainConfig, frames: int | None) -> ResumePlan:
    """:func:`resume_plan` of a run folder with a checkpoint: extend, resume or finish it, or
    refuse a completed run."""
    from torchrl_sc.checkpoint import CheckpointError, latest_checkpoint
    from torchrl_sc.lab.runfolder import summary_status

    reached = _checkpoint_frames(latest_checkpoint(run_dir))
    old_frames = int(json.loads((run_dir / "config.json").read_text()).get("frames", cfg.frames))
    if frames is not None:
        return ResumePlan(
            cfg,
            "extend",
            f"resume: extending {run_dir} from frames={old_frames} to frames={frames} (it is at {reached})",
        )
    if reached < cfg.frames:
        return ResumePlan(cfg, "resume")
    if summary_status(run_dir) == "completed":
        raise CheckpointError(
            f"resume: {run_dir} is a completed run ({reached} frames of frames={cfg.frames}) and is never changed; "
            f"to train it further give a larger budget: torchrl-sc train resume={run_dir} frames=N (N > {cfg.frames})"
        )
    return ResumePlan(
        cfg,
        "finish",
        f"resume: {run_dir} reached its frames={cfg.frames} at its last checkpoint; writing its summary, no more training",
    )


def _check_run_dir(run_dir: Path) -> None:
    """``run_dir=`` names the folder of a new run: absent, or a folder that holds no run
    yet (no ``config.json``, no checkpoint; a sweep keeps the run's ``train.log`` there)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"run_dir: must be a folder (or a path creatable in one), got {str(run_dir)!r}: it is a file")
    if (run_dir / "config.json").exists() or (run_dir / "checkpoints").exists():
        raise ConfigError(
            f"run_dir: {str(run_dir)!r} already holds a run; continue it with resume={run_dir} (a run folder is never reused)"
        )
    check_log_dir(str(run_dir))


def train(
    cfg: TrainConfig | None = None,
    *,
    resume: str | Path | None = None,
    run_dir: str | Path | None = None,
    frames: int | None = None,
) -> dict[str, Any]:
    """Validate ``cfg``, train, write ``config.json`` / ``summary.json`` / ``timing.json``;
    return the summary. With ``resume=RUN_DIR`` (and no ``cfg``), continue that run from its
    newest checkpoint in its own folder (:func:`resume_plan`: a completed run is refused
    unless ``frames``, a larger budget, extends it; a run with no checkpoint yet starts
    over; each said in one line on stderr). ``run_dir``: the new run's folder instead of
    ``{log_dir}/{env}__{algo}__{seed}__{time}`` (``log_dir`` becomes its parent); it must not
    hold a run yet (what ``torchrl-sc sweep`` uses). SIGINT / SIGTERM stop the run at the end of the
    current generation with a checkpoint (a second one stops at once, keeping the previous
    checkpoint); the summary's ``status`` says which (``completed``, ``interrupted``)."""
    from torchrl_sc.lab.runfolder import hold_run_lock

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
        cfg, run_dir = _new_run_folder(cfg, run_dir)
    with hold_run_lock(run_dir, "resume" if resume is not None else "run_dir"):
        if resume is None:
            _check_run_dir(run_dir)  # again, now locked: a process may have started a run here meanwhile
            (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
            resumed = False
        else:
            cfg, resumed = _resume_locked(run_dir, frames)
        summary = _train_in(run_dir, cfg, resumed=resumed)
    summary["run_dir"] = str(run_dir)
    summary["python"] = platform.python_version()
    return summary


def _new_run_folder(cfg: TrainConfig, run_dir: str | Path | None) -> tuple[TrainConfig, Path]:
    """The resolved config and the created folder of a new run (``run_dir``, or a new
    ``{log_dir}/{env}__{algo}__{seed}__{time}``)."""
    if run_dir is not None:
        run_dir = Path(run_dir).absolute()
        _check_run_dir(run_dir)
        cfg = dataclasses.replace(cfg, log_dir=str(run_dir.parent))
    cfg = cfg.validate().resolved()
    if run_dir is None:
        _, run_dir = _run_dir(cfg)
    run_dir = Path(run_dir).absolute()  # the checkpointer's paths are absolute: a relative log_dir must match them
    try:  # never over a run: _run_dir picks a new name, _check_run_dir refused a used folder
        run_dir.mkdir(parents=True, exist_ok=run_dir.is_dir())
    except OSError as err:
        raise ConfigError(f"log_dir: cannot create the run folder {str(run_dir)!r}: {err.strerror or err}") from None
    return cfg, run_dir


def _resume_locked(run_dir: Path, frames: int | None) -> tuple[TrainConfig, bool]:
    """:func:`train`'s resume, in the locked folder: decide again (on what the last writer
    left), say it, clear or rewrite what it says; ``(config, whether to restore the newest
    checkpoint)``."""
    from torchrl_sc.lab.runfolder import clear_run_outputs

    plan = resume_plan(run_dir, frames)
    cfg = plan.cfg.validate().resolved()
    if plan.note is not None:
        print(plan.note, file=sys.stderr)
    if plan.action == "restart":
        clear_run_outputs(run_dir)
    if plan.action in ("restart", "extend") and frames is not None:
        _atomic_write(run_dir / "config.json", json.dumps(plan.cfg.to_dict(), indent=2))
    return cfg, plan.action != "restart"


def _train_in(run_dir: Path, cfg: TrainConfig, *, resumed: bool) -> dict[str, Any]:
    """:func:`train`'s work in its locked run folder: build (and restore), train, summarise."""
    from torchrl_sc.checkpoint import latest_checkpoint
    from torchrl_sc.files import disk_full
    from torchrl_sc.lab.provenance import record_session
    from torchrl_sc.logs import ResumableCSVLogger
    from torchrl_sc.trainers.build import make_trainer

    run_name = run_dir.name
    if cfg.logger == "csv":
        logger: Any = ResumableCSVLogger(exp_name=run_name, log_dir=str(run_dir.parent))
    else:
        logger = _make_logger(cfg, run_name)
    trainer = make_trainer(cfg, logger=logger, run_dir=run_dir)
    if resumed:
        trainer.load_from_file(latest_checkpoint(run_dir))
    session = record_session(run_dir, frames=int(trainer.collected_frames))  # the code behind this stretch
    status, signal_name, error = "completed", None, None
    with trainer.stop_on_signal() as stop:
        try:
            if (
                trainer.collected_frames < trainer.total_frames
            ):  # else finished: TorchRL's loop would run one more generation
                trainer.train()
        except KeyboardInterrupt:  # a second signal: stopped at once, the last checkpoint stays
            status = "interrupted"
        except TrainingFault as err:  # an env failed / the RL agent diverged / no space: keep what was done
            status, error = err.status, one_line(err, 2000)
            fault = err
        except OSError as err:  # a log or model file on a full device: one line, a failed run
            full = disk_full(err, run_dir)
            if full is None:
                raise
            status, error, fault = full.status, one_line(full, 2000), full
        if stop.requested:
            status, signal_name = "interrupted", stop.signal_name
    summary = {"status": status, **({"error": error} if error else {})}
    summary |= summarize(trainer, trainer.log_hook.elapsed())
    summary["commit"] = session["commit"]  # this session's; sessions.json has every session's
    if signal_name is not None:
        summary["signal"] = signal_name
    if trainer.checkpointer is not None and trainer.checkpointer.last_path is not None:
        summary["checkpoint"] = str(trainer.checkpointer.last_path.relative_to(run_dir))
    try:
        write_summary(run_dir, summary)  # the checkpoint is the last good one: no new one after a fault
    except OSError as err:  # where it can be written: not on a full device
        full = disk_full(err, run_dir / "summary.json")
        if full is None:
            raise
        if error is None:
            raise full from None
    if error is not None:
        raise fault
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
        _check_run_dir(Path(run_dirs[0]).absolute())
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
