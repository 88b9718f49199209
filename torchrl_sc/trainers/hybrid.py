"""Hybrid evolutionary-RL trainers on TorchRL's :class:`~torchrl.trainers.Trainer`.

One trainer iteration is one *generation*. TorchRL's loop is::

    for batch in collector:            # GenerationClock: an empty batch per generation
        batch_process hooks            # RankHook: TensorDictSequential(control?, EpisodeFitness)
                                       #   ranks the population, appends its episodes;
                                       # ExplorationHook: the RL actor's episode;
                                       # replay-buffer extend; evolution step (GA / CEM)
        pre_steps_log hooks
        optim_steps(batch)             # one gradient update per frame of this generation
        post_steps hooks               # sync the RL actor into the population
        post_steps_log hooks           # champion / RL actor test episodes, learning curve

The generation's behaviour is assembled from :class:`~torchrl.trainers.TrainerHookBase`
hooks (:mod:`~torchrl_sc.trainers.ranking`, :mod:`~torchrl_sc.trainers.hooks`,
:mod:`~torchrl_sc.trainers.reporting`, the family hooks), each found through the
trainer's registered modules; an SC control joins the ranking
(``control.register(trainer)``). The only change to TorchRL's ``Trainer``
(:class:`HybridTrainer`) is that the number of gradient updates follows the frames
collected in each generation (ERL's ``frac_frames_train = 1``) instead of a fixed
``optim_steps_per_batch``. The same hooks also turn a user's plain TorchRL ``Trainer``
into a hybrid (``docs/sc.md``).

ERL ranks, evolves, then runs the RL actor's exploration episode; here the exploration
episode is collected together with the population's episodes, *before* the GA step. Neither
depends on the other's result, so the order does not change the algorithm.
"""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.trainers import ReplayBufferTrainer, Trainer

from torchrl_sc.checkpoint import CompactReplayBuffer
from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.devices import TorchRNG
from torchrl_sc.modules import registered_module
from torchrl_sc.population import Population
from torchrl_sc.trainers.checkpointing import CheckpointHook
from torchrl_sc.trainers.collector import GenerationClock

__all__ = ["HybridTrainer", "PrefetchReplayBufferTrainer"]


