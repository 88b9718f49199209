"""torchrl_sc: the Surrogate-assisted Controller for evolutionary RL, on TorchRL.

Wang et al., "A surrogate-assisted controller for expensive evolutionary reinforcement
learning", Information Sciences 616 (2022).

The core (population, fitness, evolution, agents, control, trainers) runs on TorchRL and
PyTorch alone; the optional fast backend :mod:`torchrl_sc.fast` is never imported here
(the trainers' builder enables it when installed; see :mod:`torchrl_sc.backends`).

Every name below is imported on first use (PEP 562): ``import torchrl_sc`` and the command
line's light paths (``--help``, ``sweep status``, ``sweep experiment=list``) do not load
torch; ``from torchrl_sc import DDPGAgent`` imports the module that defines it, as before.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what static tools read; at run time the names load on first use (_EXPORTS)
    from torchrl_sc.agents.ddpg import (
        CRITIC_ARCHS,
        CriticArch,
        DDPGAgent,
        DDPGOptimizationStepper,
        TwoStreamCritic,
        make_critic,
    )
    from torchrl_sc.agents.td3 import TD3Agent, TD3Stepper
    from torchrl_sc.collectors.noise import GaussianNoise, OUNoise
    from torchrl_sc.collectors.population import EvaluationResult, PopulationCollector
    from torchrl_sc.configs.algorithms import ALGORITHMS
    from torchrl_sc.configs.checks import ConfigError
    from torchrl_sc.configs.options import SCConfig
    from torchrl_sc.configs.presets import CEMRL, ENV_PRESETS, TABLE2, env_preset
    from torchrl_sc.configs.train import TrainConfig
    from torchrl_sc.control import (
        GenerationControl,
        IndividualControl,
        Preselection,
        SurrogateControl,
        population_td,
    )
    from torchrl_sc.envs.batched import BatchedGymEnv
    from torchrl_sc.evaluate import EvalError, evaluate_run
    from torchrl_sc.evolution.cem import SepCEM
    from torchrl_sc.evolution.distillation import distillation_crossover
    from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, GAResult
    from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm, proximal_mutation
    from torchrl_sc.export import ModelFileError, load_actor, load_spec, save_actor, save_population_member
    from torchrl_sc.faults import EnvStepError, NonFiniteRewardError, TrainingDivergedError, TrainingFault
    from torchrl_sc.fitness.critic import CriticFitness
    from torchrl_sc.fitness.episodes import EpisodeFitness
    from torchrl_sc.fitness.rank import spearman
    from torchrl_sc.fitness.record import ChampionRecord
    from torchrl_sc.flops import backward_flops, forward_flops
    from torchrl_sc.memory import GeneticMemory
    from torchrl_sc.population import Population, make_actor, make_actor_net
    from torchrl_sc.trainers.build import make_trainer, select_backend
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
    from torchrl_sc.trainers.families import FAMILIES
    from torchrl_sc.trainers.hooks import EvolutionHook, LossCheckHook, RLSyncHook
    from torchrl_sc.trainers.hybrid import HybridTrainer, PrefetchReplayBufferTrainer
    from torchrl_sc.trainers.ranking import ExplorationHook, RankHook
    from torchrl_sc.trainers.reporting import GenerationLogHook, TestEpisodesHook

__version__ = "0.1.0"

__all__ = [
    "ALGORITHMS",
    "CEMRL",
    "CRITIC_ARCHS",
    "ENV_PRESETS",
    "FAMILIES",
    "TABLE2",
    "BatchedGymEnv",
    "ChampionRecord",
    "ConfigError",
    "CriticArch",
    "CriticFitness",
    "DDPGAgent",
    "DDPGOptimizationStepper",
    "ERLGeneticAlgorithm",
    "EnvStepError",
    "EpisodeFitness",
    "EvalError",
    "EvaluationResult",
    "EvolutionHook",
    "ExplorationHook",
    "ExportHook",
    "GAResult",
    "GaussianNoise",
    "GenerationClock",
    "GenerationControl",
    "GenerationLogHook",
    "GeneticMemory",
    "HybridTrainer",
    "IndividualControl",
    "LossCheckHook",
    "ModelFileError",
    "NonFiniteRewardError",
    "OUNoise",
    "PDERLGeneticAlgorithm",
    "Population",
    "PopulationCollector",
    "PrefetchReplayBufferTrainer",
    "Preselection",
    "RLSyncHook",
    "RankHook",
    "SCConfig",
    "SepCEM",
    "SurrogateControl",
    "TD3Agent",
    "TD3Stepper",
    "TestEpisodesHook",
    "TrainConfig",
    "TrainingDivergedError",
    "TrainingFault",
    "TwoStreamCritic",
    "backward_flops",
    "distillation_crossover",
    "env_preset",
    "evaluate_run",
    "export_models",
    "forward_flops",
    "load_actor",
    "load_spec",
    "make_actor",
    "make_actor_net",
    "make_cem_trainer",
    "make_cemrl_trainer",
    "make_critic",
    "make_ddpg_trainer",
    "make_erl_trainer",
    "make_ga_trainer",
    "make_pderl_trainer",
    "make_td3_trainer",
    "make_trainer",
    "population_td",
    "proximal_mutation",
    "save_actor",
    "save_population_member",
    "select_backend",
    "spearman",
]

# the module that defines each public name (kept equal to the imports above by tests/test_lazy_imports.py)
_EXPORTS: dict[str, tuple[str, ...]] = {
    "torchrl_sc.agents.ddpg": (
        "CRITIC_ARCHS",
        "CriticArch",
        "DDPGAgent",
        "DDPGOptimizationStepper",
        "TwoStreamCritic",
        "make_critic",
    ),
    "torchrl_sc.agents.td3": ("TD3Agent", "TD3Stepper"),
    "torchrl_sc.collectors.noise": ("GaussianNoise", "OUNoise"),
    "torchrl_sc.collectors.population": ("EvaluationResult", "PopulationCollector"),
    "torchrl_sc.configs.algorithms": ("ALGORITHMS",),
    "torchrl_sc.configs.presets": ("CEMRL", "ENV_PRESETS", "TABLE2", "env_preset"),
    "torchrl_sc.configs.checks": ("ConfigError",),
    "torchrl_sc.configs.options": ("SCConfig",),
    "torchrl_sc.configs.train": ("TrainConfig",),
    "torchrl_sc.control": (
        "GenerationControl",
        "IndividualControl",
        "Preselection",
        "SurrogateControl",
        "population_td",
    ),
    "torchrl_sc.envs.batched": ("BatchedGymEnv",),
    "torchrl_sc.evaluate": ("EvalError", "evaluate_run"),
    "torchrl_sc.evolution.cem": ("SepCEM",),
    "torchrl_sc.evolution.distillation": ("distillation_crossover",),
    "torchrl_sc.evolution.ga": ("ERLGeneticAlgorithm", "GAResult"),
    "torchrl_sc.evolution.pderl": ("PDERLGeneticAlgorithm", "proximal_mutation"),
    "torchrl_sc.export": ("ModelFileError", "load_actor", "load_spec", "save_actor", "save_population_member"),
    "torchrl_sc.faults": ("EnvStepError", "NonFiniteRewardError", "TrainingDivergedError", "TrainingFault"),
    "torchrl_sc.fitness.critic": ("CriticFitness",),
    "torchrl_sc.fitness.episodes": ("EpisodeFitness",),
    "torchrl_sc.fitness.rank": ("spearman",),
    "torchrl_sc.fitness.record": ("ChampionRecord",),
    "torchrl_sc.flops": ("backward_flops", "forward_flops"),
    "torchrl_sc.memory": ("GeneticMemory",),
    "torchrl_sc.population": ("Population", "make_actor", "make_actor_net"),
    "torchrl_sc.trainers.build": ("make_trainer", "select_backend"),
    "torchrl_sc.trainers.families": ("FAMILIES",),
    "torchrl_sc.trainers.collector": ("GenerationClock",),
    "torchrl_sc.trainers.export": ("ExportHook", "export_models"),
    "torchrl_sc.trainers.factories": (
        "make_cem_trainer",
        "make_cemrl_trainer",
        "make_ddpg_trainer",
        "make_erl_trainer",
        "make_ga_trainer",
        "make_pderl_trainer",
        "make_td3_trainer",
    ),
    "torchrl_sc.trainers.hooks": ("EvolutionHook", "LossCheckHook", "RLSyncHook"),
    "torchrl_sc.trainers.hybrid": ("HybridTrainer", "PrefetchReplayBufferTrainer"),
    "torchrl_sc.trainers.ranking": ("ExplorationHook", "RankHook"),
    "torchrl_sc.trainers.reporting": ("GenerationLogHook", "TestEpisodesHook"),
}
_ORIGIN = {name: module for module, names in _EXPORTS.items() for name in names}


def __getattr__(name: str) -> Any:
    """Import a public name (or a subpackage, ``torchrl_sc.trainers``) on first use."""
    module = _ORIGIN.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
        globals()[name] = value  # later lookups skip this function
        return value
    if not name.startswith("_"):
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"{__name__}.{name}":
                raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
