"""torchrl_sc: the Surrogate-assisted Controller for evolutionary RL, on TorchRL.

Wang et al., "A surrogate-assisted controller for expensive evolutionary reinforcement
learning", Information Sciences 616 (2022).

The core (population, fitness, evolution, agents, control, trainers) runs on TorchRL and
PyTorch alone; the optional fast backend :mod:`torchrl_sc.fast` is never imported here
(the trainers' builder enables it when installed; see :mod:`torchrl_sc.backends`).

The top level names the algorithm and its assembly; every part also lives in its
subpackage's face (``torchrl_sc.trainers``, ``torchrl_sc.configs``, ``torchrl_sc.agents``,
``torchrl_sc.evolution``, ``torchrl_sc.fitness``, ``torchrl_sc.collectors``,
``torchrl_sc.envs``) or module (``torchrl_sc.export``, ``torchrl_sc.faults`` ...), and the
experiment layer in :mod:`torchrl_sc.lab`.

Every name below is imported on first use (PEP 562): ``import torchrl_sc`` and the command
line's light paths (``--help``, ``sweep status``, ``sweep experiment=list``) do not load
torch; ``from torchrl_sc import DDPGAgent`` imports the module that defines it, as before.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_sc.lazy import lazy_names

if TYPE_CHECKING:  # what static tools read; at run time the names load on first use (_EXPORTS)
    from torchrl_sc.agents.ddpg import DDPGAgent, make_critic
    from torchrl_sc.agents.td3 import TD3Agent
    from torchrl_sc.collectors.population import PopulationCollector
    from torchrl_sc.configs.algorithms import ALGORITHMS
    from torchrl_sc.configs.checks import ConfigError
    from torchrl_sc.configs.options import SCConfig
    from torchrl_sc.configs.train import TrainConfig
    from torchrl_sc.control import GenerationControl, IndividualControl, SurrogateControl, population_td
    from torchrl_sc.evaluate import evaluate_run
    from torchrl_sc.evolution.cem import SepCEM
    from torchrl_sc.evolution.ga import ERLGeneticAlgorithm
    from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm
    from torchrl_sc.export import load_actor, save_actor
    from torchrl_sc.faults import TrainingDivergedError
    from torchrl_sc.fitness.critic import CriticFitness
    from torchrl_sc.fitness.episodes import EpisodeFitness
    from torchrl_sc.fitness.rank import spearman
    from torchrl_sc.population import Population, make_actor
    from torchrl_sc.trainers.build import make_trainer, select_backend
    from torchrl_sc.trainers.factories import (
        make_cem_trainer,
        make_cemrl_trainer,
        make_ddpg_trainer,
        make_erl_trainer,
        make_ga_trainer,
        make_pderl_trainer,
        make_td3_trainer,
    )
    from torchrl_sc.trainers.hooks import EvolutionHook, RLSyncHook
    from torchrl_sc.trainers.hybrid import HybridTrainer
    from torchrl_sc.trainers.ranking import ExplorationHook, RankHook
    from torchrl_sc.trainers.reporting import GenerationLogHook, TestEpisodesHook

__version__ = "0.1.0"

__all__ = [
    "ALGORITHMS",
    "ConfigError",
    "CriticFitness",
    "DDPGAgent",
    "ERLGeneticAlgorithm",
    "EpisodeFitness",
    "EvolutionHook",
    "ExplorationHook",
    "GenerationControl",
    "GenerationLogHook",
    "HybridTrainer",
    "IndividualControl",
    "PDERLGeneticAlgorithm",
    "Population",
    "PopulationCollector",
    "RLSyncHook",
    "RankHook",
    "SCConfig",
    "SepCEM",
    "SurrogateControl",
    "TD3Agent",
    "TestEpisodesHook",
    "TrainConfig",
    "TrainingDivergedError",
    "evaluate_run",
    "load_actor",
    "make_actor",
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
    "save_actor",
    "select_backend",
    "spearman",
]

# the module that defines each public name (kept equal to the imports above by tests/test_lazy_imports.py)
_EXPORTS: dict[str, tuple[str, ...]] = {
    "torchrl_sc.agents.ddpg": ("DDPGAgent", "make_critic"),
    "torchrl_sc.agents.td3": ("TD3Agent",),
    "torchrl_sc.collectors.population": ("PopulationCollector",),
    "torchrl_sc.configs.algorithms": ("ALGORITHMS",),
    "torchrl_sc.configs.checks": ("ConfigError",),
    "torchrl_sc.configs.options": ("SCConfig",),
    "torchrl_sc.configs.train": ("TrainConfig",),
    "torchrl_sc.control": ("GenerationControl", "IndividualControl", "SurrogateControl", "population_td"),
    "torchrl_sc.evaluate": ("evaluate_run",),
    "torchrl_sc.evolution.cem": ("SepCEM",),
    "torchrl_sc.evolution.ga": ("ERLGeneticAlgorithm",),
    "torchrl_sc.evolution.pderl": ("PDERLGeneticAlgorithm",),
    "torchrl_sc.export": ("load_actor", "save_actor"),
    "torchrl_sc.faults": ("TrainingDivergedError",),
    "torchrl_sc.fitness.critic": ("CriticFitness",),
    "torchrl_sc.fitness.episodes": ("EpisodeFitness",),
    "torchrl_sc.fitness.rank": ("spearman",),
    "torchrl_sc.population": ("Population", "make_actor"),
    "torchrl_sc.trainers.build": ("make_trainer", "select_backend"),
    "torchrl_sc.trainers.factories": (
        "make_cem_trainer",
        "make_cemrl_trainer",
        "make_ddpg_trainer",
        "make_erl_trainer",
        "make_ga_trainer",
        "make_pderl_trainer",
        "make_td3_trainer",
    ),
    "torchrl_sc.trainers.hooks": ("EvolutionHook", "RLSyncHook"),
    "torchrl_sc.trainers.hybrid": ("HybridTrainer",),
    "torchrl_sc.trainers.ranking": ("ExplorationHook", "RankHook"),
    "torchrl_sc.trainers.reporting": ("GenerationLogHook", "TestEpisodesHook"),
}
_ORIGIN = {name: module for module, names in _EXPORTS.items() for name in names}


__getattr__, __dir__ = lazy_names(__name__, _ORIGIN, __all__, subpackages=True)
