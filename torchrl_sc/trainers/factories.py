"""The named trainer factories: one line each over :func:`~torchrl_sc.trainers.build.make_trainer`.

An S-variant is its family's factory with ``control=``: ``make_erl_trainer(control="generation")``
is SERL-G, ``make_pderl_trainer(control="individual")`` SPDERL-I, and so on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torchrl_sc.configs.algorithms import Control, Family, variant
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.trainers.build import config_for, make_trainer
from torchrl_sc.trainers.hybrid import HybridTrainer

__all__ = [
    "make_cem_trainer",
    "make_cemrl_trainer",
    "make_ddpg_trainer",
    "make_erl_trainer",
    "make_ga_trainer",
    "make_pderl_trainer",
    "make_td3_trainer",
]


def _hybrid(family: Family, config, control, logger, run_dir, overrides) -> HybridTrainer:
    algo = variant(family, control)  # the table's entry for the family with that control
    return make_trainer(config_for(config, algo, overrides), logger=logger, run_dir=run_dir)


def make_erl_trainer(
    config: TrainConfig | None = None,
    *,
    control: Control | None = None,
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
) -> HybridTrainer:
    """ERL (Khadka & Tumer, 2018): the SSNE GA evolves ``n`` actors, DDPG learns from all
    their experience, and the RL actor is copied into the population every ``sync_period``
    generations (Alg. 4 without SC). With ``control``: SERL-G / SERL-I (Wang et al., 2022).

    Args:
        config: a :class:`~torchrl_sc.configs.train.TrainConfig` (default:
            ``TrainConfig()``); its ``algo`` is set from ``control``.

    Keyword Args:
        control: ``None`` (the plain hybrid), ``"generation"`` (GC, Alg. 2) or
            ``"individual"`` (IC, Alg. 3), configured from ``config.sc``.
        logger: a ``torchrl.record.loggers`` logger (``None``: no metric logger).
        run_dir: folder for ``progress.csv`` (``None``: no file).
        **overrides: any :class:`~torchrl_sc.configs.train.TrainConfig` field, e.g.
            ``env="Hopper-v5", frames=100_000``.

    Examples:
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=1_000, pop_size=3, trials=1,
        ...                            updates_per_frame=0.25, progress_bar=False)
        >>> trainer.train()
        >>> trainer.collected_frames >= 1_000
        True
        >>> make_erl_trainer(env="Hopper-v5", pop_size=3, progress_bar=False, control="individual").config.algo
        'serl-i'
    """
    return _hybrid("erl", config, control, logger, run_dir, overrides)


def make_pderl_trainer(
    config: TrainConfig | None = None,
    *,
    control: Control | None = None,
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
) -> HybridTrainer:
    """PDERL (Bodnar et al., 2020): ERL's loop with distillation crossover, proximal
    mutation and genetic memories (Table 2 PDERL rows, Table 3 PDERL column). With
    ``control``: SPDERL-G / SPDERL-I (Wang et al., 2022, Section 5). Arguments as in
    :func:`make_erl_trainer`.

    Examples:
        >>> trainer = make_pderl_trainer(env="Hopper-v5", frames=600, pop_size=4, trials=1,
        ...     learning_starts=0, batch_size=32, updates_per_frame=0.25, progress_bar=False)
        >>> trainer.train()
        >>> int(trainer.population.memory.count.max()) > 0
        True
    """
    return _hybrid("pderl", config, control, logger, run_dir, overrides)


def make_cemrl_trainer(
    config: TrainConfig | None = None,
    *,
    control: Control | None = None,
    logger: Any = None,
    run_dir: str | Path | None = None,
    **overrides: Any,
) -> HybridTrainer:
    """CEM-RL (Pourchot & Sigaud, 2019): sep-CEM over the actors' flat parameters, a TD3
    critic trained on every transition, and TD3 actor steps for half the population each
    generation (``cem.grad_actors``); defaults: CEM-RL's ``es_grad.py``. With ``control``:
    SCEM-RL-G / SCEM-RL-I (Wang et al., 2022, Appendix D): GC's surrogate ranking drives
    the CEM update, IC's candidates are samples of the CEM distribution by default.
    Arguments as in :func:`make_erl_trainer`.

    Examples:
        >>> trainer = make_cemrl_trainer(env="Hopper-v5", frames=600, pop_size=4,
        ...     learning_starts=0, batch_size=32, updates_per_frame=0.25, progress_bar=False)
        >>> trainer.train()
        >>> trainer.cem_actor_steps.actor_steps > 0
        True
    """
    return _hybrid("cem", config, control, logger, run_dir, overrides)


def make_ddpg_trainer(
    config: TrainConfig | None = None, *, logger: Any = None, run_dir: str | Path | None = None, **overrides: Any
) -> HybridTrainer:
    """DDPG alone (the paper's RL baseline): one noisy episode per iteration, one update
    per frame, ERL's agent and buffer. Arguments as in :func:`make_erl_trainer`.

    Examples:
        >>> trainer = make_ddpg_trainer(env="Hopper-v5", frames=100, progress_bar=False)
        >>> trainer.population is None, trainer.agent is not None
        (True, True)
    """
    return make_trainer(config_for(config, "ddpg", overrides), logger=logger, run_dir=run_dir)


def make_ga_trainer(
    config: TrainConfig | None = None, *, logger: Any = None, run_dir: str | Path | None = None, **overrides: Any
) -> HybridTrainer:
    """ERL's genetic algorithm alone (the paper's EA baseline): no critic, no buffer.
    Arguments as in :func:`make_erl_trainer`.

    Examples:
        >>> trainer = make_ga_trainer(env="Hopper-v5", frames=100, pop_size=4, progress_bar=False)
        >>> trainer.agent is None, trainer.replay_buffer is None, len(trainer.population)
        (True, True, 4)
    """
    return make_trainer(config_for(config, "ga", overrides), logger=logger, run_dir=run_dir)


def make_td3_trainer(
    config: TrainConfig | None = None, *, logger: Any = None, run_dir: str | Path | None = None, **overrides: Any
) -> HybridTrainer:
    """TD3 alone (CEM-RL's RL baseline): Gaussian exploration (``td3.explore_sigma``), one
    update per frame, delayed policy and target updates. Arguments as in
    :func:`make_erl_trainer`.

    Examples:
        >>> make_td3_trainer(env="Hopper-v5", frames=100, progress_bar=False).config.batch_size  # CEM-RL's
        100
    """
    return make_trainer(config_for(config, "td3", overrides), logger=logger, run_dir=run_dir)


def make_cem_trainer(
    config: TrainConfig | None = None, *, logger: Any = None, run_dir: str | Path | None = None, **overrides: Any
) -> HybridTrainer:
    """sep-CEM alone (CEM-RL's EA baseline): no critic, no buffer. Arguments as in
    :func:`make_erl_trainer`.

    Examples:
        >>> make_cem_trainer(env="Hopper-v5", frames=100, pop_size=4, progress_bar=False).agent is None
        True
    """
    return make_trainer(config_for(config, "cem", overrides), logger=logger, run_dir=run_dir)
