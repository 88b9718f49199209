"""Hybrid evolutionary-RL trainers on TorchRL's :class:`~torchrl.trainers.Trainer`.

One trainer iteration is one *generation*. TorchRL's loop is::

    for batch in collector:            # GenerationCollector: population eval + RL episode
        batch_process hooks            # replay-buffer extend, evolution step (GA)
        pre_steps_log hooks            # generation metrics
        optim_steps(batch)             # one gradient update per frame of this generation
        post_steps hooks               # sync the RL actor into the population
        post_steps_log hooks           # champion / RL actor test episodes, learning curve

The generation's behaviour is assembled from :class:`~torchrl.trainers.TrainerHookBase`
hooks defined here; the only change to TorchRL's ``Trainer`` (:class:`HybridTrainer`) is
that the number of gradient updates follows the frames collected in each generation
(ERL's ``frac_frames_train = 1``) instead of a fixed ``optim_steps_per_batch``.

ERL ranks, evolves, then runs the RL actor's exploration episode; here the exploration
episode is collected together with the population's episodes, *before* the GA step. Neither
depends on the other's result, so the order does not change the algorithm.
"""

from __future__ import annotations

import csv
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.trainers import ReplayBufferTrainer, Trainer, TrainerHookBase

from torchrl_sc.collectors.population import (
    EvaluationResult,
    OUNoise,
    PopulationCollector,
)
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, GAResult, rl_sync_slot
from torchrl_sc.population import Population

__all__ = [
    "GenerationState",
    "GenerationCollector",
    "HybridTrainer",
    "EvolutionHook",
    "RLSyncHook",
    "TestEpisodesHook",
    "GenerationLogHook",
    "PrefetchReplayBufferTrainer",
]


