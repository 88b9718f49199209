"""The hybrid trainers, assembled from one table: which family (ERL, PDERL, CEM-RL), which
parts (population, RL agent) and which SC control each algorithm uses.

:data:`FAMILIES` says how a family is built (its RL agent and evolution step),
:data:`ALGORITHMS` maps every ``algo`` of the CLI to a family, its parts and its control
(``None``, ``"generation"``: GC, Alg. 2, or ``"individual"``: IC, Alg. 3), and
:func:`build_trainer` assembles a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer` from
hooks. The named factories (:mod:`~torchrl_sc.trainers.factories`) are one-liners over
it: an S-variant is its family's factory with ``control=``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sc import backends
from torchrl_sc.agents.ddpg import DDPGAgent
from torchrl_sc.agents.td3 import TD3Agent
from torchrl_sc.checkpoint import CHECKPOINT_DIR
from torchrl_sc.collectors.population import GaussianNoise, OUNoise, PopulationCollector
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.control import GenerationControl, IndividualControl
from torchrl_sc.devices import resolve_device
from torchrl_sc.envs.batched import check_env_id
from torchrl_sc.evolution.cem import SepCEM
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm
from torchrl_sc.population import GeneticMemory, Population, make_actor
from torchrl_sc.trainers.cemrl import CEMRLActorHook, CEMRLCriticStepper
from torchrl_sc.trainers.checkpointing import CheckpointHook
from torchrl_sc.trainers.collector import GenerationCollector
from torchrl_sc.trainers.export import export_models
from torchrl_sc.trainers.hooks import EvolutionHook, LossCheckHook, RLSyncHook
from torchrl_sc.trainers.hybrid import HybridTrainer, PrefetchReplayBufferTrainer
from torchrl_sc.trainers.pderl import GeneticMemoryHook
from torchrl_sc.trainers.reporting import GenerationLogHook, TestEpisodesHook
from torchrl_sc.trainers.state import GenerationState

__all__ = [
    "ALGORITHMS",
    "FAMILIES",
    "Algorithm",
    "Family",
    "build_trainer",
    "config_for",
    "make_control",
    "make_trainer",
    "select_backend",
]

Control = Literal["generation", "individual"]


@dataclass(frozen=True)
class Family:
    """How a hybrid family is built.

    Attributes:
        agent: ``"ddpg"`` (ERL, PDERL) or ``"td3"`` (CEM-RL).
        evolution: ``"ga"`` (ERL's SSNE), ``"pderl"`` (PDERL's operators and genetic
            memories) or ``"cem"`` (sep-CEM, with CEM-RL's gradient steps on part of the
            population when there is an agent).
        rl_explores: in the hybrid, the RL actor runs its own noisy episodes each
            generation and is synchronised into the population (ERL, PDERL; not CEM-RL).
        actor_grad_clip: the DDPG actor's gradient-norm clip (PDERL's ``ddpg.py``: 10;
            ``None``: ERL and the SERL scripts, which clip only the critic's).
    """

    agent: Literal["ddpg", "td3"]
    evolution: Literal["ga", "pderl", "cem"]
    rl_explores: bool
    actor_grad_clip: float | None = None


FAMILIES: dict[str, Family] = {
    "erl": Family("ddpg", "ga", rl_explores=True),
    "pderl": Family("ddpg", "pderl", rl_explores=True, actor_grad_clip=TABLE2.pderl_actor_grad_clip),
    "cem": Family("td3", "cem", rl_explores=False),
}


@dataclass(frozen=True)
class Algorithm:
    """One ``algo``: a family, its parts and its SC control.

    Attributes:
        family: a key of :data:`FAMILIES`.
        population: evolve a population (``False``: the RL baseline alone).
        rl: train an RL agent (``False``: the EA baseline alone).
        control: ``None``, ``"generation"`` (GC) or ``"individual"`` (IC).
    """

    family: str
    population: bool = True
    rl: bool = True
    control: Control | None = None


ALGORITHMS: dict[str, Algorithm] = {
    "erl": Algorithm("erl"),
    "serl-g": Algorithm("erl", control="generation"),
    "serl-i": Algorithm("erl", control="individual"),
    "ddpg": Algorithm("erl", population=False),
    "ga": Algorithm("erl", rl=False),
    "pderl": Algorithm("pderl"),
    "spderl-g": Algorithm("pderl", control="generation"),
    "spderl-i": Algorithm("pderl", control="individual"),
    "cemrl": Algorithm("cem"),
    "scemrl-g": Algorithm("cem", control="generation"),
    "scemrl-i": Algorithm("cem", control="individual"),
    "td3": Algorithm("cem", population=False),
    "cem": Algorithm("cem", rl=False),
}


def config_for(config: TrainConfig | None, algo: str, overrides: dict[str, Any]) -> TrainConfig:
    """``config`` (default ``TrainConfig()``) for ``algo`` with ``overrides``, validated and
    with the env's presets resolved."""
    cfg = config or TrainConfig()
    cfg = dataclasses.replace(cfg, algo=algo, **overrides)
    return cfg.validate().resolved()


