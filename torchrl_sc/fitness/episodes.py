"""Real fitness as a TensorDict module: the mean return of real episodes (ERL, PDERL; Table 3).

:class:`EpisodeFitness` completes an SC control in a
:class:`~tensordict.nn.TensorDictSequential`: the control decides (GC) or preselects (IC)
and marks what must be evaluated for real (``"real"``); this module runs those episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_sc.collectors.population import EvaluationResult, PopulationCollector
from torchrl_sc.configs import checks
from torchrl_sc.modules import PopulationModule
from torchrl_sc.population import Population

__all__ = ["EpisodeFitness"]


class EpisodeFitness(PopulationModule):
    """Real fitness of a population TensorDict ``[n]``: the mean undiscounted return of
    ``trials`` episodes per individual, all run side by side by a
    :class:`~torchrl_sc.collectors.population.PopulationCollector`.

    Reads ``"params"`` and, if present, ``"real"``: only the individuals marked real are
    evaluated (all of them when the key is absent); writes their ``"fitness"`` (in the
    returns' precision, float64) and sets ``"real"`` for them. :attr:`last_result` keeps the episodes' transitions (for a
    replay buffer) and frame count.

    Args:
        collector: runs the episodes.
        actor: the actors' architecture (an actor module or a :class:`Population`).

    Keyword Args:
        trials: episodes per individual, ``>= 1`` (Table 3).

    Examples:
        >>> from tensordict.nn import TensorDictSequential
        >>> from torchrl_sc import GenerationControl, make_actor, population_td
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), 3)
        >>> rank = TensorDictSequential(GenerationControl(0.6, actor=pop), EpisodeFitness(PopulationCollector("Hopper-v5"), pop))
        >>> td = rank(population_td(pop))  # a cold surrogate: this generation is real
        >>> bool(td["real"].all()), td["fitness"].shape
        (True, torch.Size([3]))
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the population TensorDict (renamable with :meth:`set_keys`)."""

        params: NestedKey = "params"
        fitness: NestedKey = "fitness"
        real: NestedKey = "real"

    def __init__(self, collector: PopulationCollector, actor: nn.Module | Population, *, trials: int = 1) -> None:
        checks.check("trials", trials)
        super().__init__(actor=actor)
        self.collector = collector
        self.trials = trials
        self.last_result: EvaluationResult | None = None

    def _update_keys(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.params]
        self.out_keys = [keys.fitness, keys.real]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        n = tensordict.batch_size[0]
        real = tensordict.get(keys.real) if keys.real in tensordict.keys(True) else torch.ones(n, dtype=torch.bool)
        index = real.nonzero().flatten()
        if not index.numel():
            self.last_result = None
            return tensordict
        population = self.population(tensordict)
        self.last_result = self.collector.evaluate(population, self.trials, index=index)
        real_fitness = self.last_result.fitness  # float64 returns: kept exact, not rounded to float32
        if keys.fitness in tensordict.keys(True):
            fitness = tensordict.get(keys.fitness)
            fitness = fitness.to(torch.promote_types(fitness.dtype, real_fitness.dtype), copy=True)
        else:
            fitness = torch.full((n,), float("nan"), dtype=real_fitness.dtype)
        fitness[index] = real_fitness.to(fitness.dtype)
        tensordict.set(keys.fitness, fitness)
        tensordict.set(keys.real, real)
        return tensordict
