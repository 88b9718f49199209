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

from torchrl_sc.population import GeneticMemory, Population

__all__ = ["GeneticMemoryHook"]


class GeneticMemoryHook(TrainerHookBase):
    """``batch_process`` (before the evolution step): PDERL's genetic memory bookkeeping.

    After a real evaluation each individual's states are appended to its own memory (the
    collector marks every transition with the ``individual`` that took it), and the
    recorded champion's copy gets its updated memory. The RL actor's exploration states go
    to the RL actor's own memory, which travels with it when it is copied into the
    population (``population.memory.register_source``).

    Args:
        state: the shared generation state.
        collector: the :class:`~torchrl_sc.trainers.hybrid.GenerationCollector`.
        population: the population (``population.memory`` set).
        rl_memory: the RL actor's one-row memory (``None``: no RL actor).
    """

    def __init__(self, state, collector, population: Population, rl_memory: GeneticMemory | None) -> None:
        if population.memory is None:
            raise ValueError("GeneticMemoryHook needs a population with a genetic memory")
        self.state = state
        self.collector = collector
        self.population = population
        self.rl_memory = rl_memory

    def __call__(self, batch: TensorDictBase) -> None:
        st = self.state
        memory = self.population.memory
        assert memory is not None
        res = self.collector.last_evaluation
        if st.real and st.pop_frames > 0 and res is not None and res.transitions is not None:
            tr = res.transitions
            memory.push(tr.get("individual"), tr.get("observation"))
            if st.champion is not None and st.champion_slot is not None:
                st.champion.memory = memory[[st.champion_slot]]
        roll = self.collector.last_rollout
        if self.rl_memory is not None and st.rl_frames > 0 and roll is not None and roll.transitions is not None:
            obs = roll.transitions.get("observation")
            self.rl_memory.push(torch.zeros(obs.shape[0], dtype=torch.long), obs)

    def register(self, trainer: Trainer, name: str = "genetic_memory") -> None:
        if hasattr(trainer, "genetic_memory"):  # HybridTrainer declares it
            trainer.genetic_memory = self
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
        if self.rl_memory is not None and "rl_states" in state_dict:
            self.rl_memory.states.copy_(state_dict["rl_states"])
            self.rl_memory.count.copy_(state_dict["rl_count"])