def select_backend(backend: str | None = None, *, kernels: bool = False) -> str:
    """Run ``backend`` (``"fast"`` or ``"core"``; ``None``: the process default, fast when
    installed) for what is built from now on (:func:`torchrl_sc.backends.select`). Returns
    the backend selected.

    Raises:
        ValueError: an unknown name, or ``"fast"`` where ``torchrl_sc.fast`` is not installed.

    Examples:
        >>> from torchrl_sc import backends
        >>> before = backends.snapshot()
        >>> select_backend("core"), backends.registered("ddpg_stepper")
        ('core', None)
        >>> backends.restore(before)
    """
    return backends.select(backend, kernels=kernels)


def build_trainer(config: TrainConfig, *, logger: Any = None, run_dir: str | Path | None = None) -> HybridTrainer:
    """Assemble the trainer of ``config.algo`` (:data:`ALGORITHMS`) from its parts.

    Args:
        config: a validated, resolved :class:`~torchrl_sc.configs.train.TrainConfig`.

    Keyword Args:
        logger: a ``torchrl.record.loggers`` logger (``None``: no metric logger).
        run_dir: folder for ``progress.csv``, ``checkpoints/`` and the exported models
            (``champion.pt`` ...: :func:`~torchrl_sc.trainers.export.export_models`, written with every
            checkpoint); ``None``: no files.

    Examples:
        >>> cfg = TrainConfig(algo="serl-g", frames=100, pop_size=4, progress_bar=False).validate().resolved()
        >>> type(build_trainer(cfg).control).__name__
        'GenerationControl'
    """
    cfg = config
    spec = ALGORITHMS[cfg.algo]
    select_backend(cfg.backend, kernels=cfg.native_kernels)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    # one device for every tensor built here; the envs stay on the CPU and the collectors
    # move each step's observations to it and the actions back
    device = resolve_device(cfg.device)
    obs_dim, action_dim = check_env_id(cfg.env)
    state = GenerationState()
    evaluator = PopulationCollector(cfg.env, seed=cfg.seed, device=device)
    tester = PopulationCollector(cfg.env, seed=cfg.seed + 1_000_003, device=device)
    assert cfg.batch_size is not None and cfg.learning_starts is not None

    family = FAMILIES[spec.family]
    agent_kind, evolution = family.agent, family.evolution
    # the RL actor runs its own noisy episodes (and, in a hybrid, is synchronised into
    # the population) except in CEM-RL, whose population members take the gradient steps
    rl_explores = family.rl_explores or not spec.population
    population = None
    if spec.population:
        population = Population.from_factory(
            lambda: make_actor(obs_dim, action_dim, layer_norm=cfg.layer_norm), cfg.pop_size, device=device
        )
    agent: Any = None
    replay_buffer = None
    if spec.rl:
        shared = dict(
            actor_lr=cfg.actor_lr,
            critic_lr=cfg.critic_lr,
            gamma=cfg.gamma,
            tau=cfg.tau,
            layer_norm=cfg.layer_norm,
            device=device,
        )
        if agent_kind == "ddpg":
            agent = DDPGAgent(
                obs_dim,
                action_dim,
                critic=cfg.critic,
                actor_grad_clip=family.actor_grad_clip,
                compile=cfg.compile,
                **shared,  # type: ignore[arg-type]
            )
        else:
            agent = TD3Agent(
                obs_dim,
                action_dim,
                policy_noise=cfg.td3.policy_noise,
                noise_clip=cfg.td3.noise_clip,
                policy_delay=cfg.td3.policy_delay,
                **shared,  # type: ignore[arg-type]
            )
        # no buffer-level batch size: every sample names its own (update batches, CEM-RL's
        # actor-step states), so TorchRL does not warn about conflicting sizes
        replay_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size, device=device))
    rl_memory = None
    if population is not None and evolution == "pderl":
        population.memory = GeneticMemory(cfg.pop_size, cfg.pderl.memory, obs_dim, device=device)
        if agent is not None:
            rl_memory = GeneticMemory(1, cfg.pderl.memory, obs_dim, device=device)
            population.memory.register_source(agent.actor, rl_memory)
    # the exploration noise is added on the CPU, to the actions the collector brought back
    noise_gen = torch.Generator().manual_seed(cfg.seed + 7)
    explorer = agent is not None and rl_explores
    noise: Any = None
    if explorer:
        if agent_kind == "ddpg":
            noise = OUNoise(action_dim, generator=noise_gen)
        else:
            noise = GaussianNoise(action_dim, sigma=cfg.td3.explore_sigma, generator=noise_gen)
    collector = GenerationCollector(
        state,
        evaluator,
        population=population,
        trials=cfg.trials or 1,
        rl_actor=agent.actor if explorer else None,
        noise=noise,
    )
    stepper = agent.stepper if agent is not None else None
    if agent is not None and population is not None and evolution == "cem":
        stepper = CEMRLCriticStepper(agent, population, int(cfg.cem.grad_actors or 0))
    trainer = HybridTrainer(
        config=cfg,
        population=population,
        agent=agent,
        run_dir=run_dir,
        collector=collector,
        total_frames=cfg.frames,
        state=state,
        loss_module=agent.loss if agent is not None else None,
        optimization_stepper=stepper,
        replay_buffer=replay_buffer,
        updates_per_frame=cfg.updates_per_frame,
        learning_starts=cfg.learning_starts,
        logger=logger,
        progress_bar=cfg.progress_bar,
    )

    # --- hooks, in the order they run within a stage
    if replay_buffer is not None:
        rb_hook = PrefetchReplayBufferTrainer(replay_buffer, batch_size=cfg.batch_size)
        trainer.register_op("batch_process", rb_hook.extend)
        trainer.register_op("process_optim_batch", rb_hook.sample)
        trainer.register_module("replay_buffer", rb_hook)
        if agent_kind == "ddpg":
            trainer.register_op("post_optim", agent.target_updater.step)
    if agent is not None:  # a NaN / inf RL loss stops the run before the RL sync
        LossCheckHook().register(trainer)
        # TD3: the stepper moves the targets on its (delayed) actor steps
    mean_policy = None
    if population is not None:
        gen = torch.Generator(device=device).manual_seed(cfg.seed + 3)
        algorithm: Any
        if evolution == "cem":
            algorithm = SepCEM.from_population(
                population,
                sigma_init=cfg.cem.sigma_init,
                damp=cfg.cem.damp,
                damp_limit=cfg.cem.damp_limit,
                parents=cfg.cem.parents,
                antithetic=True,
                elitism=cfg.cem.elitism,
                gradient_slots=int(cfg.cem.grad_actors or 0) if agent is not None else 0,
                generator=gen,
            )
            population.set_flat(algorithm.ask().to(torch.float32))

            def mean_policy() -> Population:
                return algorithm.mean_population(population)
        elif evolution == "pderl":
            assert agent is not None, "PDERL needs the RL critic"
            algorithm = PDERLGeneticAlgorithm(
                cfg.elite_fraction,  # type: ignore[arg-type]
                agent.critic,
                mutation_prob=cfg.mutation_prob,
                mutation_magnitude=cfg.pderl.mutation_mag,
                mutation_batch_size=cfg.pderl.mutation_batch,
                distillation_epochs=cfg.pderl.distill_epochs,
                crossover_batch_size=cfg.pderl.distill_batch,
                genetic_actor_lr=cfg.pderl.distill_lr,
                generator=gen,
            )
            GeneticMemoryHook(state, collector, population, rl_memory).register(trainer)
        else:
            algorithm = ERLGeneticAlgorithm(
                cfg.elite_fraction,  # type: ignore[arg-type]
                mutation_prob=cfg.mutation_prob,
                generator=gen,
            )
        EvolutionHook(state, population, algorithm).register(trainer)
        if agent is not None and evolution == "cem":
            CEMRLActorHook(
                state, population, agent, replay_buffer, int(cfg.cem.grad_actors or 0), batch_size=cfg.batch_size
            ).register(trainer)
        elif agent is not None and rl_explores:
            # PDERL's agent.py syncs from the first generation; ERL / SERL once learning started
            RLSyncHook(
                state, population, agent.actor, cfg.sync_period or 1, wait_for_learning=evolution != "pderl"
            ).register(trainer)
    test_hook = TestEpisodesHook(
        state,
        tester,
        rl_actor=agent.actor if explorer else None,
        episodes=cfg.test_episodes,
        every=cfg.eval_every,
        mean_policy=mean_policy,
    )
    test_hook.register(trainer)
    trainer.register_op("shutdown", tester.shutdown)  # the evaluator is the collector's (closed by TorchRL)
    csv_path = trainer.run_dir / "progress.csv" if trainer.run_dir is not None else None
    GenerationLogHook(state, csv_path=csv_path, test_hook=test_hook).register(trainer)
    if spec.control is not None:
        make_control(cfg, spec.control).register(trainer)
    if trainer.run_dir is not None:  # last post_steps_log op: the generation is complete
        # each checkpoint also exports champion.pt, rl_actor.pt ... (the models of that state)
        CheckpointHook(trainer.run_dir / CHECKPOINT_DIR, every=cfg.checkpoint_every, after_save=export_models).register(
            trainer
        )
    return trainer


