"""torchrl_sc: the Surrogate-assisted Controller for evolutionary RL, on TorchRL.

Wang et al., "A surrogate-assisted controller for expensive evolutionary reinforcement
learning", Information Sciences 616 (2022).

The core (population, fitness, evolution, agents, control, trainers) runs on TorchRL and
PyTorch alone; the optional fast backend :mod:`torchrl_sc.fast` is never imported here
(the trainers' builder enables it when installed; see :mod:`torchrl_sc.backends`).
"""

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
from torchrl_sc.configs.presets import CEMRL, ENV_PRESETS, TABLE2, env_preset
from torchrl_sc.configs.train import ConfigError, SCConfig, TrainConfig
from torchrl_sc.control import (
    ControlHook,
    GenerationControl,
    IndividualControl,
    Preselection,
    SurrogateControl,
    population_td,
)
from torchrl_sc.envs.batched import BatchedGymEnv
from torchrl_sc.evaluate import EvalError, evaluate_run
from torchrl_sc.evolution.cem import SepCEM
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, GAResult
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm, distillation_crossover, proximal_mutation
from torchrl_sc.export import ModelFileError, load_actor, load_spec, save_actor, save_population_member
from torchrl_sc.faults import EnvStepError, LossCheckHook, NonFiniteRewardError, TrainingDivergedError, TrainingFault
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.episodes import EpisodeFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.flops import backward_flops, forward_flops
from torchrl_sc.memory import GeneticMemory
from torchrl_sc.population import Population, make_actor, make_actor_net
from torchrl_sc.trainers.build import ALGORITHMS, FAMILIES, build_trainer, make_trainer, select_backend
from torchrl_sc.trainers.collector import GenerationCollector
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
from torchrl_sc.trainers.hooks import EvolutionHook, RLSyncHook
from torchrl_sc.trainers.hybrid import HybridTrainer, PrefetchReplayBufferTrainer
from torchrl_sc.trainers.reporting import GenerationLogHook, TestEpisodesHook
from torchrl_sc.trainers.state import GenerationState, PopulationEvaluation

__version__ = "0.1.0"

__all__ = [
    "ALGORITHMS",
    "CEMRL",
    "CRITIC_ARCHS",
    "ENV_PRESETS",
    "FAMILIES",
    "TABLE2",
    "BatchedGymEnv",
    "ConfigError",
    "ControlHook",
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
    "ExportHook",
    "GAResult",
    "GaussianNoise",
    "GenerationCollector",
    "GenerationControl",
    "GenerationLogHook",
    "GenerationState",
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
    "PopulationEvaluation",
    "PrefetchReplayBufferTrainer",
    "Preselection",
    "RLSyncHook",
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
    "build_trainer",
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