class HybridTrainer(Trainer):
    """TorchRL's :class:`~torchrl.trainers.Trainer` with per-generation update counts.

    ERL performs as many gradient updates as frames were collected in the generation
    (population evaluation plus the RL episode), once the replay buffer holds more than
    ``learning_starts`` transitions. That count changes every generation, which TorchRL's
    fixed ``optim_steps_per_batch`` cannot express; this subclass overrides only
    :meth:`optim_steps` to pass it. Everything else is TorchRL's loop and hooks.

    Args:
        collector: the :class:`~torchrl_sc.trainers.collector.GenerationClock`.
        total_frames: training-frame budget (the run stops after the generation that
            reaches it).

    Keyword Args:
        loss_module, optimization_stepper, replay_buffer: the RL part (``None`` for EA alone).
        population: the evolved :class:`~torchrl_sc.population.Population` (``None`` for RL
            alone).
        agent: the RL agent (:class:`~torchrl_sc.agents.ddpg.DDPGAgent` /
            :class:`~torchrl_sc.agents.td3.TD3Agent`; ``None`` for EA alone). Controls
            registered on this trainer read its critic and actor here.
        config: the :class:`~torchrl_sc.configs.train.TrainConfig` it was built from, if any.
        run_dir: the run's folder, if any.
        updates_per_frame: gradient updates per collected frame (ERL: 1.0).
        learning_starts: no updates while the buffer holds at most this many transitions
            (ERL: ``5 * batch_size``).
        logger, progress_bar: as in TorchRL.
        rng: the :class:`~torchrl_sc.devices.TorchRNG` its parts draw from, checkpointed
            with them (``None``: parts that draw from torch's global RNG, whose state the
            checkpoints then hold).

    Checkpoints: with a :class:`~torchrl_sc.trainers.checkpointing.CheckpointHook` registered (the
    builder registers one when given a ``run_dir``), :meth:`train` writes a final
    checkpoint when the loop ends (budget reached or a stop requested, e.g. through
    TorchRL's :meth:`~torchrl.trainers.Trainer.stop_on_signal`), :meth:`save_trainer`
    writes one now and :meth:`load_from_file` restores one (a checkpoint folder or a run
    folder: its newest), after which :meth:`train` continues exactly where the saved run
    was.

    Attributes:
        population, agent, replay_buffer, config, run_dir, rng: as given.
        updates_done: gradient updates so far; timings: seconds of them (``updates``).

    The registered hooks are properties over TorchRL's module table (``None`` until
    registered): :attr:`ranking`, :attr:`exploration`, :attr:`evolution`, :attr:`rl_sync`,
    :attr:`test_hook`, :attr:`log_hook`, :attr:`genetic_memory`, :attr:`cem_actor_steps`,
    :attr:`checkpointer`; :attr:`control` is the ranking's SC control.

    Examples:
        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> type(trainer).__name__, trainer.evolution is not None, trainer.rl_sync is not None
        ('HybridTrainer', True, True)
    """

    def _hook(self, name: str) -> Any:
        return self._modules.get(name)

    @property
    def ranking(self) -> Any:
        """The :class:`~torchrl_sc.trainers.ranking.RankHook` (``None`` for RL alone)."""
        return self._hook("ranking")

    @property
    def exploration(self) -> Any:
        """The :class:`~torchrl_sc.trainers.ranking.ExplorationHook` (``None`` without RL episodes)."""
        return self._hook("exploration")

    @property
    def evolution(self) -> Any:
        """The :class:`~torchrl_sc.trainers.hooks.EvolutionHook`."""
        return self._hook("evolution")

    @property
    def rl_sync(self) -> Any:
        """The :class:`~torchrl_sc.trainers.hooks.RLSyncHook`."""
        return self._hook("rl_sync")

    @property
    def test_hook(self) -> Any:
        """The :class:`~torchrl_sc.trainers.reporting.TestEpisodesHook`."""
        return self._hook("test_episodes")

    @property
    def log_hook(self) -> Any:
        """The :class:`~torchrl_sc.trainers.reporting.GenerationLogHook`."""
        return self._hook("generation_log")

    @property
    def genetic_memory(self) -> Any:
        """PDERL's :class:`~torchrl_sc.trainers.pderl.GeneticMemoryHook`."""
        return self._hook("genetic_memory")

    @property
    def cem_actor_steps(self) -> Any:
        """CEM-RL's :class:`~torchrl_sc.trainers.cemrl.CEMRLActorHook`."""
        return self._hook("cem_actor_steps")

    @property
    def checkpointer(self) -> Any:
        """The :class:`~torchrl_sc.trainers.checkpointing.CheckpointHook`."""
        return registered_module(self, lambda m: isinstance(m, CheckpointHook))

    @property
    def control(self) -> Any:
        """The SC control the population is ranked through (``None``: the plain hybrid)."""
        ranking = self.ranking
        return ranking.control if ranking is not None else None

    @property
    def generation(self) -> int:
        """Generations run so far (the collector's count)."""
        return self.collector.generation

    @property
    def test_frames(self) -> int:
        """Frames of test episodes (never counted in ``collected_frames``)."""
        test_hook = self.test_hook
        return test_hook.frames if test_hook is not None else 0

    def __init__(
        self,
        *,
        collector: GenerationClock,
        total_frames: int,
        loss_module: Any = None,
        optimization_stepper: Any = None,
        replay_buffer: Any = None,
        population: Population | None = None,
        agent: Any = None,
        config: Any = None,
        run_dir: str | Path | None = None,
        updates_per_frame: float = TABLE2.updates_per_frame,
        learning_starts: int = 0,
        logger: Any = None,
        progress_bar: bool = True,
        rng: TorchRNG | None = None,
    ) -> None:
        checks.check("frames", total_frames)
        checks.check("updates_per_frame", updates_per_frame)
        checks.check("learning_starts", learning_starts)
        super().__init__(
            collector=collector,  # type: ignore[arg-type]
            total_frames=total_frames,
            frame_skip=1,
            optim_steps_per_batch=1,
            loss_module=loss_module if loss_module is not None else _no_loss,
            optimization_stepper=optimization_stepper,
            logger=logger,
            progress_bar=progress_bar,
            log_interval=0,
            save_trainer_interval=0,
            auto_log_optim_steps=False,
        )
        self.replay_buffer = replay_buffer
        self.population = population
        self.agent = agent
        self.config = config
        self.rng = rng
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.updates_per_frame = updates_per_frame
        self.learning_starts = learning_starts
        self.updates_done = 0
        self.updates_this_generation = 0
        self.timings: dict[str, float] = defaultdict(float)

    def train(self) -> None:
        """TorchRL's loop, then the final checkpoint (when a checkpointer is registered)."""
        super().train()
        if self.checkpointer is not None:
            self.checkpointer.save()

    def state_dict(self) -> dict[str, Any]:
        """Everything the run needs to continue, by component, as a checkpoint holds it
        (:func:`~torchrl_sc.trainers.checkpointing.trainer_components`: counters, agent,
        the replay buffer's filled rows, each hook's state (the ranking's: population,
        champion, control, episode seeds), the logger's file sizes, the global RNGs), for
        TorchRL's ``torch.save(trainer.state_dict(), path)``. Compact: tensors that are
        views of a larger storage (the buffer's rows) are cloned, so the file holds only
        the filled rows, not the buffer's full capacity, and the result keeps no storage
        alive. Each piece of state appears once (the optimisers under ``agent`` only).

        Examples:
            >>> from torchrl_sc import make_erl_trainer
            >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
            >>> state = trainer.state_dict()
            >>> state["trainer"]["collected_frames"], state["collector"]["generation"], list(state)[-1]
            (0, 0, 'rng')
        """
        from torchrl_sc.trainers.checkpointing import compact_state, trainer_components

        return {name: compact_state(c.state_dict()) for name, c in trainer_components(self).items()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:  # type: ignore[override]
        """Restore :meth:`state_dict` (e.g. from ``torch.load``) into this trainer, built
        from the same options: every component, the global RNGs last; :meth:`train` then
        continues exactly where the saved trainer was.

        Raises:
            ValueError: the state lacks a component of this trainer (another algorithm or
                options, or TorchRL's own trainer layout): one line naming them; nothing is
                loaded.
        """
        from torchrl_sc.trainers.checkpointing import trainer_components

        components = trainer_components(self)
        missing = [name for name in components if name not in state_dict]
        if missing:
            raise ValueError(
                f"load_state_dict: the state lacks {', '.join(missing)} (a state of another algorithm or options?)"
            )
        for name, component in components.items():
            if name != "rng":
                component.load_state_dict(state_dict[name])
        components["rng"].load_state_dict(state_dict["rng"])

    def save_trainer(self, force_save: bool = False) -> None:
        """Write a checkpoint now (at a generation boundary) through the registered
        :class:`~torchrl_sc.trainers.checkpointing.CheckpointHook`.

        Raises:
            RuntimeError: no checkpointer is registered (build the trainer with a
                ``run_dir``), instead of silently saving nothing.
        """
        if self.checkpointer is None:
            raise RuntimeError("save_trainer: this trainer has no checkpoint folder; build it with run_dir=...")
        self.checkpointer.save()

    def load_from_file(self, file: str | Path, **kwargs: Any) -> HybridTrainer:  # type: ignore[override]
        """Restore a checkpoint: a ``checkpoint-*`` folder, or a run folder (its newest)."""
        from torchrl_sc.checkpoint import CHECKPOINT_DIR, latest_checkpoint

        path = Path(file)
        if (path / CHECKPOINT_DIR).is_dir() or not (path / "manifest.json").exists():
            path = latest_checkpoint(path)
        hook = self.checkpointer
        if hook is None:  # loading without saving: a throw-away hook does the work
            hook = CheckpointHook(path.parent, every="off")
            hook.trainer = self
        hook.load(path)
        return self

    def optim_steps(self, batch: TensorDictBase, **kwargs: Any) -> None:  # type: ignore[override]
        self.updates_this_generation = 0
        if self.optimization_stepper is None or self.replay_buffer is None:
            return
        if len(self.replay_buffer) <= self.learning_starts:
            return
        num = round(batch.batch_size.numel() * self.updates_per_frame)  # numel() of a 0-row batch is 1
        if num <= 0:
            return
        t0 = time.perf_counter()
        start = getattr(self.optimization_stepper, "start_generation", None)
        if start is not None:
            start(num)
        super().optim_steps(batch, optim_steps_per_batch=num)
        self.timings["updates"] += time.perf_counter() - t0
        self.updates_this_generation = num
        self.updates_done += num


class PrefetchReplayBufferTrainer(ReplayBufferTrainer):
    """TorchRL's :class:`~torchrl.trainers.ReplayBufferTrainer`, drawing ``prefetch``
    update batches per call to the buffer's ``sample``.

    Each ``sample`` of a ``TensorDictReplayBuffer`` pays a fixed bookkeeping cost whatever
    its size (measured in ``docs/performance.md``); drawing ``prefetch * batch_size`` rows at
    once and handing them out as ``[batch_size]`` views pays it once per ``prefetch``
    batches. With the buffer's uniform ``RandomSampler`` (sampling with
    replacement) and the buffer unchanged between the updates of a generation, that is
    the same distribution as one call per update; the prefetched rows are dropped whenever
    the buffer is extended. Any other sampler (prioritized, slice ...) or a buffer
    transform keeps TorchRL's one call per update.

    Args:
        replay_buffer: the TorchRL replay buffer.
        batch_size: rows per update batch.

    Keyword Args:
        prefetch: batches drawn per buffer call (>= 1; 1 is TorchRL's behaviour).
        **kwargs: :class:`~torchrl.trainers.ReplayBufferTrainer` options.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        >>> hook = PrefetchReplayBufferTrainer(rb, batch_size=4, prefetch=8)
        >>> _ = hook.extend(TensorDict(x=torch.arange(10.0), batch_size=[10]))
        >>> hook.sample(None)["x"].shape
        torch.Size([4])
    """

    def __init__(self, replay_buffer, batch_size: int, *, prefetch: int = 64, **kwargs: Any) -> None:
        if not isinstance(prefetch, int) or prefetch < 1:
            raise ValueError(f"prefetch must be an integer >= 1, got {prefetch!r}")
        checks.check("batch_size", batch_size)
        super().__init__(replay_buffer, batch_size=batch_size, **kwargs)
        self.prefetch = prefetch
        self._queue: list[TensorDictBase] = []
        transform = getattr(replay_buffer, "_transform", None)
        self.prefetches = (
            prefetch > 1
            and type(getattr(replay_buffer, "sampler", None)) is RandomSampler
            and (transform is None or len(transform) == 0)
            and not getattr(self, "iterate", False)
        )

    def extend(self, batch: TensorDictBase) -> TensorDictBase:
        self._queue.clear()  # on every call, rows or not (which rows the next batches draw)
        if batch.batch_size.numel() == 0:  # a generation without frames: nothing to store
            return batch
        return super().extend(batch)

    def state_dict(self) -> dict[str, Any]:
        """The buffer's filled rows and cursors only
        (:class:`~torchrl_sc.checkpoint.CompactReplayBuffer`), not its full-capacity storage."""
        return {"replay_buffer": CompactReplayBuffer(self.replay_buffer).state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._queue.clear()
        CompactReplayBuffer(self.replay_buffer).load_state_dict(state_dict["replay_buffer"])

    def sample(self, batch: TensorDictBase) -> TensorDictBase:
        if not self.prefetches:
            return super().sample(batch)
        if not self._queue:
            rows = self.replay_buffer.sample(batch_size=self.batch_size * self.prefetch)
            self._queue = list(rows.reshape(self.prefetch, self.batch_size).unbind(0))
            self._queue.reverse()
        sample = self._queue.pop()
        return sample.to(self.device) if self.device is not None else sample


def _no_loss(batch: TensorDictBase) -> TensorDictBase:  # EA alone: never called
    raise RuntimeError("this trainer has no RL loss")