@dataclass
class GenerationState:
    """What the hooks of one trainer share about the current generation.

    Attributes:
        generation: 1-based index of the current generation.
        fitness: ``[n]`` fitness used for selection this generation (real or surrogate).
        real: whether ``fitness`` came from real episodes.
        surrogate_fitness: ``[n]`` surrogate fitness (mean Q-values, Eq. 5) of the
            population this generation, where a control computed it (``None`` otherwise);
            logged as ``sc/best_q`` / ``sc/mean_q``, never as real fitness.
        champion: copy of the best individual of the latest *real* evaluation.
        champion_fitness: its real fitness.
        champion_slot: its slot at that evaluation.
        champion_generation: the generation of that evaluation (test episodes run once
            per champion: :class:`TestEpisodesHook`).
        ga: the latest :class:`GAResult`.
        rl_slot: population slot holding the RL actor's last synchronised copy (or None).
        pop_frames / rl_frames: training frames of this generation by source.
        protected_slot: slot where elite protection put the recorded elite back (or None).
        metrics: extra metrics of this generation (e.g. ``sc/*``), logged and cleared.
        timings: accumulated seconds per stage (``env``, ``surrogate``: the control's own
            surrogate evaluations, ``accuracy``: surrogate evaluations done only to track
            its accuracy, ``updates``, ``evolution``, ``test``, ``logging``).
        rl_roles: how often the synchronised RL actor was ranked elite / selected /
            discarded by the GA (ERL's selection rates, Fig. 8).
    """

    generation: int = 0
    fitness: torch.Tensor | None = None
    real: bool = True
    surrogate_fitness: torch.Tensor | None = None
    champion: Population | None = None
    champion_fitness: float = float("-inf")
    champion_slot: int | None = None
    champion_generation: int = 0
    ga: GAResult | None = None
    rl_slot: int | None = None
    pop_frames: int = 0
    rl_frames: int = 0
    rl_explore_return: float | None = None
    protected_slot: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    rl_roles: dict[str, int] = field(
        default_factory=lambda: {"elite": 0, "selected": 0, "discarded": 0}
    )

    def state_dict(self) -> dict[str, Any]:
        return {
            "generation": self.generation,
            "champion": None if self.champion is None else self.champion.params.clone(),
            "champion_fitness": self.champion_fitness,
            "champion_generation": self.champion_generation,
            "rl_slot": self.rl_slot,
            "rl_roles": dict(self.rl_roles),
            "timings": dict(self.timings),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generation = int(state_dict["generation"])
        self.champion_fitness = float(state_dict["champion_fitness"])
        self.champion_generation = int(state_dict.get("champion_generation", 0))
        self.rl_slot = state_dict["rl_slot"]
        self.rl_roles.update(state_dict["rl_roles"])
        self.timings.update(state_dict["timings"])
        if state_dict["champion"] is not None and self.champion is not None:
            self.champion.params.update_(state_dict["champion"])


class GenerationCollector:
    """The trainer's data source: each iteration runs one generation's training episodes.

    It evaluates the population for real (all ``n`` individuals x ``trials`` episodes in one
    batched env, via :class:`PopulationCollector`) and runs the RL actor's noisy
    exploration episode(s), and yields all their transitions as one flat TensorDict, so
    TorchRL's trainer counts them as this generation's frames.

    Args:
        state: the shared :class:`GenerationState`.
        evaluator: the :class:`PopulationCollector` used for training episodes.

    Keyword Args:
        population: the genetic population (``None`` for RL alone).
        trials: episodes per individual (Table 3).
        rl_actor: the RL actor (``None`` for EA alone).
        noise: exploration noise of the RL actor's episodes.
        rl_episodes: exploration episodes of the RL actor per generation (ERL: 1).
    """

    init_random_frames = 0  # read by torchrl's Trainer

    def __init__(
        self,
        state: GenerationState,
        evaluator: PopulationCollector,
        *,
        population: Population | None = None,
        trials: int = 1,
        rl_actor: TensorDictModule | None = None,
        noise: OUNoise | None = None,
        rl_episodes: int = 1,
    ) -> None:
        if population is None and rl_actor is None:
            raise ValueError("GenerationCollector needs a population, an RL actor, or both")
        if trials < 1:
            raise ValueError(f"trials must be >= 1, got {trials}")
        if rl_episodes < 1:
            raise ValueError(f"rl_episodes must be >= 1, got {rl_episodes}")
        self.state = state
        self.evaluator = evaluator
        self.population = population
        self.trials = trials
        self.rl_actor = rl_actor
        self.noise = noise
        self.rl_episodes = rl_episodes
        self.last_evaluation: EvaluationResult | None = None
        self.last_rollout: EvaluationResult | None = None
        self._empty: TensorDictBase | None = None  # a 0-row batch, for frame-less generations
        self.control: Any = None  # a ControlHook: the SC control steering the evaluation

    def evaluate_population(self) -> TensorDictBase | None:
        """Rank this generation's population: by the attached control if any, else real."""
        if self.control is not None:
            return self.control.evaluate_population(self)
        return self.real_evaluation()

    def real_evaluation(self) -> TensorDictBase | None:
        """Real evaluation of the whole population; records fitness and the champion."""
        assert self.population is not None
        st = self.state
        res = self.evaluator.evaluate(self.population, self.trials)
        self.last_evaluation = res
        st.fitness = res.fitness
        st.real = True
        best = int(torch.argmax(res.fitness))
        st.champion = self.population[best]
        st.champion_fitness = float(res.fitness[best])
        st.champion_slot = best
        st.champion_generation = st.generation
        st.pop_frames = res.frames
        return res.transitions

    def collect(self) -> TensorDictBase:
        """Run one generation's training episodes and return their transitions."""
        st = self.state
        st.generation += 1
        st.pop_frames = st.rl_frames = 0
        st.protected_slot = None
        st.surrogate_fitness = None
        st.metrics.clear()
        parts = []
        t0 = time.perf_counter()
        surrogate_before = st.timings.get("surrogate", 0.0) + st.timings.get("accuracy", 0.0)
        if self.population is not None:
            pop_td = self.evaluate_population()
            if pop_td is not None and pop_td.numel():
                parts.append(pop_td)
        if self.rl_actor is not None:
            res = self.evaluator.rollout(self.rl_actor, self.rl_episodes, noise=self.noise)
            self.last_rollout = res
            st.rl_frames = res.frames
            st.rl_explore_return = float(res.fitness.mean())
            parts.append(res.transitions)
        # surrogate evaluation done by a control inside this stage (its own, and the
        # accuracy tracking's) is timed on its own
        surrogate = st.timings.get("surrogate", 0.0) + st.timings.get("accuracy", 0.0) - surrogate_before
        st.timings["env"] += time.perf_counter() - t0 - surrogate
        if not parts:
            # a surrogate generation of a trainer without RL exploration episodes (SCEM-RL-G)
            # collects nothing: an empty batch of the usual layout, so nothing is counted
            if self._empty is None:
                raise RuntimeError("the first generation must be evaluated for real")
            return self._empty.clone()
        out = torch.cat(parts, 0)
        if self._empty is None:
            self._empty = out[:0].clone()
        return out

    def __iter__(self) -> Iterator[TensorDictBase]:
        while True:
            yield self.collect()

    def set_seed(self, seed: int | None, static_seed: bool = False) -> int | None:
        return seed

    def shutdown(self) -> None:
        self.evaluator.shutdown()

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"evaluator": self.evaluator.state_dict()}
        if self.population is not None:
            out["population"] = self.population.state_dict()
        return out

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.evaluator.load_state_dict(state_dict["evaluator"])
        if self.population is not None:
            self.population.load_state_dict(state_dict["population"])


