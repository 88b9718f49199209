"""The trainer side of :mod:`torchrl_sc.checkpoint`: what a library trainer's checkpoint
holds (:func:`trainer_checkpoint`) and the hook that writes it at generation boundaries
(:class:`CheckpointHook`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from torchrl.checkpoint import Checkpoint, CheckpointRotation, GlobalRNGState, StateDictCheckpointAdapter
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.checkpoint import (
    CheckpointError,
    CheckpointSchedule,
    CompactReplayBuffer,
    DurableCheckpoint,
)

__all__ = ["CheckpointHook", "trainer_checkpoint"]


class _TrainerCounters:
    """The trainer's own counters (frames, updates, test frames, optimiser steps)."""

    def __init__(self, trainer: Trainer) -> None:
        self.trainer = trainer

    def state_dict(self) -> dict[str, Any]:
        t = self.trainer
        return {
            "collected_frames": int(t.collected_frames),
            "updates_done": int(getattr(t, "updates_done", 0)),
            "test_frames": int(getattr(t, "test_frames", 0)),
            "optim_count": int(getattr(t, "_optim_count", 0)),
        }

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        t = self.trainer
        t.collected_frames = int(state_dict["collected_frames"])
        if hasattr(t, "updates_done"):
            t.updates_done = int(state_dict["updates_done"])
            t.test_frames = int(state_dict["test_frames"])
        t._optim_count = int(state_dict["optim_count"])


class _GenerationStateView:
    """The shared :class:`GenerationState`, whose champion a fresh trainer rebuilds from
    its population's architecture."""

    def __init__(self, state: Any, population: Any) -> None:
        self.state, self.population = state, population

    def state_dict(self) -> dict[str, Any]:
        return self.state.state_dict()

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.state.load_state_dict(dict(state_dict), population=self.population)


def trainer_checkpoint(trainer: Trainer) -> DurableCheckpoint:
    """A :class:`DurableCheckpoint` of everything a library trainer needs to resume.

    Each component is one consolidated TensorDict file plus its JSON schema (TorchRL's
    default writes a file per tensor: ~250 files for a small ERL run, and as many fsyncs)."""
    ckpt = DurableCheckpoint()
    ckpt.register_adapter(object, StateDictCheckpointAdapter("consolidated"))
    ckpt.register("trainer", _TrainerCounters(trainer))
    agent = getattr(trainer, "agent", None)
    if agent is not None:
        ckpt.register("agent", agent)
    rb = getattr(trainer, "replay_buffer", None)
    if rb is not None:
        ckpt.register("replay_buffer", CompactReplayBuffer(rb))
    ckpt.register("collector", trainer.collector)
    state = getattr(trainer, "state", None)
    if state is not None:
        ckpt.register("generation_state", _GenerationStateView(state, getattr(trainer, "population", None)))
    logger = getattr(trainer, "logger", None)
    if logger is not None and callable(getattr(logger, "state_dict", None)):
        ckpt.register("logger", logger)
    for name, module in trainer._modules.items():  # what the hooks registered (TorchRL's table)
        if name == "replay_buffer" or not callable(getattr(module, "state_dict", None)):
            continue
        ckpt.register(f"module.{name}", module)
    ckpt.register("rng", GlobalRNGState())
    return ckpt


