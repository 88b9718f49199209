"""The trainer side of :mod:`torchrl_sc.export`: write a
:class:`~torchrl_sc.trainers.hybrid.HybridTrainer`'s models into its run folder.

:func:`export_models` is the one function that does it (the end of a run calls it through
:class:`ExportHook`; a checkpoint can call it too): ``champion.pt`` / ``.json``,
``rl_actor.pt`` / ``.json`` and, for the CEM family, ``cem_mean.pt`` / ``.json``, each
loadable with :func:`torchrl_sc.export.load_actor` from the folder alone.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.export import MODEL_FILES, save_actor, save_population_member

__all__ = ["ExportHook", "export_models"]


def export_models(trainer: Any, run_dir: str | os.PathLike | None = None) -> dict[str, Path]:
    """Export the models of a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer` into
    ``run_dir`` (default ``trainer.run_dir``); return ``{actor name: weights path}``.

    * ``champion.pt``: the best individual of the latest real evaluation
      (the ranking's :class:`~torchrl_sc.fitness.record.ChampionRecord`); for RL alone (DDPG,
      TD3) the RL actor, which is that run's champion;
    * ``rl_actor.pt``: the RL agent's actor, when there is one;
    * ``cem_mean.pt``: the search distribution's mean (CEM family).

    Nothing is written for a model that does not exist yet (no real evaluation so far).
    Each file's metadata has the algorithm, seed, generation and frames; the champion's
    also its real fitness and generation.

    Args:
        trainer: a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer`.
        run_dir: an existing folder (default ``trainer.run_dir``).

    Examples:
        >>> import tempfile
        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> trainer.train()
        >>> sorted(export_models(trainer, tempfile.mkdtemp()))
        ['champion', 'rl']
    """
    folder = Path(run_dir) if run_dir is not None else getattr(trainer, "run_dir", None)
    if folder is None:
        raise ValueError("run_dir: the trainer has no run_dir; pass one")
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"run_dir: folder {str(folder)!r} does not exist")
    cfg = getattr(trainer, "config", None)
    env = getattr(cfg, "env", None)
    ranking = trainer.ranking
    record = ranking.record if ranking is not None else None
    common = {
        "algo": getattr(cfg, "algo", None),
        "seed": getattr(cfg, "seed", None),
        "generation": int(trainer.generation),
        "frames": int(trainer.collected_frames),
    }
    written: dict[str, Path] = {}
    agent = getattr(trainer, "agent", None)
    population = getattr(trainer, "population", None)
    if record is not None and record.champion is not None:
        meta = {
            **common,
            "source": "champion",
            "fitness": record.fitness,
            "champion_generation": record.generation,
        }
        written["champion"] = save_population_member(
            folder / MODEL_FILES["champion"], record.champion, 0, env=env, metadata=meta
        )
    elif agent is not None and population is None:
        written["champion"] = save_actor(
            folder / MODEL_FILES["champion"], agent.actor, env=env, metadata={**common, "source": "rl_actor"}
        )
    if agent is not None:
        written["rl"] = save_actor(
            folder / MODEL_FILES["rl"], agent.actor, env=env, metadata={**common, "source": "rl_actor"}
        )
    algorithm = getattr(getattr(trainer, "evolution", None), "algorithm", None)
    if population is not None and hasattr(algorithm, "mean_population"):
        mean = algorithm.mean_population(population)
        written["mean"] = save_population_member(
            folder / MODEL_FILES["mean"], mean, 0, env=env, metadata={**common, "source": "cem_mean"}
        )
    return written


class ExportHook(TrainerHookBase):
    """``post_steps_log``: :func:`export_models` when the run ends (the generation that
    reaches the frame budget, or a stop), and every ``every`` generations if given.

    Args:
        run_dir: the folder (default: the trainer's ``run_dir``).

    Keyword Args:
        every: also export every ``every`` generations (``None``: only at the end).

    Examples:
        >>> import tempfile
        >>> from torchrl_sc import make_ga_trainer
        >>> folder = tempfile.mkdtemp()
        >>> trainer = make_ga_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> ExportHook(folder).register(trainer)
        >>> trainer.train()
        >>> sorted(p.name for p in Path(folder).iterdir())
        ['champion.json', 'champion.pt']
    """

    def __init__(self, run_dir: str | os.PathLike | None = None, *, every: int | None = None) -> None:
        if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 1):
            raise ValueError(f"every: must be an integer >= 1 or None, got {every!r}")
        self.run_dir = run_dir
        self.every = every
        self.trainer: Any = None
        self.written: dict[str, Path] = {}

    def __call__(self, batch: TensorDictBase | None = None) -> None:
        trainer = self.trainer
        ended = trainer.collected_frames >= trainer.total_frames or bool(getattr(trainer, "_stop_training", False))
        periodic = self.every is not None and trainer.generation % self.every == 0
        if ended or periodic:
            self.written = export_models(trainer, self.run_dir)

    def register(self, trainer: Trainer, name: str = "export_models") -> None:
        if not isinstance(getattr(trainer, "generation", None), int):
            raise ValueError("ExportHook needs a HybridTrainer (it reads its generation, ranking, agent, population)")
        if self.run_dir is None and getattr(trainer, "run_dir", None) is None:
            raise ValueError("run_dir: the trainer has no run_dir; pass one to ExportHook")
        self.trainer = trainer
        trainer.register_op("post_steps_log", self)

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return None