class HybridTrainer(Trainer):
    """TorchRL's :class:`~torchrl.trainers.Trainer` with per-generation update counts.

    ERL performs as many gradient updates as frames were collected in the generation
    (population evaluation plus the RL episode), once the replay buffer holds more than
    ``learning_starts`` transitions. That count changes every generation, which TorchRL's
    fixed ``optim_steps_per_batch`` cannot express; this subclass overrides only
    :meth:`optim_steps` to pass it. Everything else is TorchRL's loop and hooks.

    Args:
        collector: the :class:`GenerationCollector`.
        total_frames: training-frame budget (the run stops after the generation that
            reaches it).
        state: the shared :class:`GenerationState`.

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

    Attributes:
        state, population, agent, replay_buffer, config, run_dir: as given.
        evolution: the :class:`EvolutionHook` (set when one registers).
        rl_sync: the :class:`RLSyncHook`, test_hook: the :class:`TestEpisodesHook`,
            log_hook: the :class:`GenerationLogHook`, control: the SC control
            (:class:`~torchrl_sc.control.base.SurrogateControl`), genetic_memory,
            cem_actor_steps: the family hooks; each ``None`` until registered.
        updates_done: gradient updates so far; test_frames: frames of test episodes
            (never counted in ``collected_frames``).
    """

    def __init__(
        self,
        *,
        collector: GenerationCollector,
        total_frames: int,
        state: GenerationState,
        loss_module: Any = None,
        optimization_stepper: Any = None,
        replay_buffer: Any = None,
        population: Population | None = None,
        agent: Any = None,
        config: Any = None,
        run_dir: str | Path | None = None,
        updates_per_frame: float = 1.0,
        learning_starts: int = 0,
        logger: Any = None,
        progress_bar: bool = True,
    ) -> None:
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
        self.state = state
        self.replay_buffer = replay_buffer
        self.population = population
        self.agent = agent
        self.config = config
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.evolution: EvolutionHook | None = None
        self.rl_sync: RLSyncHook | None = None
        self.test_hook: TestEpisodesHook | None = None
        self.log_hook: GenerationLogHook | None = None
        self.control: Any = None
        self.genetic_memory: Any = None
        self.cem_actor_steps: Any = None
        self.updates_per_frame = updates_per_frame
        self.learning_starts = learning_starts
        self.updates_done = 0
        self.updates_this_generation = 0
        self.test_frames = 0  # test episodes: never added to collected_frames

    def optim_steps(self, batch: TensorDictBase, **kwargs: Any) -> None:  # type: ignore[override]
        self.updates_this_generation = 0
        if self.optimization_stepper is None or self.replay_buffer is None:
            return
        if len(self.replay_buffer) <= self.learning_starts:
            return
        num = int(round(batch.numel() * self.updates_per_frame))
        if num <= 0:
            return
        t0 = time.perf_counter()
        start = getattr(self.optimization_stepper, "start_generation", None)
        if start is not None:
            start(num)
        super().optim_steps(batch, optim_steps_per_batch=num)
        self.state.timings["updates"] += time.perf_counter() - t0
        self.updates_this_generation = num
        self.updates_done += num