def make_control(cfg: TrainConfig, control: Control) -> GenerationControl | IndividualControl:
    """GC (``"generation"``) or IC (``"individual"``) configured from ``cfg.sc``, drawing on
    ``cfg.device``."""
    common = dict(
        k=cfg.sc.k,
        min_real_buffer=cfg.sc.min_real_buffer,
        elite_protection=cfg.sc.elite_protection,
        track_accuracy=cfg.sc.track_accuracy,
        seed=cfg.seed + 11,
        device=resolve_device(cfg.device),
    )
    if control == "generation":
        return GenerationControl(cfg.sc.x, **common)
    return IndividualControl(
        cfg.sc.alpha, cfg.sc.sigma, candidates=cfg.sc.candidates or "rl", perturb=cfg.sc.perturb, **common
    )


def make_trainer(config: TrainConfig, *, logger: Any = None, run_dir: str | Path | None = None) -> HybridTrainer:
    """The trainer for ``config.algo`` (any key of :data:`ALGORITHMS`), validated and with
    the env's presets resolved.

    Examples:
        >>> sorted(ALGORITHMS) == sorted(__import__("torchrl_sc").configs.train.ALGOS)
        True
    """
    if config.algo not in ALGORITHMS:
        raise ValueError(f"algo: must be one of {', '.join(ALGORITHMS)}, got {config.algo!r}")
    return build_trainer(config.validate().resolved(), logger=logger, run_dir=run_dir)
