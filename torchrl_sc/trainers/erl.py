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
from torchrl.trainers import ReplayBufferTrainer

from torchrl_sc.agents.ddpg import DDPGAgent
from torchrl_sc.collectors.population import OUNoise, PopulationCollector
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.envs.batched import check_env_id
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm
from torchrl_sc.population import Population, make_actor
from torchrl_sc.trainers.hybrid import (
    EvolutionHook,
    GenerationCollector,
    GenerationLogHook,
    GenerationState,
    HybridTrainer,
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
) -> HybridTrainer:
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    obs_dim, action_dim = check_env_id(cfg.env)
    state = GenerationState()
    evaluator = PopulationCollector(cfg.env, seed=cfg.seed)
    tester = PopulationCollector(cfg.env, seed=cfg.seed + 1_000_003)

    population = None
    if use_population:
        population = Population.from_factory(
            lambda: make_actor(obs_dim, action_dim, layer_norm=cfg.layer_norm), cfg.pop_size
        )
    agent = None
    replay_buffer = None
    if use_rl:
        agent = DDPGAgent(
            obs_dim,
            action_dim,
            actor_lr=cfg.actor_lr,
            critic_lr=cfg.critic_lr,
            gamma=cfg.gamma,
            tau=cfg.tau,
            layer_norm=cfg.layer_norm,
        )
        replay_buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size
        )
    noise_gen = torch.Generator().manual_seed(cfg.seed + 7)
    collector = GenerationCollector(
        state,
        evaluator,
        population=population,
        trials=cfg.trials or 1,
        rl_actor=agent.actor if agent is not None else None,
        noise=OUNoise(action_dim, generator=noise_gen) if agent is not None else None,
    )
    trainer = HybridTrainer(
        collector=collector,
        total_frames=cfg.frames,
        state=state,
        loss_module=agent.loss if agent is not None else None,
        optimization_stepper=agent.stepper if agent is not None else None,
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

    # --- hooks, in the order they run within a stage
    if replay_buffer is not None:
        rb_hook = ReplayBufferTrainer(replay_buffer, batch_size=cfg.batch_size)
        trainer.register_op("batch_process", rb_hook.extend)
        trainer.register_op("process_optim_batch", rb_hook.sample)
        trainer.register_module("replay_buffer", rb_hook)
        assert agent is not None
        trainer.register_op("post_optim", agent.target_updater.step)
    if population is not None:
        ga = ERLGeneticAlgorithm(
            cfg.pop_size,
            cfg.elite_fraction,  # type: ignore[arg-type]
            mutation_prob=cfg.mutation_prob,
            generator=torch.Generator().manual_seed(cfg.seed + 3),
        )
        trainer.evolution = EvolutionHook(state, population, ga)
        trainer.evolution.register(trainer)
        if agent is not None:
            trainer.rl_sync = RLSyncHook(state, population, agent.actor, cfg.sync_period or 1)
            trainer.rl_sync.register(trainer)
    trainer.test_hook = TestEpisodesHook(
        state,
        tester,
        rl_actor=agent.actor if agent is not None else None,
        episodes=cfg.test_episodes,
        every=cfg.eval_every,
    )
    trainer.test_hook.register(trainer)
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
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=2_000, pop_size=3, trials=1,
        ...                            progress_bar=False)
        >>> trainer.train()
        >>> trainer.collected_frames >= 2_000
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
    from torchrl_sc.control.controls import GenerationControl, IndividualControl

    if control not in ("generation", "individual"):
        raise ValueError(f"control must be 'generation' or 'individual', got {control!r}")
    algo = "serl-g" if control == "generation" else "serl-i"
    cfg = _config(config, algo, overrides)
    trainer = _build(cfg, use_population=True, use_rl=True, logger=logger, run_dir=run_dir)
    common = dict(k=cfg.sc.k, min_real_buffer=cfg.sc.min_real_buffer, elite_protection=cfg.sc.elite_protection, seed=cfg.seed + 11)
    if control == "generation":
        trainer.control = GenerationControl(cfg.sc.x, **common)
    else:
        trainer.control = IndividualControl(cfg.sc.alpha, cfg.sc.sigma, candidates=cfg.sc.candidates or "rl", **common)
    trainer.control.register(trainer)
    return trainer


_FACTORIES = {"erl": make_erl_trainer, "ddpg": make_ddpg_trainer, "ga": make_ga_trainer}


def make_trainer(
    config: TrainConfig, *, logger: Any = None, run_dir: str | Path | None = None
) -> HybridTrainer:
    """The trainer for ``config.algo``."""
    if config.algo in ("serl-g", "serl-i"):
        control = "generation" if config.algo == "serl-g" else "individual"
        return make_serl_trainer(config, control=control, logger=logger, run_dir=run_dir)
    return _FACTORIES[config.algo](config, logger=logger, run_dir=run_dir)
