"""Factories: ERL (GA + DDPG) and the paper's two standalone baselines, DDPG and GA.

Each returns a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer` whose behaviour is
assembled from hooks; call ``trainer.train()`` to run it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sc.agents.ddpg import DDPGAgent
from torchrl_sc.agents.td3 import TD3Agent
from torchrl_sc.collectors.population import GaussianNoise, OUNoise, PopulationCollector
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.envs.batched import check_env_id
from torchrl_sc.evolution.cem import SepCEM
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm
from torchrl_sc.population import GeneticMemory, Population, make_actor
from torchrl_sc.trainers.cemrl import CEMRLActorHook, CEMRLCriticStepper
from torchrl_sc.trainers.pderl import GeneticMemoryHook
from torchrl_sc.trainers.hybrid import (
    EvolutionHook,
    GenerationCollector,
    GenerationLogHook,
    GenerationState,
    HybridTrainer,
    PrefetchReplayBufferTrainer,
    RLSyncHook,
    TestEpisodesHook,
)

__all__ = ["make_erl_trainer", "make_serl_trainer", "make_ddpg_trainer", "make_ga_trainer", "make_trainer"]


def _config(config: TrainConfig | None, algo: str, overrides: dict[str, Any]) -> TrainConfig:
    cfg = config or TrainConfig()
    cfg = dataclasses.replace(cfg, algo=algo, **overrides)
    return cfg.validate().resolved()


def _build(
    cfg: TrainConfig,
    *,
    use_population: bool,
    use_rl: bool,
    logger: Any = None,
    run_dir: str | Path | None = None,
    agent_kind: str = "ddpg",
    evolution: str = "ga",
    rl_explores: bool = True,
) -> HybridTrainer:
    """Assemble a hybrid trainer from its parts.

    ``agent_kind``: ``"ddpg"`` (ERL, PDERL) or ``"td3"`` (CEM-RL, TD3); ``evolution``:
    ``"ga"`` (ERL's SSNE), ``"pderl"`` (PDERL's operators and genetic memory) or ``"cem"``
    (sep-CEM, with CEM-RL's gradient steps on part of the population when there is an
    agent); ``rl_explores``: the RL actor runs its own noisy episodes each generation
    (ERL / PDERL / DDPG / TD3, not CEM-RL) and is synchronised into the population (ERL /
    PDERL).
    """
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    obs_dim, action_dim = check_env_id(cfg.env)
    state = GenerationState()
    evaluator = PopulationCollector(cfg.env, seed=cfg.seed, workers=cfg.env_workers)
    tester = PopulationCollector(cfg.env, seed=cfg.seed + 1_000_003, workers=cfg.env_workers)
    assert cfg.batch_size is not None and cfg.learning_starts is not None

    population = None
    if use_population:
        population = Population.from_factory(
            lambda: make_actor(obs_dim, action_dim, layer_norm=cfg.layer_norm), cfg.pop_size
        )
    agent: Any = None
    replay_buffer = None
    if use_rl:
        shared = dict(
            actor_lr=cfg.actor_lr,
            critic_lr=cfg.critic_lr,
            gamma=cfg.gamma,
            tau=cfg.tau,
            layer_norm=cfg.layer_norm,
        )
        if agent_kind == "ddpg":
            agent = DDPGAgent(obs_dim, action_dim, compile=cfg.compile, **shared)  # type: ignore[arg-type]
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
        replay_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size))
    rl_memory = None
    if population is not None and evolution == "pderl":
        population.memory = GeneticMemory(cfg.pop_size, cfg.pderl.memory, obs_dim)
        if agent is not None:
            rl_memory = GeneticMemory(1, cfg.pderl.memory, obs_dim)
            population.memory.register_source(agent.actor, rl_memory)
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
    trainer.config = cfg
    trainer.population = population
    trainer.agent = agent
    trainer.run_dir = Path(run_dir) if run_dir is not None else None
    trainer.evolution = None
    trainer.rl_sync = None

    # --- hooks, in the order they run within a stage
    if replay_buffer is not None:
        rb_hook = PrefetchReplayBufferTrainer(replay_buffer, batch_size=cfg.batch_size)
        trainer.register_op("batch_process", rb_hook.extend)
        trainer.register_op("process_optim_batch", rb_hook.sample)
        trainer.register_module("replay_buffer", rb_hook)
        if agent_kind == "ddpg":
            trainer.register_op("post_optim", agent.target_updater.step)
        # TD3: the stepper moves the targets on its (delayed) actor steps
    mean_policy = None
    if population is not None:
        gen = torch.Generator().manual_seed(cfg.seed + 3)
        algorithm: Any
        if evolution == "cem":
            algorithm = SepCEM(
                population.flat()[0],
                population_size=cfg.pop_size,
                sigma_init=cfg.cem.sigma_init,
                damp=cfg.cem.damp,
                damp_limit=cfg.cem.damp_limit,
                parents=cfg.cem.parents,
                antithetic=True,
                elitism=cfg.cem.elitism,
                gradient_slots=int(cfg.cem.grad_actors or 0) if agent is not None else 0,
                generator=gen,
            )
            population.set_flat(algorithm.ask(cfg.pop_size).to(torch.float32))

            def mean_policy() -> Population:
                return algorithm.mean_population(population)
        elif evolution == "pderl":
            assert agent is not None, "PDERL needs the RL critic"
            algorithm = PDERLGeneticAlgorithm(
                cfg.pop_size,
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
            trainer.genetic_memory = GeneticMemoryHook(state, collector, population, rl_memory)
            trainer.genetic_memory.register(trainer)
        else:
            algorithm = ERLGeneticAlgorithm(
                cfg.pop_size,
                cfg.elite_fraction,  # type: ignore[arg-type]
                mutation_prob=cfg.mutation_prob,
                generator=gen,
            )
        trainer.evolution = EvolutionHook(state, population, algorithm)
        trainer.evolution.register(trainer)
        if agent is not None and evolution == "cem":
            trainer.cem_actor_steps = CEMRLActorHook(
                state, population, agent, replay_buffer, int(cfg.cem.grad_actors or 0), batch_size=cfg.batch_size
            )
            trainer.cem_actor_steps.register(trainer)
        elif agent is not None and rl_explores:
            # PDERL's agent.py syncs from the first generation; ERL / SERL once learning started
            trainer.rl_sync = RLSyncHook(
                state, population, agent.actor, cfg.sync_period or 1, wait_for_learning=evolution != "pderl"
            )
            trainer.rl_sync.register(trainer)
    trainer.test_hook = TestEpisodesHook(
        state,
        tester,
        rl_actor=agent.actor if explorer else None,
        episodes=cfg.test_episodes,
        every=cfg.eval_every,
        mean_policy=mean_policy,
    )
    trainer.test_hook.register(trainer)
    trainer.register_op("shutdown", tester.shutdown)  # the evaluator is the collector's (closed by TorchRL)
    csv_path = trainer.run_dir / "progress.csv" if trainer.run_dir is not None else None
    trainer.log_hook = GenerationLogHook(state, csv_path=csv_path, test_hook=trainer.test_hook)
    trainer.log_hook.register(trainer)
    return trainer


def make_erl_trainer(
    config: TrainConfig | None = None,
    *,
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
) -> HybridTrainer:
    """ERL (Khadka & Tumer, 2018): the SSNE GA evolves ``n`` actors, DDPG learns from all
    their experience, and the RL actor is copied into the population every ``sync_period``
    generations (Alg. 4 without SC).

    Args:
        config: a :class:`TrainConfig` (default: ``TrainConfig()``); ``algo`` is forced to
            ``"erl"``.

    Keyword Args:
        logger: a ``torchrl.record.loggers`` logger (``None``: no metric logger).
        run_dir: folder for ``progress.csv`` (``None``: no file).
        **overrides: any :class:`TrainConfig` field, e.g. ``env="Hopper-v5", frames=1e5``.

    Examples:
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=1_000, pop_size=3, trials=1,
        ...                            updates_per_frame=0.25, progress_bar=False)
        >>> trainer.train()
        >>> trainer.collected_frames >= 1_000
        True
    """
    cfg = _config(config, "erl", overrides)
    return _build(cfg, use_population=True, use_rl=True, logger=logger, run_dir=run_dir)


def make_ddpg_trainer(
    config: TrainConfig | None = None,
    *,
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
) -> HybridTrainer:
    """DDPG alone (the paper's RL baseline): one noisy episode per iteration, one update
    per frame, same agent and buffer as ERL. Arguments as in :func:`make_erl_trainer`."""
    cfg = _config(config, "ddpg", overrides)
    return _build(cfg, use_population=False, use_rl=True, logger=logger, run_dir=run_dir)


def make_ga_trainer(
    config: TrainConfig | None = None,
    *,
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
) -> HybridTrainer:
    """ERL's genetic algorithm alone (the paper's EA baseline): no critic, no buffer.
    Arguments as in :func:`make_erl_trainer`."""
    cfg = _config(config, "ga", overrides)
    return _build(cfg, use_population=True, use_rl=False, logger=logger, run_dir=run_dir)


def _attach_control(trainer: HybridTrainer, cfg: TrainConfig, control: str) -> HybridTrainer:
    """Attach GC (``"generation"``) or IC (``"individual"``) configured from ``cfg.sc``."""
    from torchrl_sc.control.controls import GenerationControl, IndividualControl

    common = dict(
        k=cfg.sc.k,
        min_real_buffer=cfg.sc.min_real_buffer,
        elite_protection=cfg.sc.elite_protection,
        track_accuracy=cfg.sc.track_accuracy,
        seed=cfg.seed + 11,
    )
    if control == "generation":
        trainer.control = GenerationControl(cfg.sc.x, **common)
    else:
        trainer.control = IndividualControl(
            cfg.sc.alpha, cfg.sc.sigma, candidates=cfg.sc.candidates or "rl", perturb=cfg.sc.perturb, **common
        )
    trainer.control.register(trainer)
    return trainer


def make_serl_trainer(
    config: TrainConfig | None = None,
    *,
    control: str = "individual",
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
) -> HybridTrainer:
    """SERL (Wang et al., 2022, Alg. 4): ERL with the Surrogate-assisted Controller.

    ``control="generation"`` attaches :class:`~torchrl_sc.control.GenerationControl`
    (SERL-G), ``"individual"`` attaches :class:`~torchrl_sc.control.IndividualControl`
    (SERL-I), configured from ``config.sc``. Other arguments as in :func:`make_erl_trainer`.
    """
    if control not in ("generation", "individual"):
        raise ValueError(f"control must be 'generation' or 'individual', got {control!r}")
    algo = "serl-g" if control == "generation" else "serl-i"
    cfg = _config(config, algo, overrides)
    trainer = _build(cfg, use_population=True, use_rl=True, logger=logger, run_dir=run_dir)
    return _attach_control(trainer, cfg, control)


def make_trainer(
    config: TrainConfig, *, logger: Any = None, run_dir: str | Path | None = None
) -> HybridTrainer:
    """The trainer for ``config.algo`` (any of :data:`~torchrl_sc.configs.train.ALGOS`)."""
    from torchrl_sc.trainers.cemrl import make_cem_trainer, make_cemrl_trainer, make_scemrl_trainer, make_td3_trainer
    from torchrl_sc.trainers.pderl import make_pderl_trainer, make_spderl_trainer

    plain = {
        "erl": make_erl_trainer,
        "ddpg": make_ddpg_trainer,
        "ga": make_ga_trainer,
        "pderl": make_pderl_trainer,
        "cemrl": make_cemrl_trainer,
        "td3": make_td3_trainer,
        "cem": make_cem_trainer,
    }
    with_control = {
        "serl": make_serl_trainer,
        "spderl": make_spderl_trainer,
        "scemrl": make_scemrl_trainer,
    }
    algo = config.algo
    if algo in plain:
        return plain[algo](config, logger=logger, run_dir=run_dir)
    base, _, kind = algo.rpartition("-")
    if base not in with_control or kind not in ("g", "i"):
        raise ValueError(f"unknown algo {algo!r}")
    control = "generation" if kind == "g" else "individual"
    return with_control[base](config, control=control, logger=logger, run_dir=run_dir)
