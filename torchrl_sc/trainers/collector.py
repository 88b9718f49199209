"""The library trainers' data source: one iteration is one generation's training episodes."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule

from torchrl_sc.collectors.population import EvaluationResult, OUNoise, PopulationCollector
from torchrl_sc.population import Population
from torchrl_sc.trainers.state import GenerationState, PopulationEvaluation

__all__ = ["GenerationCollector"]


class GenerationCollector:
    """Each iteration runs one generation's training episodes.

    It ranks the population (:class:`~torchrl_sc.trainers.state.PopulationEvaluation`: all
    ``n`` individuals x ``trials`` episodes in one batched env, or what an attached SC
    control decides) and runs the RL actor's noisy exploration episode(s), and yields all
    their transitions as one flat TensorDict, so TorchRL's trainer counts them as this
    generation's frames. On a user's own TorchRL trainer, TorchRL's collector runs the RL
    actor instead and :class:`~torchrl_sc.trainers.hooks.EvolutionHook` ranks the
    population (``evaluator=``).

    Args:
        state: the shared :class:`~torchrl_sc.trainers.state.GenerationState`.
        evaluator: the :class:`~torchrl_sc.collectors.population.PopulationCollector` used
            for training episodes.

    Keyword Args:
        population: the genetic population (``None`` for RL alone).
        trials: episodes per individual (Table 3).
        rl_actor: the RL actor (``None`` for EA alone).
        noise: exploration noise of the RL actor's episodes.
        rl_episodes: exploration episodes of the RL actor per generation (ERL: 1).

    Attributes:
        evaluation: the population's :class:`~torchrl_sc.trainers.state.PopulationEvaluation`
            (``None`` for RL alone); an SC control attaches to it.

    Examples:
        >>> from torchrl_sc import PopulationCollector, make_actor
        >>> state, pop = GenerationState(), Population.from_factory(lambda: make_actor(11, 3), 3)
        >>> collector = GenerationCollector(state, PopulationCollector("Hopper-v5", seed=0), population=pop)
        >>> batch = collector.collect()  # one generation: the population's episodes
        >>> state.generation, batch.numel() == state.pop_frames
        (1, True)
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
        if not isinstance(rl_episodes, int) or rl_episodes < 1:
            raise ValueError(f"rl_episodes must be an integer >= 1, got {rl_episodes!r}")
        self.state = state
        self.evaluator = evaluator
        self.evaluation = (
            PopulationEvaluation(state, evaluator, population, trials=trials) if population is not None else None
        )
        self.rl_actor = rl_actor
        self.noise = noise
        self.rl_episodes = rl_episodes
        self.last_rollout: EvaluationResult | None = None
        self._empty: TensorDictBase | None = None  # a 0-row batch, for frame-less generations

    @property
    def population(self) -> Population | None:
        """The population ranked each generation (``None`` for RL alone)."""
        return self.evaluation.population if self.evaluation is not None else None

    @property
    def last_evaluation(self) -> EvaluationResult | None:
        """The latest real evaluation of the population."""
        return self.evaluation.last_evaluation if self.evaluation is not None else None

    def collect(self) -> TensorDictBase:
        """Run one generation's training episodes and return their transitions."""
        st = self.state
        st.begin()
        parts = []
        if self.evaluation is not None:
            pop_td = self.evaluation()
            if pop_td is not None and pop_td.numel():
                parts.append(pop_td)
        if self.rl_actor is not None:
            t0 = time.perf_counter()
            res = self.evaluator.rollout(self.rl_actor, self.rl_episodes, noise=self.noise)
            st.timings["env"] += time.perf_counter() - t0
            self.last_rollout = res
            st.rl_frames = res.frames
            st.rl_explore_return = float(res.fitness.mean())
            parts.append(res.transitions)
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
        if self.noise is not None:
            out["noise"] = self.noise.state_dict()
        if self._empty is not None:  # the batch layout, for frame-less generations
            out["empty"] = self._empty.to_dict()
        return out

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.evaluator.load_state_dict(state_dict["evaluator"])
        if self.population is not None:
            self.population.load_state_dict(state_dict["population"])
        if self.noise is not None:
            self.noise.load_state_dict(state_dict["noise"])
        if state_dict.get("empty") is not None:
            self._empty = TensorDict(state_dict["empty"], batch_size=[0])
