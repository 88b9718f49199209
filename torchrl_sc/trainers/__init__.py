"""The library's trainers: TorchRL ``Trainer`` subclasses and hooks that run one generation.

* :mod:`~torchrl_sc.trainers.build`: :func:`make_trainer`, any algorithm of
  :data:`~torchrl_sc.configs.algorithms.ALGORITHMS` from a config;
  :mod:`~torchrl_sc.trainers.factories`: the named ``make_*_trainer`` factories;
* :mod:`~torchrl_sc.trainers.families`: how ERL, PDERL and CEM-RL differ (their agent,
  noise, evolution step and extra hooks);
* :mod:`~torchrl_sc.trainers.hybrid`: :class:`HybridTrainer`, a TorchRL ``Trainer`` whose
  hooks are found through ``register_module``;
* the hooks of one generation, in order: :class:`RankHook` (``TensorDictSequential(control?,
  EpisodeFitness)``), :class:`ExplorationHook`, :class:`EvolutionHook`, :class:`RLSyncHook`,
  :class:`GeneticMemoryHook` (PDERL), :class:`CEMRLActorHook` (CEM-RL),
  :class:`TestEpisodesHook`, :class:`GenerationLogHook`, :class:`CheckpointHook`.
"""

from torchrl_sc.trainers.build import make_control, make_trainer, select_backend
from torchrl_sc.trainers.cemrl import CEMRLActorHook, CEMRLCriticStepper
from torchrl_sc.trainers.checkpointing import CheckpointHook
from torchrl_sc.trainers.collector import GenerationClock
from torchrl_sc.trainers.export import ExportHook, export_models
from torchrl_sc.trainers.factories import (
    make_cem_trainer,
    make_cemrl_trainer,
    make_ddpg_trainer,
    make_erl_trainer,
    make_ga_trainer,
    make_pderl_trainer,
    make_td3_trainer,
)
from torchrl_sc.trainers.families import CEMRL, ERL, FAMILIES, PDERL, Family
from torchrl_sc.trainers.hooks import EvolutionHook, LossCheckHook, RLSyncHook
from torchrl_sc.trainers.hybrid import HybridTrainer, PrefetchReplayBufferTrainer
from torchrl_sc.trainers.pderl import GeneticMemoryHook
from torchrl_sc.trainers.ranking import ExplorationHook, RankHook
from torchrl_sc.trainers.reporting import GenerationLogHook, TestEpisodesHook, run_timings

__all__ = [
    "CEMRL",
    "ERL",
    "FAMILIES",
    "PDERL",
    "CEMRLActorHook",
    "CEMRLCriticStepper",
    "CheckpointHook",
    "EvolutionHook",
    "ExplorationHook",
    "ExportHook",
    "Family",
    "GenerationClock",
    "GenerationLogHook",
    "GeneticMemoryHook",
    "HybridTrainer",
    "LossCheckHook",
    "PrefetchReplayBufferTrainer",
    "RLSyncHook",
    "RankHook",
    "TestEpisodesHook",
    "export_models",
    "make_cem_trainer",
    "make_cemrl_trainer",
    "make_control",
    "make_ddpg_trainer",
    "make_erl_trainer",
    "make_ga_trainer",
    "make_pderl_trainer",
    "make_td3_trainer",
    "make_trainer",
    "run_timings",
    "select_backend",
]
