"""The three hybrid families as classes: what each builds and which hooks it adds.

A family knows its RL agent (:meth:`Family.make_agent`), its exploration noise, its
evolution step (:meth:`Family.make_evolution`) and the hooks it registers around that step
(:meth:`Family.extra_hooks`); :func:`~torchrl_sc.trainers.build.make_trainer` assembles the
rest, which every family shares (the ranking, the replay buffer, the test episodes, the
log, SC). PDERL is ERL with other operators, a genetic memory and an earlier RL sync, so
:class:`PDERL` subclasses :class:`ERL`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from torchrl_sc.agents.ddpg import DDPGAgent
from torchrl_sc.agents.td3 import TD3Agent
from torchrl_sc.collectors.noise import GaussianNoise, OUNoise
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.devices import TorchRNG
from torchrl_sc.evolution.cem import SepCEM
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm
from torchrl_sc.memory import GeneticMemory
from torchrl_sc.population import Population
from torchrl_sc.trainers.cemrl import CEMRLActorHook, CEMRLCriticStepper
from torchrl_sc.trainers.hooks import RLSyncHook
from torchrl_sc.trainers.pderl import GeneticMemoryHook

__all__ = ["CEMRL", "ERL", "FAMILIES", "PDERL", "Family"]


def rl_settings(cfg: TrainConfig, rng: TorchRNG) -> dict[str, Any]:
    """The RL agent's settings both agents take from a resolved config (learning rates,
    discount, soft-update weight, LayerNorm), its device and the generator of its initial
    weights (``rng``'s)."""
    return dict(
        actor_lr=cfg.actor_lr,
        critic_lr=cfg.critic_lr,
        gamma=cfg.gamma,
        tau=cfg.tau,
        layer_norm=cfg.layer_norm,
        device=rng.device,
        generator=rng.cpu,
    )


class Family:
    """What a hybrid family builds; the defaults are ERL's.

    Attributes:
        rl_explores: in the hybrid, the RL actor runs its own noisy episode each generation
            and is copied into the population (ERL, PDERL; not CEM-RL, whose population
            members take the gradient steps).
    """

    rl_explores = True

    def make_agent(self, cfg: TrainConfig, obs_dim: int, action_dim: int, rng: TorchRNG) -> Any:
        """The RL agent, on ``rng.device``, drawing from ``rng``."""
        raise NotImplementedError

    def make_noise(self, cfg: TrainConfig, action_dim: int, generator: torch.Generator) -> Any:
        """The RL actor's exploration noise (drawn on the CPU, from ``generator``)."""
        raise NotImplementedError

    def add_memory(self, cfg: TrainConfig, population: Population, agent: Any, obs_dim: int, device: Any) -> Any:
        """Give the population (and the RL actor) what the family's operators need beyond
        parameters; returns the RL actor's part (``None``: nothing)."""
        return None

    def make_stepper(self, cfg: TrainConfig, agent: Any, population: Population | None) -> Any:
        """The optimisation stepper of the trainer's gradient updates."""
        return agent.stepper

    def agent_hooks(self, trainer: Any, agent: Any) -> None:
        """Register what the agent needs after each update (DDPG: the target networks' soft
        update; TD3's stepper moves its targets itself, on its delayed actor steps)."""

    def make_evolution(self, cfg: TrainConfig, population: Population, agent: Any, generator: torch.Generator) -> Any:
        """The evolution step: ``step(population, fitness, *, protect=None)``."""
        raise NotImplementedError

    def extra_hooks(
        self, trainer: Any, cfg: TrainConfig, population: Population, agent: Any, memory: Any, *, before: bool
    ) -> None:
        """Register the family's hooks just ``before`` the evolution hook, or after it."""

    def mean_policy(self, algorithm: Any, population: Population) -> Callable[[], Population] | None:
        """A one-individual population to test each generation besides the champion (CEM's
        mean), or ``None``."""
        return None


class ERL(Family):
    """ERL (Khadka & Tumer, 2018): the SSNE genetic algorithm and DDPG with OU exploration;
    the RL actor is copied into the population every ``sync_period`` generations once it has
    started learning.

    Examples:
        >>> type(FAMILIES["erl"]).__name__, FAMILIES["erl"].rl_explores
        ('ERL', True)
    """

    actor_grad_clip: float | None = None  # ERL and the authors' SERL scripts clip only the critic's
    wait_for_learning = True  # ERL / SERL sync only once the agent has made a gradient update

    def make_agent(self, cfg: TrainConfig, obs_dim: int, action_dim: int, rng: TorchRNG) -> DDPGAgent:
        return DDPGAgent(
            obs_dim,
            action_dim,
            critic=cfg.critic,
            actor_grad_clip=self.actor_grad_clip,
            compile=cfg.compile,
            **rl_settings(cfg, rng),
        )

    def make_noise(self, cfg: TrainConfig, action_dim: int, generator: torch.Generator) -> OUNoise:
        return OUNoise(action_dim, generator=generator)

    def agent_hooks(self, trainer: Any, agent: Any) -> None:
        trainer.register_op("post_optim", agent.target_updater.step)

    def make_evolution(
        self, cfg: TrainConfig, population: Population, agent: Any, generator: torch.Generator
    ) -> ERLGeneticAlgorithm:
        return ERLGeneticAlgorithm(cfg.elite_fraction, mutation_prob=cfg.mutation_prob, generator=generator)  # type: ignore[arg-type]

    def extra_hooks(
        self, trainer: Any, cfg: TrainConfig, population: Population, agent: Any, memory: Any, *, before: bool
    ) -> None:
        if not before and agent is not None:
            RLSyncHook(
                population, agent.actor, cfg.sync_period or 1, wait_for_learning=self.wait_for_learning
            ).register(trainer)


class PDERL(ERL):
    """PDERL (Bodnar et al., 2020): ERL's loop with distillation crossover, proximal mutation
    and a genetic memory per individual (and one for the RL actor, which travels with its
    copies); its ``agent.py`` syncs the RL actor from the first generation and clips the
    actor's gradient norm at 10.

    Examples:
        >>> FAMILIES["pderl"].actor_grad_clip, FAMILIES["pderl"].wait_for_learning
        (10.0, False)
    """

    actor_grad_clip = TABLE2.pderl_actor_grad_clip
    wait_for_learning = False

    def add_memory(
        self, cfg: TrainConfig, population: Population, agent: Any, obs_dim: int, device: Any
    ) -> GeneticMemory | None:
        population.memory = GeneticMemory(cfg.pop_size, cfg.pderl.memory, obs_dim, device=device)
        if agent is None:
            return None
        rl_memory = GeneticMemory(1, cfg.pderl.memory, obs_dim, device=device)
        population.memory.register_source(agent.actor, rl_memory)
        return rl_memory

    def make_evolution(
        self, cfg: TrainConfig, population: Population, agent: Any, generator: torch.Generator
    ) -> PDERLGeneticAlgorithm:
        if agent is None:
            raise ValueError("algo: PDERL's operators need the RL critic (there is no PDERL without RL)")
        return PDERLGeneticAlgorithm(
            cfg.elite_fraction,  # type: ignore[arg-type]
            agent.critic,
            mutation_prob=cfg.mutation_prob,
            mutation_magnitude=cfg.pderl.mutation_mag,
            mutation_batch_size=cfg.pderl.mutation_batch,
            distillation_epochs=cfg.pderl.distill_epochs,
            crossover_batch_size=cfg.pderl.distill_batch,
            genetic_actor_lr=cfg.pderl.distill_lr,
            pairing=cfg.pderl.pairing,  # type: ignore[arg-type]
            generator=generator,
        )

    def extra_hooks(
        self, trainer: Any, cfg: TrainConfig, population: Population, agent: Any, memory: Any, *, before: bool
    ) -> None:
        if before:
            GeneticMemoryHook(population, memory).register(trainer)
        else:
            super().extra_hooks(trainer, cfg, population, agent, memory, before=False)


class CEMRL(Family):
    """CEM-RL (Pourchot & Sigaud, 2019): sep-CEM over the actors' flat parameters and a TD3
    critic; the first ``cem.grad_actors`` samples take TD3 actor steps each generation
    (:class:`~torchrl_sc.trainers.cemrl.CEMRLActorHook`) and serve in turn as the critic's
    target policy (:class:`~torchrl_sc.trainers.cemrl.CEMRLCriticStepper`). No RL actor of
    its own explores; the distribution's mean is tested each generation.

    Examples:
        >>> FAMILIES["cem"].rl_explores
        False
    """

    rl_explores = False

    def make_agent(self, cfg: TrainConfig, obs_dim: int, action_dim: int, rng: TorchRNG) -> TD3Agent:
        return TD3Agent(
            obs_dim,
            action_dim,
            policy_noise=cfg.td3.policy_noise,
            noise_clip=cfg.td3.noise_clip,
            policy_delay=cfg.td3.policy_delay,
            noise_generator=rng.device_generator,
            **rl_settings(cfg, rng),
        )

    def make_noise(self, cfg: TrainConfig, action_dim: int, generator: torch.Generator) -> GaussianNoise:
        return GaussianNoise(action_dim, sigma=cfg.td3.explore_sigma, generator=generator)

    def make_stepper(self, cfg: TrainConfig, agent: Any, population: Population | None) -> Any:
        if population is None:
            return agent.stepper
        return CEMRLCriticStepper(agent, population, int(cfg.cem.grad_actors or 0))

    def make_evolution(
        self, cfg: TrainConfig, population: Population, agent: Any, generator: torch.Generator
    ) -> SepCEM:
        algorithm = SepCEM.from_population(
            population,
            sigma_init=cfg.cem.sigma_init,
            damp=cfg.cem.damp,
            damp_limit=cfg.cem.damp_limit,
            parents=cfg.cem.parents,
            antithetic=True,
            elitism=cfg.cem.elitism,
            gradient_slots=int(cfg.cem.grad_actors or 0) if agent is not None else 0,
            generator=generator,
        )
        population.set_flat(algorithm.ask().to(torch.float32))  # the first population: samples
        return algorithm

    def extra_hooks(
        self, trainer: Any, cfg: TrainConfig, population: Population, agent: Any, memory: Any, *, before: bool
    ) -> None:
        if not before and agent is not None:
            grad_actors = int(cfg.cem.grad_actors or 0)
            CEMRLActorHook(
                population,
                agent,
                trainer.replay_buffer,
                grad_actors,
                batch_size=cfg.batch_size,
                generator=trainer.rng.cpu,
            ).register(trainer)

    def mean_policy(self, algorithm: SepCEM, population: Population) -> Callable[[], Population]:
        return lambda: algorithm.mean_population(population)


FAMILIES: dict[str, Family] = {"erl": ERL(), "pderl": PDERL(), "cem": CEMRL()}