class CheckpointHook(TrainerHookBase):
    """``post_steps_log`` (registered last): checkpoint the run at generation boundaries.

    Writes ``RUN_DIR/checkpoints/checkpoint-<frames>`` when ``schedule`` says so; the
    trainer writes the final one itself (:meth:`HybridTrainer.train`). Keeps the newest
    ``keep_last``.

    Args:
        directory: the checkpoint folder (``RUN_DIR/checkpoints``).

    Keyword Args:
        every: a :class:`CheckpointSchedule` string (default ``"10min"``).
        keep_last: checkpoints kept (>= 1; the previous one stays until the new one is
            complete, whatever this is).
        after_save: called with the trainer after each checkpoint (the builder passes
            :func:`~torchrl_sc.trainers.export.export_models`, so the model files always
            match the newest checkpoint).

    Examples:
        >>> import tempfile
        >>> from torchrl_sc import make_erl_trainer
        >>> from torchrl_sc.checkpoint import latest_checkpoint
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False,
        ...                                run_dir=tmp, checkpoint_every="1gen")
        ...     trainer.train()
        ...     latest_checkpoint(tmp).name.startswith("checkpoint-")
        True
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        every: str = "10min",
        keep_last: int = 2,
        after_save: Callable[[Trainer], Any] | None = None,
    ) -> None:
        if not isinstance(keep_last, int) or isinstance(keep_last, bool) or keep_last < 1:
            raise ValueError(f"keep_last: must be an integer >= 1, got {keep_last!r}")
        self.directory = Path(directory)
        self.schedule = CheckpointSchedule(every)
        self.rotation = CheckpointRotation(self.directory, keep_last=keep_last)
        self.trainer: Any = None
        self.checkpoint: DurableCheckpoint | None = None
        self.last_path: Path | None = None
        self.last_step: int | None = None
        self.after_save = after_save
        self.write_time = 0.0
        self.writes = 0

    def save(self) -> Path:
        """Write a checkpoint of the trainer now (at a generation boundary)."""
        trainer = self.trainer
        if trainer is None:
            raise RuntimeError("CheckpointHook.save: register the hook on a trainer first")
        step = int(trainer.collected_frames)
        if self.last_step == step and self.last_path is not None and self.last_path.exists():
            return self.last_path  # nothing changed since
        t0 = time.perf_counter()
        if self.checkpoint is None:
            self.checkpoint = trainer_checkpoint(trainer)
        self._remove_stale_writes()
        generation = int(getattr(getattr(trainer, "state", None), "generation", 0))
        path = self.rotation.save(self.checkpoint, step=step, metadata={"frames": step, "generation": generation})
        if self.after_save is not None:
            self.after_save(trainer)
        self.write_time += time.perf_counter() - t0
        self.writes += 1
        self.last_path, self.last_step = path, step
        self.schedule.saved(generation)
        return path

    def _remove_stale_writes(self) -> None:
        """Staging folders a killed writer left behind (never a complete checkpoint)."""
        if self.directory.is_dir():
            for entry in self.directory.iterdir():
                if entry.name.startswith(".") and (".durable-" in entry.name or ".stage-" in entry.name):
                    Checkpoint._remove_path(entry)

    def load(self, path: str | Path) -> None:
        """Restore the trainer from the checkpoint at ``path`` (RNGs last)."""
        trainer = self.trainer
        if self.checkpoint is None:
            self.checkpoint = trainer_checkpoint(trainer)
        names = set(self.checkpoint.components) - {"rng"}
        try:
            manifest = Checkpoint.manifest(path)
            missing = names - set(manifest["components"])
            if missing:
                raise CheckpointError(
                    f"resume: {path} lacks {', '.join(sorted(missing))} (another algorithm or options?)"
                )
            self.checkpoint.load(path, components=names, map_location="cpu")
            self.checkpoint.load(path, components={"rng"})
        except CheckpointError:
            raise
        except Exception as err:  # a truncated or corrupted checkpoint
            first = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise CheckpointError(f"resume: {path} cannot be loaded ({first})") from err
        self.last_path, self.last_step = Path(path), int(trainer.collected_frames)
        self.schedule.saved(int(getattr(getattr(trainer, "state", None), "generation", 0)))

    def __call__(self, batch: Any) -> None:
        trainer = self.trainer
        if trainer.collected_frames >= trainer.total_frames:
            return  # the run ends here: the trainer writes the final checkpoint
        generation = int(getattr(getattr(trainer, "state", None), "generation", 0))
        if self.schedule.due(generation=generation):
            self.save()

    def register(self, trainer: Trainer, name: str = "checkpoint") -> None:
        self.trainer = trainer
        if hasattr(trainer, "checkpointer"):  # HybridTrainer declares it
            trainer.checkpointer = self
        trainer.register_op("post_steps_log", self)