class PrefetchReplayBufferTrainer(ReplayBufferTrainer):
    """TorchRL's :class:`~torchrl.trainers.ReplayBufferTrainer`, drawing ``prefetch``
    update batches per call to the buffer's ``sample``.

    One ``sample`` of a ``TensorDictReplayBuffer`` costs ~0.5 ms of bookkeeping on the
    reference CPU whatever its size, about as much as a tenth of a DDPG update; drawing
    ``prefetch * batch_size`` rows at once and handing them out as ``[batch_size]`` views
    costs ~0.1 ms per batch. With the buffer's uniform ``RandomSampler`` (sampling with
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
        self._queue.clear()
        return super().extend(batch)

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


class EvolutionHook(TrainerHookBase):
    """``batch_process``: one step of the evolutionary algorithm on this generation's fitness.

    Also keeps ERL's RL selection statistics: after a real evaluation, the role the GA gave
    to the slot holding the RL actor's latest copy (elite / selected / discarded).

    Args:
        state: the shared :class:`GenerationState`.
        population: the population evolved in place.
        algorithm: an object with ``step(population, fitness) -> GAResult``.
    """

    def __init__(self, state: GenerationState, population: Population, algorithm: ERLGeneticAlgorithm) -> None:
        self.state = state
        self.population = population
        self.algorithm = algorithm

    def __call__(self, batch: TensorDictBase) -> None:
        st = self.state
        if st.fitness is None:
            return
        t0 = time.perf_counter()
        st.ga = self.algorithm.step(self.population, st.fitness)
        if st.real and st.rl_slot is not None:
            st.rl_roles[st.ga.role_of(st.rl_slot)] += 1
        st.rl_slot = None  # the slot's content changed (or is an unchanged elite copy elsewhere)
        st.timings["evolution"] += time.perf_counter() - t0

    def register(self, trainer: Trainer, name: str = "evolution") -> None:
        if isinstance(trainer, HybridTrainer):
            trainer.evolution = self
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"algorithm": self.algorithm.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.algorithm.load_state_dict(state_dict["algorithm"])


class RLSyncHook(TrainerHookBase):
    """``post_steps``: every ``period`` generations, copy the RL actor into the population.

    The copy replaces the slot chosen by :func:`~torchrl_sc.evolution.ga.rl_sync_slot` (the worst individual of
    this generation's ranking unless it now holds a new elite, as in the authors' SERL
    scripts). Following the paper (Alg. 4, line 10) it only happens after a *real*
    evaluation; with ``wait_for_learning`` (ERL / SERL) only once the agent has started
    learning, without it (PDERL's ``agent.py``) from the first generation.

    Args:
        state: the shared :class:`GenerationState`.
        population: the population.
        actor: the RL actor.
        period: sync period in generations (Table 3).

    Keyword Args:
        trainer: the :class:`HybridTrainer` (set by :meth:`register`).
        wait_for_learning: no sync before the trainer's first gradient update.
    """

    def __init__(
        self,
        state: GenerationState,
        population: Population,
        actor: TensorDictModule,
        period: int,
        trainer: HybridTrainer | None = None,
        *,
        wait_for_learning: bool = True,
    ) -> None:
        if period < 1:
            raise ValueError(f"sync period must be >= 1, got {period}")
        self.state = state
        self.population = population
        self.actor = actor
        self.period = period
        self.trainer = trainer
        self.wait_for_learning = bool(wait_for_learning)
        self.num_syncs = 0

    def target_slot(self) -> int:
        """The slot the RL actor would replace now."""
        return rl_sync_slot(self.state.fitness, self.state.ga)

    def __call__(self) -> None:
        st = self.state
        if not st.real or st.fitness is None or st.generation % self.period:
            return
        if self.wait_for_learning and self.trainer is not None and self.trainer.updates_done == 0:
            return
        slot = self.target_slot()
        self.population.replace(slot, self.actor)
        st.rl_slot = slot
        self.num_syncs += 1

    def register(self, trainer: Trainer, name: str = "rl_sync") -> None:
        if isinstance(trainer, HybridTrainer):
            self.trainer = trainer
            trainer.rl_sync = self
        trainer.register_op("post_steps", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"num_syncs": self.num_syncs}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.num_syncs = int(state_dict["num_syncs"])


class TestEpisodesHook(TrainerHookBase):
    """``post_steps_log``: test episodes of the champion and of the RL actor.

    Each champion (the best individual of a real evaluation) is tested once, at the first
    due generation after the evaluation that made it, as in the authors' SERL scripts:
    a surrogate-ranked generation makes no champion and re-tests none, so variants with
    more generations per frame (GC) do not get more draws of the same champion. The RL
    actor (without noise) and, for CEM, the search distribution's mean change every
    generation and are tested at every due generation. Each test is the mean return of
    ``episodes`` episodes (ERL / the paper: 5) on a separate :class:`PopulationCollector`;
    test episodes are not stored and not counted as training frames. Logs
    ``eval/champion_return``, ``eval/rl_return``, ``eval/mu_return`` and
    ``eval/final_score``: the mean of the latest ``final_window`` champion tests (the
    authors' ``Tracker`` averages the last 10), the run's headline score.

    Args:
        state: the shared :class:`GenerationState`.
        collector: a :class:`PopulationCollector` reserved for tests.

    Keyword Args:
        rl_actor: the RL actor (``None`` for EA alone).
        episodes: test episodes per policy.
        every: test period in generations (the last generation is always due).
        mean_policy: returns the search distribution's mean as a one-individual
            population (CEM: logged as ``eval/mu_return``, CEM-RL's reported score).
        final_window: champion tests averaged into ``eval/final_score``.
    """

    def __init__(
        self,
        state: GenerationState,
        collector: PopulationCollector,
        *,
        rl_actor: TensorDictModule | None = None,
        episodes: int = 5,
        every: int = 1,
        mean_policy: Callable[[], Population] | None = None,
        final_window: int = 10,
    ) -> None:
        if episodes < 1:
            raise ValueError(f"test episodes must be >= 1, got {episodes}")
        if every < 1:
            raise ValueError(f"test period must be >= 1, got {every}")
        if final_window < 1:
            raise ValueError(f"final_window must be >= 1, got {final_window}")
        self.state = state
        self.collector = collector
        self.rl_actor = rl_actor
        self.episodes = episodes
        self.every = every
        self.mean_policy = mean_policy
        self.final_window = final_window
        self.trainer: HybridTrainer | None = None
        self.history: list[dict[str, float]] = []
        self.champion_tests: list[float] = []
        self.tested_champion_generation = 0
        self.last: dict[str, float] = {}

    def due(self) -> bool:
        st = self.state
        last_gen = self.trainer is not None and self.trainer.collected_frames >= self.trainer.total_frames
        return st.generation % self.every == 0 or last_gen

    @property
    def final_score(self) -> float | None:
        """Mean of the latest ``final_window`` champion tests (``None`` before the first)."""
        if not self.champion_tests:
            return None
        window = self.champion_tests[-self.final_window :]
        return float(sum(window) / len(window))

    @property
    def max_champion_return(self) -> float | None:
        """The highest champion test (biased upwards as a score: a maximum of noisy tests)."""
        return max(self.champion_tests) if self.champion_tests else None

    def run(self) -> dict[str, float]:
        """Run the due test episodes now and return ``{metric: value}``: the champion's
        only if it has not been tested yet."""
        st = self.state
        out: dict[str, float] = {}
        t0 = time.perf_counter()
        frames = 0
        if st.champion is not None and st.champion_generation > self.tested_champion_generation:
            res = self.collector.evaluate(st.champion, self.episodes, store=False)
            out["eval/champion_return"] = float(res.fitness[0])
            self.tested_champion_generation = st.champion_generation
            frames += res.frames
        if self.rl_actor is not None:
            res = self.collector.rollout(self.rl_actor, self.episodes, store=False)
            out["eval/rl_return"] = float(res.fitness[0])
            frames += res.frames
            if st.champion is None:  # RL alone: the RL actor is the champion
                out["eval/champion_return"] = out["eval/rl_return"]
        if self.mean_policy is not None:
            res = self.collector.evaluate(self.mean_policy(), self.episodes, store=False)
            out["eval/mu_return"] = float(res.fitness[0])
            frames += res.frames
        st.timings["test"] += time.perf_counter() - t0
        if self.trainer is not None:
            self.trainer.test_frames += frames
        return out

    def __call__(self, batch: TensorDictBase) -> dict[str, Any] | None:
        if not self.due():
            return None
        out = self.run()
        self.last = out
        champ = out.get("eval/champion_return")
        if champ is not None:
            self.champion_tests.append(champ)
            out["eval/final_score"] = self.final_score  # type: ignore[assignment]
        row = {"generation": self.state.generation, **out}
        if self.trainer is not None:
            row["frames"] = self.trainer.collected_frames
        self.history.append(row)
        if champ is not None and self.trainer is not None and self.trainer.progress_bar:
            self.trainer._pbar_str["test"] = champ  # type: ignore[attr-defined]
        return dict(out)

    def register(self, trainer: Trainer, name: str = "test_episodes") -> None:
        if isinstance(trainer, HybridTrainer):
            self.trainer = trainer
            trainer.test_hook = self
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {
            "collector": self.collector.state_dict(),
            "champion_tests": list(self.champion_tests),
            "tested_champion_generation": self.tested_champion_generation,
            "history": list(self.history),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.collector.load_state_dict(state_dict["collector"])
        self.champion_tests = [float(v) for v in state_dict["champion_tests"]]
        self.tested_champion_generation = int(state_dict["tested_champion_generation"])
        self.history = list(state_dict["history"])


class GenerationLogHook(TrainerHookBase):
    """``post_steps_log``: the generation's metrics, the progress bar and a CSV curve.

    Metric names are fixed: ``train/frames``, ``train/generation``, ``train/pop_frames``,
    ``train/rl_frames``, ``train/updates``, ``train/real`` (1 when the generation was
    ranked by real episodes, 0 when by the surrogate), ``pop/best_fitness`` and
    ``pop/mean_fitness`` (real episode returns: only in generations ranked for real),
    ``sc/best_q`` and ``sc/mean_q`` (surrogate fitness, mean Q-values, where a control
    computed it), ``rl/explore_return``, ``rl/elite_rate``, ``rl/selected_rate``,
    ``rl/discarded_rate``, ``time/{env,surrogate,accuracy,updates,evolution,test,logging,total}``
    (accumulated seconds) and ``time/fps``.

    The CSV row has the same split: ``real`` (1 / 0), ``best_fitness`` (real, empty in a
    surrogate generation) and ``best_q`` (surrogate, empty where none was computed). The
    progress bar shows the latest real ``best`` and, with a control, the surrogate
    generations' share ``sur``.

    Args:
        state: the shared :class:`GenerationState`.

    Keyword Args:
        csv_path: where to write one row per generation (``None``: no file).
        test_hook: the :class:`TestEpisodesHook` whose latest results go in the CSV row.
    """

    CSV_FIELDS = (
        "generation",
        "frames",
        "pop_frames",
        "rl_frames",
        "updates",
        "real",
        "best_fitness",
        "best_q",
        "champion_return",
        "rl_return",
        "mu_return",
        "final_score",
        "wall_time",
    )

    def __init__(self, state: GenerationState, *, csv_path: str | Path | None = None, test_hook: TestEpisodesHook | None = None) -> None:
        self.state = state
        self.csv_path = Path(csv_path) if csv_path is not None else None
        self.test_hook = test_hook
        self.trainer: HybridTrainer | None = None
        self.t_start = time.perf_counter()
        self.total_pop_frames = 0
        self.total_rl_frames = 0
        self.last_real_best: float | None = None
        self._csv_file = None
        self._writer: csv.DictWriter | None = None

    def __call__(self, batch: TensorDictBase) -> dict[str, Any]:
        st = self.state
        t0 = time.perf_counter()
        self.total_pop_frames += st.pop_frames
        self.total_rl_frames += st.rl_frames
        trainer = self.trainer
        frames = trainer.collected_frames if trainer is not None else 0
        elapsed = time.perf_counter() - self.t_start
        metrics: dict[str, Any] = {
            "train/frames": frames,
            "train/generation": st.generation,
            "train/pop_frames": self.total_pop_frames,
            "train/rl_frames": self.total_rl_frames,
            "train/real": int(st.real),
            "time/total": elapsed,
            "time/fps": frames / max(elapsed, 1e-9),
        }
        if trainer is not None:
            metrics["train/updates"] = trainer.updates_done
        for key in ("env", "surrogate", "accuracy", "updates", "evolution", "test", "logging"):
            metrics[f"time/{key}"] = st.timings.get(key, 0.0)
        if st.fitness is not None and st.real:
            self.last_real_best = float(st.fitness.max())
            metrics["pop/best_fitness"] = self.last_real_best
            metrics["pop/mean_fitness"] = float(st.fitness.mean())
        if st.surrogate_fitness is not None:
            q = st.surrogate_fitness[torch.isfinite(st.surrogate_fitness)]  # IC: an unscored elite is NaN
            if q.numel():
                metrics["sc/best_q"] = float(q.max())
                metrics["sc/mean_q"] = float(q.mean())
        if st.rl_explore_return is not None:
            metrics["rl/explore_return"] = st.rl_explore_return
        metrics.update(st.metrics)
        total_roles = sum(st.rl_roles.values())
        if total_roles:
            for role, count in st.rl_roles.items():
                metrics[f"rl/{role}_rate"] = count / total_roles
        if trainer is not None and trainer.progress_bar:
            bar = trainer._pbar_str  # type: ignore[attr-defined]
            bar["gen"] = st.generation
            if self.last_real_best is not None:
                bar["best"] = self.last_real_best
            if "sc/surrogate_share" in metrics:
                bar["sur"] = float(metrics["sc/surrogate_share"])
        self._write_csv(metrics)
        st.timings["logging"] += time.perf_counter() - t0
        return metrics

    def _write_csv(self, metrics: dict[str, Any]) -> None:
        if self.csv_path is None:
            return
        if self._writer is None:
            self.csv_path.parent.mkdir(parents=True, exist_ok=True)
            self._csv_file = open(self.csv_path, "w", newline="")  # noqa: SIM115
            self._writer = csv.DictWriter(self._csv_file, fieldnames=self.CSV_FIELDS)
            self._writer.writeheader()
        last = self.test_hook.last if self.test_hook is not None else {}
        tested = self.test_hook is not None and self.test_hook.history and self.test_hook.history[-1]["generation"] == self.state.generation
        test = last if tested else {}
        self._writer.writerow(
            {
                "generation": metrics["train/generation"],
                "frames": metrics["train/frames"],
                "pop_frames": metrics["train/pop_frames"],
                "rl_frames": metrics["train/rl_frames"],
                "updates": metrics.get("train/updates", 0),
                "real": metrics["train/real"],
                "best_fitness": metrics.get("pop/best_fitness", ""),
                "best_q": metrics.get("sc/best_q", ""),
                "champion_return": test.get("eval/champion_return", ""),
                "rl_return": test.get("eval/rl_return", ""),
                "mu_return": test.get("eval/mu_return", ""),
                "final_score": test.get("eval/final_score", ""),
                "wall_time": round(metrics["time/total"], 3),
            }
        )
        assert self._csv_file is not None
        self._csv_file.flush()

    def close(self) -> None:
        if self._csv_file is not None:
            self._csv_file.close()
            self._csv_file = None
            self._writer = None

    def register(self, trainer: Trainer, name: str = "generation_log") -> None:
        if isinstance(trainer, HybridTrainer):
            self.trainer = trainer
            trainer.log_hook = self
        trainer.register_op("post_steps_log", self)
        trainer.register_op("shutdown", self.close)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"pop_frames": self.total_pop_frames, "rl_frames": self.total_rl_frames, "last_real_best": self.last_real_best}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.total_pop_frames = int(state_dict["pop_frames"])
        self.total_rl_frames = int(state_dict["rl_frames"])
        self.last_real_best = state_dict.get("last_real_best")
