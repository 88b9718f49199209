"""One training run's folder and life: where it goes, what ``train resume=`` does with it,
what it writes at the end.

:func:`new_run_dir` names a new ``{log_dir}/{env}__{algo}__{seed}__{time}`` (never an
existing folder), :func:`check_run_dir` checks a ``run_dir=`` given instead and
:func:`make_run_folder` creates it; :func:`resume_plan` decides what a resume does with a
folder (:class:`ResumePlan`, reading only); :func:`train_in_run_dir` trains in the folder,
holding its lock (:func:`torchrl_sc.lab.runfolder.hold_run_lock`), and writes
``summary.json`` / ``timing.json`` (:func:`summarize`, :func:`write_summary`).
:func:`torchrl_sc.cli.train` (``torchrl-sc train``) puts them together.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.train import TrainConfig, check_log_dir
from torchrl_sc.faults import TrainingFault, one_line
from torchrl_sc.files import atomic_write
from torchrl_sc.lab.runfolder import clear_run_outputs, has_checkpoint, hold_run_lock, refuse_if_held, summary_status

__all__ = [
    "TIMING_KEYS",
    "ResumePlan",
    "check_run_dir",
    "make_run_folder",
    "new_run_dir",
    "resume_plan",
    "summarize",
    "train_in_run_dir",
    "write_summary",
]

# summary.json holds what the run produced: with the same seed and options it is the same,
# file for file, whether or not the run was interrupted and resumed. How long it took (which
# never repeats) goes to timing.json.
TIMING_KEYS = ("wall_time_s", "frames_per_s", "time_s", "time_share", "untimed_s")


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


def _text(text: str) -> Any:
    """An :func:`~torchrl_sc.files.atomic_write` writer of ``text``."""
    return lambda f: f.write(text.encode())


def write_summary(run_dir: Path, summary: dict[str, Any]) -> None:
    """``summary.json`` (results and ``status``) and ``timing.json`` (wall-clock figures)."""
    result = {k: v for k, v in summary.items() if k not in TIMING_KEYS and k != "run_dir"}
    timing = {k: summary[k] for k in TIMING_KEYS if k in summary}
    atomic_write(run_dir / "summary.json", _text(json.dumps(result, indent=2)))
    atomic_write(run_dir / "timing.json", _text(json.dumps(timing, indent=2)))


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


def new_run_dir(cfg: TrainConfig) -> tuple[str, Path]:
    """A new run folder name: an existing folder is never reused (a ``-2``, ``-3`` ... suffix)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    env = cfg.env.replace(":", "-").replace("/", "-")  # module:EnvId, namespace/EnvId
    base = f"{env}__{cfg.algo}__{cfg.seed}__{stamp}"
    name, k = base, 1
    while (Path(cfg.log_dir) / name).exists():
        k += 1
        name = f"{base}-{k}"
    return name, Path(cfg.log_dir) / name


def check_run_dir(run_dir: Path) -> None:
    """``run_dir=`` names the folder of a new run: absent, or a folder that holds no run
    yet (no ``config.json``, no checkpoint; a sweep keeps the run's ``train.log`` there)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"run_dir: must be a folder (or a path creatable in one), got {str(run_dir)!r}: it is a file")
    if (run_dir / "config.json").exists() or (run_dir / "checkpoints").exists():
        raise ConfigError(
            f"run_dir: {str(run_dir)!r} already holds a run; continue it with resume={run_dir} (a run folder is never reused)"
        )
    check_log_dir(str(run_dir))


def make_run_folder(cfg: TrainConfig, run_dir: str | Path | None) -> tuple[TrainConfig, Path]:
    """The resolved config and the created folder of a new run (``run_dir``, or a new
    ``{log_dir}/{env}__{algo}__{seed}__{time}``)."""
    if run_dir is not None:
        run_dir = Path(run_dir).absolute()
        check_run_dir(run_dir)
        cfg = dataclasses.replace(cfg, log_dir=str(run_dir.parent))
    cfg = cfg.validate().resolved()
    if run_dir is None:
        _, run_dir = new_run_dir(cfg)
    run_dir = Path(run_dir).absolute()  # the checkpointer's paths are absolute: a relative log_dir must match them
    try:  # never over a run: new_run_dir picks a new name, check_run_dir refused a used folder
        run_dir.mkdir(parents=True, exist_ok=run_dir.is_dir())
    except OSError as err:
        raise ConfigError(f"log_dir: cannot create the run folder {str(run_dir)!r}: {err.strerror or err}") from None
    return cfg, run_dir


def train_in_run_dir(run_dir: Path, cfg: TrainConfig, *, resume: bool, frames: int | None = None) -> dict[str, Any]:
    """Train in ``run_dir``, holding its lock, and write its summary; return the summary.

    A new run (``resume=False``; ``cfg`` resolved, the folder made by :func:`make_run_folder`)
    has its folder checked again, now locked, and its ``config.json`` written; a resumed one
    has its :func:`resume_plan` decided again on what the last writer left, said in one line
    on stderr, and carried out (``frames``: the larger budget that extends it, or ``None``).
    """
    with hold_run_lock(run_dir, "resume" if resume else "run_dir"):
        if not resume:
            check_run_dir(run_dir)  # again, now locked: a process may have started a run here meanwhile
            (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
            resumed = False
        else:
            cfg, resumed = _resume_locked(run_dir, frames)
        return _train_in(run_dir, cfg, resumed=resumed)


def _resume_locked(run_dir: Path, frames: int | None) -> tuple[TrainConfig, bool]:
    """:func:`train_in_run_dir`'s resume, in the locked folder: decide again (on what the last writer
    left), say it, clear or rewrite what it says; ``(config, whether to restore the newest
    checkpoint)``."""
    plan = resume_plan(run_dir, frames)
    cfg = plan.cfg.validate().resolved()
    if plan.note is not None:
        print(plan.note, file=sys.stderr)
    if plan.action == "restart":
        clear_run_outputs(run_dir)
    if plan.action in ("restart", "extend") and frames is not None:
        atomic_write(run_dir / "config.json", _text(json.dumps(plan.cfg.to_dict(), indent=2)))
    return cfg, plan.action != "restart"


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


def _train_in(run_dir: Path, cfg: TrainConfig, *, resumed: bool) -> dict[str, Any]:
    """:func:`train_in_run_dir`'s work in its locked run folder: build (and restore), train, summarise."""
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
