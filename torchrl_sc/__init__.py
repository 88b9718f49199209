"""torchrl_sc: the Surrogate-assisted Controller for evolutionary RL, on TorchRL.

Wang et al., "A surrogate-assisted controller for expensive evolutionary reinforcement
learning", Information Sciences 616 (2022).
"""

from torchrl_sc.agents.ddpg import CRITIC_ARCHS, CriticArch, DDPGAgent, DDPGOptimizationStepper, TwoStreamCritic, make_critic
from torchrl_sc.agents.td3 import TD3Agent, TD3Stepper
from torchrl_sc.collectors.population import EvaluationResult, GaussianNoise, OUNoise, PopulationCollector
from torchrl_sc.configs.presets import ENV_PRESETS, TABLE2, env_preset
from torchrl_sc.configs.train import ConfigError, SCConfig, TrainConfig
from torchrl_sc.control import ControlHook, GenerationControl, IndividualControl, Preselection, SurrogateControl, population_td
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.episodes import EpisodeFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.flops import backward_flops, forward_flops
from torchrl_sc.envs.batched import BatchedGymEnv
from torchrl_sc.evolution.cem import SepCEM
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, GAResult
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm, distillation_crossover, proximal_mutation
from torchrl_sc.population import GeneticMemory, Population, make_actor, make_actor_net
from torchrl_sc.trainers.build import (
    ALGORITHMS,
    FAMILIES,
    build_trainer,
    make_cem_trainer,
    make_cemrl_trainer,
    make_ddpg_trainer,
    make_erl_trainer,
    make_ga_trainer,
    make_pderl_trainer,
    make_td3_trainer,
    make_trainer,
)
from torchrl_sc.trainers.collector import GenerationCollector
from torchrl_sc.trainers.hooks import EvolutionHook, RLSyncHook
from torchrl_sc.trainers.hybrid import HybridTrainer, PrefetchReplayBufferTrainer
from torchrl_sc.trainers.reporting import GenerationLogHook, TestEpisodesHook
from torchrl_sc.trainers.state import GenerationState, PopulationEvaluation

__version__ = "0.1.0"

__all__ = [
    "ALGORITHMS",
    "CRITIC_ARCHS",
    "CriticArch",
    "TwoStreamCritic",
    "backward_flops",
    "forward_flops",
    "FAMILIES",
    "build_trainer",
    "BatchedGymEnv",
    "ConfigError",
    "ControlHook",
    "CriticFitness",
    "EpisodeFitness",
    "GenerationControl",
    "IndividualControl",
    "SCConfig",
    "SurrogateControl",
    "Preselection",
    "population_td",
    "spearman",
    "DDPGAgent",
    "DDPGOptimizationStepper",
    "ENV_PRESETS",
    "ERLGeneticAlgorithm",
    "EvaluationResult",
    "EvolutionHook",
    "GAResult",
    "GenerationCollector",
    "GenerationLogHook",
    "GenerationState",
    "HybridTrainer",
    "OUNoise",
    "Population",
    "PopulationEvaluation",
    "PrefetchReplayBufferTrainer",
    "PopulationCollector",
    "RLSyncHook",
    "TABLE2",
    "TestEpisodesHook",
    "TrainConfig",
    "env_preset",
    "make_actor",
    "make_actor_net",
    "make_critic",
    "make_ddpg_trainer",
    "make_erl_trainer",
    "make_ga_trainer",
    "make_trainer",
    "TD3Agent",
    "TD3Stepper",
    "GaussianNoise",
    "SepCEM",
    "PDERLGeneticAlgorithm",
    "distillation_crossover",
    "proximal_mutation",
    "GeneticMemory",
    "make_pderl_trainer",
    "make_cemrl_trainer",
    "make_td3_trainer",
    "make_cem_trainer",
]
