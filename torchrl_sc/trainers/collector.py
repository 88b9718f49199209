"""The library trainers' collector: a generation clock.

TorchRL's :class:`~torchrl.trainers.Trainer` iterates a collector and hands each batch to
its ``batch_process`` hooks. In the library's trainers a generation's episodes come from
hooks, in ERL's order: the population's ranking
(:class:`~torchrl_sc.trainers.ranking.RankHook`), then the RL actor's exploration
(:class:`~torchrl_sc.trainers.ranking.ExplorationHook`), on one batched env. The collector
therefore only marks generations: each iteration yields an empty batch that those hooks
fill, so TorchRL counts exactly the frames they collected. On a user's plain TorchRL
trainer, TorchRL's own collector takes its place (running the RL actor) and the same
:class:`~torchrl_sc.trainers.ranking.RankHook` appends the population's episodes.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from tensordict import TensorDict, TensorDictBase

from torchrl_sc.collectors.population import PopulationCollector

__all__ = ["GenerationClock"]


class GenerationClock:
    """Each iteration is one generation: an empty batch for the generation's hooks to fill.

    Attributes:
        generation: generations begun so far.

    Args:
        collector: the :class:`~torchrl_sc.collectors.population.PopulationCollector` the
            hooks run their episodes on (shut down with the trainer).

    Examples:
        >>> from torchrl_sc import PopulationCollector
        >>> clock = GenerationClock(PopulationCollector("Hopper-v5", seed=0))
        >>> next(iter(clock)).batch_size, clock.generation
        (torch.Size([0]), 1)
    """

    init_random_frames = 0  # read by torchrl's Trainer

    def __init__(self, collector: PopulationCollector) -> None:
        self.collector = collector
        self.generation = 0

    def __iter__(self) -> Iterator[TensorDictBase]:
        while True:
            self.generation += 1
            yield TensorDict(batch_size=[0])

    def set_seed(self, seed: int | None, static_seed: bool = False) -> int | None:
        return seed

    def shutdown(self) -> None:
        self.collector.shutdown()

    def state_dict(self) -> dict[str, Any]:
        """The generation count (the episodes' collector is saved by the hooks that run it)."""
        return {"generation": self.generation}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generation = int(state_dict["generation"])
