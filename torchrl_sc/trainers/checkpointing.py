"""The trainer side of :mod:`torchrl_sc.checkpoint`: what a library trainer's checkpoint
holds (:func:`trainer_checkpoint`) and the hook that writes it at generation boundaries
(:class:`CheckpointHook`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.checkpoint import Checkpoint, CheckpointRotation, GlobalRNGState, StateDictCheckpointAdapter
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.checkpoint import (
    CheckpointError,
    CheckpointSchedule,
    CompactReplayBuffer,
    DurableCheckpoint,
)

__all__ = ["CheckpointHook", "compact_state", "trainer_checkpoint", "trainer_components"]


class _TrainerCounters:
    """The trainer's own counters: frames and TorchRL's optimiser steps, and on a
    :class:`~torchrl_sc.trainers.hybrid.HybridTrainer` its updates and their seconds."""

    def __init__(self, trainer: Trainer) -> None:
        self.trainer = trainer

    def state_dict(self) -> dict[str, Any]:
        t = self.trainer
        out: dict[str, Any] = {
            "collected_frames": int(t.collected_frames),
            "optim_count": int(getattr(t, "_optim_count", 0)),
        }
        if isinstance(getattr(t, "updates_done", None), int):
            out["updates_done"] = int(t.updates_done)
            out["timings"] = dict(t.timings)
        return out

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        t = self.trainer
        t.collected_frames = int(state_dict["collected_frames"])
        t._optim_count = int(state_dict["optim_count"])
        if "updates_done" in state_dict:
            t.updates_done = int(state_dict["updates_done"])
            t.timings.clear()
            t.timings.update(state_dict["timings"])


class _WithoutAgent:
    """A hook whose state embeds the RL agent's (CEM-RL's critic stepper holds
    ``{"agent": agent.state_dict(), ...}``), checkpointed without it: the agent is its own
    component, stored once. Loading puts the agent's current state back in its place, so
    the hook's own ``load_state_dict`` runs unchanged (a checkpoint written before this
    view still holds the agent there and loads as it is)."""

    def __init__(self, module: Any, agent: Any, keys: tuple[str, ...]) -> None:
        self.module, self.agent, self.keys = module, agent, keys

    def state_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.module.state_dict().items() if k not in self.keys}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        state = dict(state_dict)
        for key in self.keys:
            state.setdefault(key, self.agent.state_dict())
        self.module.load_state_dict(state)


def _agent_keys(module: Any, agent: Any) -> tuple[str, ...]:
    """The keys of ``module``'s state that are the state of its attribute of the same name,
    ``agent`` itself (the agent's state, stored again)."""
    if agent is None:
        return ()
    keys = tuple(k for k, v in vars(module).items() if v is agent)
    return tuple(k for k in keys if k in module.state_dict()) if keys else ()


def trainer_components(trainer: Trainer) -> dict[str, Any]:
    """What a library trainer's checkpoint (and :meth:`HybridTrainer.state_dict`) holds, by
    component name, in load order (``rng`` last): each object has ``state_dict`` /
    ``load_state_dict``. Every piece of state is in exactly one component: the RL agent's
    optimisers are in ``agent`` only, not again under the stepper TorchRL registers as the
    trainer's ``optimization_stepper`` module (nor, for CEM-RL, inside its critic stepper).

    Args:
        trainer: a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer` (or a TorchRL trainer
            the library's hooks were registered on).

    Examples:
        >>> from torchrl_sc import make_erl_trainer
        >>> names = list(trainer_components(make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3)))
        >>> names[:5], names[-1], "module.optimization_stepper" in names
        (['trainer', 'agent', 'replay_buffer', 'collector', 'module.ranking'], 'rng', False)
    """
    out: dict[str, Any] = {"trainer": _TrainerCounters(trainer)}
    agent = getattr(trainer, "agent", None)
    if agent is not None:
        out["agent"] = agent
    rb = getattr(trainer, "replay_buffer", None)
    if rb is not None:
        out["replay_buffer"] = CompactReplayBuffer(rb)
    out["collector"] = trainer.collector
    logger = getattr(trainer, "logger", None)
    if logger is not None and callable(getattr(logger, "state_dict", None)):
        out["logger"] = logger
    stepper = getattr(agent, "stepper", None)
    for name, module in trainer._modules.items():  # what the hooks registered (TorchRL's table)
        if (
            name == "replay_buffer"
            or isinstance(module, CheckpointHook)
            or not callable(getattr(module, "state_dict", None))
        ):
            continue
        if stepper is not None and module is stepper:
            continue  # the agent's own stepper: its optimisers are in the agent's state
        keys = _agent_keys(module, agent)
        out[f"module.{name}"] = _WithoutAgent(module, agent, keys) if keys else module
    rng = getattr(trainer, "rng", None)  # the library's trainers' own streams, else the global RNG
    out["rng"] = rng if rng is not None else GlobalRNGState()
    return out


def compact_state(value: Any) -> Any:
    """``value`` (a state dict: nested dicts, lists, tensors, TensorDicts) with every
    tensor that is a view into a larger storage cloned, so that :func:`torch.save` writes
    only its own elements (it writes a view's whole storage: the replay buffer's filled
    rows are views of its full-capacity storage) and the result keeps nothing else alive.
    Other values are returned as they are.

    Args:
        value: the state to compact.

    Examples:
        >>> import torch
        >>> big = torch.zeros(1000)
        >>> state = compact_state({"rows": big[:3], "whole": big})
        >>> state["rows"].untyped_storage().nbytes(), state["whole"] is big
        (12, True)
    """
    if isinstance(value, torch.Tensor):
        own = value.numel() * value.element_size()
        return value.clone() if value.untyped_storage().nbytes() > own else value
    if isinstance(value, TensorDictBase):
        return value.apply(compact_state)
    if isinstance(value, dict):  # dict, OrderedDict
        return type(value)((k, compact_state(v)) for k, v in value.items())
    if isinstance(value, Mapping):
        return {k: compact_state(v) for k, v in value.items()}
    if isinstance(value, list):
        return [compact_state(v) for v in value]
    if isinstance(value, tuple):
        return tuple(compact_state(v) for v in value)
    return value


def trainer_checkpoint(trainer: Trainer) -> DurableCheckpoint:
    """A :class:`DurableCheckpoint` of everything a library trainer needs to resume
    (:func:`trainer_components`).

    Each component is one consolidated TensorDict file plus its JSON schema (TorchRL's
    default writes a file per tensor: ~250 files for a small ERL run, and as many fsyncs)."""
    ckpt = DurableCheckpoint()
    ckpt.register_adapter(object, StateDictCheckpointAdapter("consolidated"))
    for name, component in trainer_components(trainer).items():
        ckpt.register(name, component)
    return ckpt


class CheckpointHook(TrainerHookBase):
    """``post_steps_log`` (registered last): checkpoint the run at generation boundaries.

    Writes ``RUN_DIR/checkpoints/checkpoint-<frames>`` when ``schedule`` says so, and
    (unless it is ``"off"``) after a run's first generation, so that a run that fails
    before its first period (10 minutes by default) can still be resumed; the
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
        generation = int(getattr(trainer, "generation", 0))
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
        self.schedule.saved(int(getattr(trainer, "generation", 0)))

    def __call__(self, batch: Any) -> None:
        trainer = self.trainer
        if trainer.collected_frames >= trainer.total_frames:
            return  # the run ends here: the trainer writes the final checkpoint
        generation = int(getattr(trainer, "generation", 0))
        first = self.last_path is None and not self.schedule.off  # a run's first generation: something to resume
        if first or self.schedule.due(generation=generation):
            self.save()

    def register(self, trainer: Trainer, name: str = "checkpoint") -> None:
        self.trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)  # found there (HybridTrainer.checkpointer); not saved itself
