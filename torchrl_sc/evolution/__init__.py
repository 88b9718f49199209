"""The evolution steps, each ``step(population, fitness, *, protect=None)`` in place on a
stacked-parameter population: ERL's SSNE GA (:class:`ERLGeneticAlgorithm`), PDERL's
(:class:`PDERLGeneticAlgorithm`: distillation crossover, proximal mutation) and sep-CEM
(:class:`SepCEM`), with their operators and the slots an outside copy replaces."""

from torchrl_sc.evolution.cem import SepCEM
from torchrl_sc.evolution.distillation import DistillationStats, distillation_crossover, q_filter_targets
from torchrl_sc.evolution.ga import (
    ERLGeneticAlgorithm,
    GAResult,
    num_elites,
    protect_elite,
    replacement_slot,
    rl_sync_slot,
)
from torchrl_sc.evolution.operators import crossover_rows, draw_below, occurrence_rank, ssne_mutate
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm, proximal_mutation, proximal_scale

__all__ = [
    "DistillationStats",
    "ERLGeneticAlgorithm",
    "GAResult",
    "PDERLGeneticAlgorithm",
    "SepCEM",
    "crossover_rows",
    "distillation_crossover",
    "draw_below",
    "num_elites",
    "occurrence_rank",
    "protect_elite",
    "proximal_mutation",
    "proximal_scale",
    "q_filter_targets",
    "replacement_slot",
    "rl_sync_slot",
    "ssne_mutate",
]
