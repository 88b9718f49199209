"""The hybrid trainers, assembled from one table: :data:`~torchrl_sc.configs.algorithms.ALGORITHMS`
says which family (ERL, PDERL, CEM-RL), which parts (population, RL agent) and which SC
control each ``algo`` has; the family (:data:`~torchrl_sc.trainers.families.FAMILIES`) says
how its agent, noise and evolution step are built and which hooks it adds;
:func:`make_trainer` validates the config once and assembles a
:class:`~torchrl_sc.trainers.hybrid.HybridTrainer` from the hooks every family shares. The named factories (:mod:`~torchrl_sc.trainers.factories`)
are one-liners over it: an S-variant is its family's factory with ``control=``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sc import backends
from torchrl_sc.checkpoint import CHECKPOINT_DIR
from torchrl_sc.collectors.population import PopulationCollector
from torchrl_sc.configs import checks
from torchrl_sc.configs.algorithms import ALGORITHMS, Algorithm, Control
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.control import GenerationControl, IndividualControl
from torchrl_sc.devices import TorchRNG, resolve_device
from torchrl_sc.envs.batched import check_env_id
from torchrl_sc.fitness.episodes import EpisodeFitness
from torchrl_sc.population import Population, make_actor
from torchrl_sc.trainers.checkpointing import CheckpointHook
from torchrl_sc.trainers.collector import GenerationClock
from torchrl_sc.trainers.export import export_models
from torchrl_sc.trainers.families import FAMILIES, Family
from torchrl_sc.trainers.hooks import EvolutionHook, LossCheckHook
from torchrl_sc.trainers.hybrid import HybridTrainer, PrefetchReplayBufferTrainer
from torchrl_sc.trainers.ranking import ExplorationHook, RankHook
from torchrl_sc.trainers.reporting import GenerationLogHook, TestEpisodesHook

__all__ = ["config_for", "make_control", "make_trainer", "select_backend"]


def config_for(config: TrainConfig | None, algo: str, overrides: dict[str, Any]) -> TrainConfig:
    """``config`` (default ``TrainConfig()``) for ``algo`` with ``overrides`` (validated by
    :func:`make_trainer`)."""
    return dataclasses.replace(config or TrainConfig(), algo=algo, **overrides)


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


def make_trainer(config: TrainConfig, *, logger: Any = None, run_dir: str | Path | None = None) -> HybridTrainer:
    """The trainer of ``config.algo`` (any key of :data:`~torchrl_sc.configs.algorithms.ALGORITHMS`).

    The config is validated once (:meth:`~torchrl_sc.configs.train.TrainConfig.validate`; a
    config validated before is not walked again) and its env's presets resolved; the parts
    are built inside :func:`~torchrl_sc.configs.checks.validated_by_config`, so their
    constructors do not check the values again.

    One generation's hooks, in the order they run: the ranking (``RankHook``:
    ``TensorDictSequential(control?, EpisodeFitness)`` over the population), the RL actor's
    exploration episode, the replay buffer, the family's hooks, the evolution step, then
    after the updates the RL sync (or CEM-RL's actor steps), test episodes, log, checkpoint.

    The trainer draws from generators of its own, all seeded from ``config.seed``
    (:attr:`~torchrl_sc.trainers.hybrid.HybridTrainer.rng`: initial weights, replay sampling,
    TD3's noise), never from torch's or NumPy's global RNG, which building and training it
    leave as they were.

    Args:
        config: the run's :class:`~torchrl_sc.configs.train.TrainConfig`.

    Keyword Args:
        logger: a ``torchrl.record.loggers`` logger (``None``: no metric logger).
        run_dir: folder for ``progress.csv``, ``checkpoints/`` and the exported models
            (``champion.pt`` ...: :func:`~torchrl_sc.trainers.export.export_models`, written with
            every checkpoint); ``None``: no files.

    Raises:
        ConfigError: the first bad value (one line), before anything is built.

    Examples:
        >>> cfg = TrainConfig(algo="serl-g", frames=100, pop_size=4, progress_bar=False)
        >>> type(make_trainer(cfg).control).__name__
        'GenerationControl'
        >>> make_trainer(TrainConfig(algo="ga", frames=100, pop_size=3, progress_bar=False)).agent is None
        True
    """
    cfg = config.validate().resolved()
    with checks.validated_by_config():
        return _assemble(cfg, logger, run_dir)


@dataclass
class _Parts:
    """What one algorithm's trainer is made of (``None`` where it has no such part)."""

    episodes: PopulationCollector
    tester: PopulationCollector
    population: Population | None = None
    agent: Any = None
    replay_buffer: TensorDictReplayBuffer | None = None
    memory: Any = None
    noise: Any = None

    @classmethod
    def of(cls, cfg: TrainConfig, spec: Algorithm, family: Family, rng: TorchRNG) -> _Parts:
        obs_dim, action_dim = check_env_id(cfg.env)
        device = rng.device
        parts = cls(
            PopulationCollector(cfg.env, seed=cfg.seed, device=device),
            PopulationCollector(cfg.env, seed=cfg.seed + 1_000_003, device=device),
        )
        if spec.population:
            parts.population = Population.from_factory(
                lambda: make_actor(obs_dim, action_dim, layer_norm=cfg.layer_norm),
                cfg.pop_size,
                device=device,
                generator=rng.cpu,
            )
        if spec.rl:
            parts.agent = family.make_agent(cfg, obs_dim, action_dim, rng)
            # no buffer-level batch size: every sample names its own (update batches, CEM-RL's
            # actor-step states), so TorchRL does not warn about conflicting sizes
            parts.replay_buffer = TensorDictReplayBuffer(
                storage=LazyTensorStorage(cfg.buffer_size, device=device), generator=rng.device_generator
            )
        if parts.population is not None:
            parts.memory = family.add_memory(cfg, parts.population, parts.agent, obs_dim, device)
        if parts.explores(family):  # its noise is drawn on the CPU
            parts.noise = family.make_noise(cfg, action_dim, torch.Generator().manual_seed(cfg.seed + 7))
        return parts

    def explores(self, family: Family) -> bool:
        """The RL actor explores in ERL / PDERL and alone (DDPG, TD3)."""
        return self.agent is not None and (family.rl_explores or self.population is None)


def _assemble(cfg: TrainConfig, logger: Any, run_dir: str | Path | None) -> HybridTrainer:
    """:func:`make_trainer`'s assembly of a validated, resolved ``cfg``."""
    spec = ALGORITHMS[cfg.algo]
    family = FAMILIES[spec.family]
    select_backend(cfg.backend, kernels=cfg.native_kernels)
    torch.set_num_threads(cfg.threads)
    # one device for every tensor built here; the envs stay on the CPU and the collectors
    # move each step's observations to it and the actions back
    device = resolve_device(cfg.device)
    # the run's own random streams, never torch's global RNG: the initial weights, the
    # replay sampling and TD3's noise draw from rng; the controls, the evolution, the
    # exploration noise and the envs have generators of their own, seeded from cfg.seed too
    rng = TorchRNG(cfg.seed, device)
    parts = _Parts.of(cfg, spec, family, rng)
    agent = parts.agent
    trainer = HybridTrainer(
        config=cfg,
        population=parts.population,
        agent=agent,
        run_dir=run_dir,
        collector=GenerationClock(parts.episodes),
        total_frames=cfg.frames,
        loss_module=agent.loss if agent is not None else None,
        optimization_stepper=family.make_stepper(cfg, agent, parts.population) if agent is not None else None,
        replay_buffer=parts.replay_buffer,
        updates_per_frame=cfg.updates_per_frame,
        learning_starts=cfg.learning_starts,
        logger=logger,
        progress_bar=cfg.progress_bar,
        rng=rng,
    )
    _register_generation(trainer, cfg, spec, family, parts, device)
    return trainer


def _register_generation(
    trainer: HybridTrainer, cfg: TrainConfig, spec: Algorithm, family: Family, parts: _Parts, device: torch.device
) -> None:
    """One generation's hooks, in the order :func:`make_trainer` lists them."""
    population, agent, explores = parts.population, parts.agent, parts.explores(family)
    # --- the generation's episodes: the population's ranking, then the RL actor's (ERL's order)
    if population is not None:
        RankHook(population, EpisodeFitness(parts.episodes, population, trials=cfg.trials or 1)).register(trainer)
    if explores:
        ExplorationHook(parts.episodes, agent.actor, noise=parts.noise).register(trainer)
    if parts.replay_buffer is not None:
        assert cfg.batch_size is not None  # resolved
        rb_hook = PrefetchReplayBufferTrainer(parts.replay_buffer, batch_size=cfg.batch_size)
        trainer.register_op("batch_process", rb_hook.extend)
        trainer.register_op("process_optim_batch", rb_hook.sample)
        trainer.register_module("replay_buffer", rb_hook)
        family.agent_hooks(trainer, agent)
    if agent is not None:  # a NaN / inf RL loss stops the run before the RL sync
        LossCheckHook().register(trainer)
    mean_policy = None
    if population is not None:
        algorithm = family.make_evolution(
            cfg, population, agent, torch.Generator(device=device).manual_seed(cfg.seed + 3)
        )
        family.extra_hooks(trainer, cfg, population, agent, parts.memory, before=True)
        EvolutionHook(population, algorithm).register(trainer)
        family.extra_hooks(trainer, cfg, population, agent, parts.memory, before=False)
        mean_policy = family.mean_policy(algorithm, population)
    test_hook = TestEpisodesHook(
        parts.tester,
        rl_actor=agent.actor if explores else None,
        episodes=cfg.test_episodes,
        every=cfg.eval_every,
        mean_policy=mean_policy,
    )
    test_hook.register(trainer)
    trainer.register_op("shutdown", parts.tester.shutdown)  # the episodes' collector is the clock's
    csv_path = trainer.run_dir / "progress.csv" if trainer.run_dir is not None else None
    GenerationLogHook(csv_path=csv_path, test_hook=test_hook).register(trainer)
    if spec.control is not None:
        make_control(cfg, spec.control).register(trainer)
    if trainer.run_dir is not None:  # last post_steps_log op: the generation is complete
        # each checkpoint also exports champion.pt, rl_actor.pt ... (the models of that state)
        CheckpointHook(trainer.run_dir / CHECKPOINT_DIR, every=cfg.checkpoint_every, after_save=export_models).register(
            trainer
        )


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
