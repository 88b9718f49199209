"""Fitness of a population: the surrogate (:class:`CriticFitness`, Eq. 5), real episodes
(:class:`EpisodeFitness`), the champion of a real evaluation (:class:`ChampionRecord`) and
the rank correlation of the two (:func:`spearman`, Eq. 6).

The names load on first use (PEP 562), so ``torchrl_sc.fitness.rank`` does not import the
envs that :class:`EpisodeFitness` runs on.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_sc.lazy import lazy_names

if TYPE_CHECKING:
    from torchrl_sc.fitness.critic import CriticFitness, latest_indices, storage_column
    from torchrl_sc.fitness.episodes import EpisodeFitness
    from torchrl_sc.fitness.rank import rankdata, spearman
    from torchrl_sc.fitness.record import ChampionRecord

_ORIGIN = {
    "CriticFitness": "critic",
    "latest_indices": "critic",
    "storage_column": "critic",
    "EpisodeFitness": "episodes",
    "rankdata": "rank",
    "spearman": "rank",
    "ChampionRecord": "record",
}
__all__ = [
    "ChampionRecord",
    "CriticFitness",
    "EpisodeFitness",
    "latest_indices",
    "rankdata",
    "spearman",
    "storage_column",
]


__getattr__, __dir__ = lazy_names(__name__, {n: f"{__name__}.{m}" for n, m in _ORIGIN.items()}, __all__)
