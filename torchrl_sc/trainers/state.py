"""What the hooks of one trainer share about a generation, and how its population is ranked.

:class:`GenerationState` is the generation's record (fitness, real or surrogate, champion,
frames, timings); :class:`PopulationEvaluation` ranks the population once per generation,
by real episodes or through an attached SC control
(:class:`~torchrl_sc.control.base.ControlHook`). The library's
:class:`~torchrl_sc.trainers.collector.GenerationCollector` and, on a user's plain TorchRL
trainer, :class:`~torchrl_sc.trainers.hooks.EvolutionHook` both rank through one.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_sc.collectors.population import EvaluationResult, PopulationCollector
from torchrl_sc.configs import checks
from torchrl_sc.evolution.ga import GAResult
from torchrl_sc.population import Population

__all__ = ["GenerationState", "PopulationEvaluation"]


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

    Examples:
        >>> st = GenerationState()
        >>> st.begin(); st.generation, st.real, st.fitness is None
        (1, True, True)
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
    rl_roles: dict[str, int] = field(default_factory=lambda: {"elite": 0, "selected": 0, "discarded": 0})

    def begin(self) -> None:
        """Start the next generation: count it and clear what belongs to one generation."""
        self.generation += 1
        self.pop_frames = self.rl_frames = 0
        self.protected_slot = None
        self.surrogate_fitness = None
        self.metrics.clear()

    def state_dict(self) -> dict[str, Any]:
        """Everything that outlives a generation (for checkpoints; see :meth:`load_state_dict`)."""
        champ = self.champion
        memory = None if champ is None else getattr(champ, "memory", None)
        return {
            "generation": self.generation,
            "fitness": None if self.fitness is None else self.fitness.clone(),
            "real": self.real,
            "champion": None if champ is None else champ.params.clone(),
            "champion_memory": None if memory is None else {"states": memory.states, "count": memory.count},
            "champion_fitness": self.champion_fitness,
            "champion_slot": self.champion_slot,
            "champion_generation": self.champion_generation,
            "ga": None if self.ga is None else dataclasses.asdict(self.ga),
            "rl_slot": self.rl_slot,
            "rl_explore_return": self.rl_explore_return,
            "rl_roles": dict(self.rl_roles),
            "timings": dict(self.timings),
        }

    def load_state_dict(self, state_dict: dict[str, Any], *, population: Population | None = None) -> None:
        """Restore :meth:`state_dict`. A state without a champion yet (a fresh trainer)
        rebuilds it from ``population``'s architecture (one individual)."""
        self.generation = int(state_dict["generation"])
        fitness = state_dict.get("fitness")
        self.fitness = None if fitness is None else fitness.clone()
        self.real = bool(state_dict.get("real", True))
        self.champion_fitness = float(state_dict["champion_fitness"])
        self.champion_slot = state_dict.get("champion_slot")
        self.champion_generation = int(state_dict.get("champion_generation", 0))
        ga = state_dict.get("ga")
        self.ga = None if ga is None else GAResult(**ga)
        self.rl_slot = state_dict["rl_slot"]
        self.rl_explore_return = state_dict.get("rl_explore_return")
        self.rl_roles.update(state_dict["rl_roles"])
        self.timings.clear()
        self.timings.update(state_dict["timings"])
        params = state_dict["champion"]
        if params is None:
            self.champion = None
            return
        if self.champion is None:
            if population is None:
                raise ValueError("GenerationState.load_state_dict: a champion to restore needs population=")
            self.champion = population[0]
        self.champion.params.update_(params)
        memory = state_dict.get("champion_memory")
        if memory is not None and self.champion.memory is not None:
            self.champion.memory.states.copy_(memory["states"])
            self.champion.memory.count.copy_(memory["count"])


class PopulationEvaluation:
    """Ranks a population once per generation: real episodes (``trials`` per individual,
    all in one batched env), or whatever an attached SC control decides.

    Args:
        state: the shared :class:`GenerationState` (fitness, real, champion are written).
        evaluator: the :class:`~torchrl_sc.collectors.population.PopulationCollector`.
        population: the population.

    Keyword Args:
        trials: episodes per individual (Table 3).

    Attributes:
        control: the :class:`~torchrl_sc.control.base.ControlHook` steering the ranking
            (``None``: always real).
        last_evaluation: the latest real evaluation's result.

    Examples:
        >>> from torchrl_sc import PopulationCollector, make_actor
        >>> state, pop = GenerationState(), Population.from_factory(lambda: make_actor(11, 3), 3)
        >>> rank = PopulationEvaluation(state, PopulationCollector("Hopper-v5", seed=0), pop)
        >>> transitions = rank()  # no control: real episodes
        >>> state.real, state.champion_fitness == float(state.fitness.max())
        (True, True)
    """

    def __init__(
        self, state: GenerationState, evaluator: PopulationCollector, population: Population, *, trials: int = 1
    ) -> None:
        checks.check("trials", trials)
        self.state = state
        self.evaluator = evaluator
        self.population = population
        self.trials = trials
        self.control: Any = None
        self.last_evaluation: EvaluationResult | None = None

    def __call__(self) -> TensorDictBase | None:
        """Rank this generation's population; returns the transitions of its real episodes
        (``None`` when the surrogate ranked it)."""
        if self.control is not None:
            return self.control.evaluate_population(self)
        return self.real_evaluation()

    def real_evaluation(self) -> TensorDictBase | None:
        """Real evaluation of the whole population; records fitness and the champion."""
        st = self.state
        t0 = time.perf_counter()
        res = self.evaluator.evaluate(self.population, self.trials)
        st.timings["env"] += time.perf_counter() - t0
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
