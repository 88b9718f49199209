"""PDERL (Bodnar et al., AAAI 2020) and SPDERL-G / SPDERL-I (Wang et al., 2022, Section 5).

PDERL is ERL's loop (population evaluation, DDPG learning from every transition, RL actor
synchronised into the population) with PDERL's evolution step
(:class:`~torchrl_sc.evolution.pderl.PDERLGeneticAlgorithm`) and a per-individual genetic
memory kept by :class:`GeneticMemoryHook`. The SC controls attach unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.population import GeneticMemory, Population

__all__ = ["GeneticMemoryHook", "make_pderl_trainer", "make_spderl_trainer"]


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
        if self.rl_memory is not None and "rl_states" in state_dict:
            self.rl_memory.states.copy_(state_dict["rl_states"])
            self.rl_memory.count.copy_(state_dict["rl_count"])


def make_pderl_trainer(
    config: TrainConfig | None = None,
    *,
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
):
    """PDERL (Bodnar et al., 2020): ERL's loop with distillation crossover, proximal
    mutation and genetic memories (Table 2 PDERL rows, Table 3 PDERL column).

    Args:
        config: a :class:`TrainConfig`; ``algo`` is forced to ``"pderl"``.

    Keyword Args:
        logger, run_dir, **overrides: as in :func:`~torchrl_sc.trainers.erl.make_erl_trainer`.

    Examples:
        >>> trainer = make_pderl_trainer(env="Hopper-v5", frames=600, pop_size=4, trials=1,
        ...     learning_starts=0, batch_size=32, updates_per_frame=0.25, progress_bar=False)
        >>> trainer.train()
        >>> int(trainer.population.memory.count.max()) > 0
        True
    """
    from torchrl_sc.trainers.erl import _build, _config

    cfg = _config(config, "pderl", overrides)
    return _build(cfg, use_population=True, use_rl=True, logger=logger, run_dir=run_dir, evolution="pderl")


def make_spderl_trainer(
    config: TrainConfig | None = None,
    *,
    control: str = "individual",
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
):
    """SPDERL-G / SPDERL-I (Wang et al., 2022): PDERL with the Surrogate-assisted Controller
    (``control="generation"`` or ``"individual"``), configured from ``config.sc``. Other
    arguments as in :func:`make_pderl_trainer`."""
    from torchrl_sc.trainers.erl import _attach_control, _build, _config

    if control not in ("generation", "individual"):
        raise ValueError(f"control must be 'generation' or 'individual', got {control!r}")
    cfg = _config(config, "spderl-g" if control == "generation" else "spderl-i", overrides)
    trainer = _build(cfg, use_population=True, use_rl=True, logger=logger, run_dir=run_dir, evolution="pderl")
    return _attach_control(trainer, cfg, control)
