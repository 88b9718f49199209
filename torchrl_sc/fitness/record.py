"""The champion: the best individual of the latest real evaluation (Section 4.2.3).

Elite protection keeps it through generations the surrogate ranks (GC) and through
preselection (IC); the test episodes measure it (the learning curves of Fig. 5). It is a
copy: later evolution steps do not change it.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_sc.population import Population

__all__ = ["ChampionRecord"]


class ChampionRecord:
    """The best individual of the latest real evaluation, its fitness, slot and generation.

    Attributes:
        champion: a one-individual copy (with its genetic memory where the population keeps
            one), or ``None`` before the first real evaluation.
        fitness: its real fitness (``-inf`` before).
        slot: its slot in the population at that evaluation.
        generation: the generation of that evaluation (0 before).

    Examples:
        >>> from torchrl_sc import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=4)
        >>> record = ChampionRecord()
        >>> record.update(pop, torch.tensor([0.0, 3.0, 1.0, 2.0]), generation=1)
        >>> record.slot, record.fitness, len(record.champion)
        (1, 3.0, 1)
    """

    def __init__(self) -> None:
        self.champion: Population | None = None
        self.fitness = float("-inf")
        self.slot: int | None = None
        self.generation = 0

    def update(self, population: Population, fitness: torch.Tensor, *, generation: int) -> None:
        """Record the best of ``population`` by its real ``fitness`` ``[n]`` (a copy)."""
        best = int(torch.argmax(fitness))
        self.champion = population[best]
        self.fitness = float(fitness[best])
        self.slot = best
        self.generation = int(generation)

    def state_dict(self) -> dict[str, Any]:
        champ = self.champion
        memory = None if champ is None else champ.memory
        return {
            "champion": None if champ is None else champ.params.clone(),
            "champion_memory": None if memory is None else {"states": memory.states, "count": memory.count},
            "fitness": self.fitness,
            "slot": self.slot,
            "generation": self.generation,
        }

    def load_state_dict(self, state_dict: dict[str, Any], *, population: Population | None = None) -> None:
        """Restore :meth:`state_dict`; a record without a champion yet (a fresh trainer)
        rebuilds it from ``population``'s architecture (one individual)."""
        self.fitness = float(state_dict["fitness"])
        self.slot = state_dict["slot"]
        self.generation = int(state_dict["generation"])
        params: TensorDictBase | None = state_dict["champion"]
        if params is None:
            self.champion = None
            return
        if self.champion is None:
            if population is None:
                raise ValueError("ChampionRecord.load_state_dict: a champion to restore needs population=")
            self.champion = population[0]
        self.champion.params.update_(params)
        memory = state_dict.get("champion_memory")
        if memory is not None and self.champion.memory is not None:
            self.champion.memory.states.copy_(memory["states"])
            self.champion.memory.count.copy_(memory["count"])
