"""The RL agents, on TorchRL's losses: :class:`DDPGAgent` (ERL, PDERL, SERL) and
:class:`TD3Agent` (CEM-RL), with their optimisation steppers and critics."""

from torchrl_sc.agents.ddpg import (
    CRITIC_ARCHS,
    AgentParts,
    CriticArch,
    DDPGAgent,
    DDPGOptimizationStepper,
    StepperParts,
    TwoStreamCritic,
    check_rl_settings,
    make_critic,
)
from torchrl_sc.agents.td3 import TD3_DEFAULTS, BoundCritic, TD3Agent, TD3Stepper

__all__ = [
    "CRITIC_ARCHS",
    "TD3_DEFAULTS",
    "AgentParts",
    "BoundCritic",
    "CriticArch",
    "DDPGAgent",
    "DDPGOptimizationStepper",
    "StepperParts",
    "TD3Agent",
    "TD3Stepper",
    "TwoStreamCritic",
    "check_rl_settings",
    "make_critic",
]
