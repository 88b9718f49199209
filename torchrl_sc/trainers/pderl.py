"""PDERL's trainer hook (Bodnar et al., AAAI 2020).

PDERL is ERL's loop (population evaluation, DDPG learning from every transition, RL actor
synchronised into the population) with PDERL's evolution step
(:class:`~torchrl_sc.evolution.pderl.PDERLGeneticAlgorithm`) and a per-individual genetic
memory kept by :class:`GeneticMemoryHook`; :func:`~torchrl_sc.trainers.build.make_pderl_trainer`
assembles it. The SC controls attach unchanged (SPDERL-G / SPDERL-I).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.modules import registered_module
from torchrl_sc.population import GeneticMemory, Population
from torchrl_sc.trainers.ranking import ExplorationHook, ranking_of

__all__ = ["GeneticMemoryHook"]


class GeneticMemoryHook(TrainerHookBase):
    """``batch_process`` (before the evolution step): PDERL's genetic memory bookkeeping.

    After a real evaluation each individual's states are appended to its own memory (the
    collector marks every transition with the ``individual`` that took it), and the
    recorded champion's copy gets its updated memory. The RL actor's exploration states go
    to the RL actor's own memory, which travels with it when it is copied into the
    population (``population.memory.register_source``).

    Args:
        population: the population (``population.memory`` set).
        rl_memory: the RL actor's one-row memory (``None``: no RL actor).

    Raises:
        TypeError at :meth:`register`: no ranking registered before it (with ``rl_memory``:
            no exploration hook either).
    """

    def __init__(self, population: Population, rl_memory: GeneticMemory | None) -> None:
        if population.memory is None:
            raise ValueError("GeneticMemoryHook needs a population with a genetic memory")
        self.population = population
        self.rl_memory = rl_memory
        self.ranking: Any = None
        self.exploration: Any = None

    def __call__(self, batch: TensorDictBase) -> None:
        memory = self.population.memory
        assert memory is not None
        res = self.ranking.last_evaluation
        if res is not None and res.transitions is not None:
            tr = res.transitions
            memory.push(tr.get("individual"), tr.get("observation"))
            record = self.ranking.record
            if record.champion is not None and record.slot is not None:
                record.champion.memory = memory[[record.slot]]
        roll = self.exploration.last_rollout if self.exploration is not None else None
        if self.rl_memory is not None and roll is not None and roll.frames > 0 and roll.transitions is not None:
            obs = roll.transitions.get("observation")
            self.rl_memory.push(torch.zeros(obs.shape[0], dtype=torch.long), obs)

    def register(self, trainer: Trainer, name: str = "genetic_memory") -> None:
        self.ranking = ranking_of(trainer)
        self.exploration = registered_module(trainer, lambda m: isinstance(m, ExplorationHook))
        if self.ranking is None or (self.rl_memory is not None and self.exploration is None):
            raise TypeError("GeneticMemoryHook.register: register the RankHook (and the ExplorationHook) first")
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        memory = self.population.memory
        assert memory is not None
        out: dict[str, Any] = {"states": memory.states.clone(), "count": memory.count.clone()}
        if self.rl_memory is not None:
            out["rl_states"], out["rl_count"] = self.rl_memory.states.clone(), self.rl_memory.count.clone()
        return out

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        memory = self.population.memory
        assert memory is not None
        memory.states.copy_(state_dict["states"])
        memory.count.copy_(state_dict["count"])
        if self.rl_memory is not None:
            self.rl_memory.states.copy_(state_dict["rl_states"])
            self.rl_memory.count.copy_(state_dict["rl_count"])
