"""One generation's ranking, and the RL actor's exploration episodes, as trainer hooks.

:class:`RankHook` ranks the population once per generation with one module,
``TensorDictSequential(control?, EpisodeFitness)``: the population TensorDict ``[n]``
(``"params"``) comes out with ``"fitness"``, ``"real"`` and, with a control,
``"surrogate_fitness"`` (IC also ``"candidate"`` / ``"pool_index"``). Every later hook (the
evolution step, the RL sync, the test episodes, the log) reads that TensorDict,
:attr:`RankHook.td`, and the champion record, :attr:`RankHook.record`. It runs at
``batch_process`` and appends the real episodes' transitions to the generation's batch, on
the library's trainers and on a user's plain TorchRL ``Trainer`` alike.

:class:`ExplorationHook` runs the RL actor's noisy exploration episodes on the same batched
env after the ranking (ERL's order) and appends them too: the library trainers' RL data. On
a plain TorchRL trainer, TorchRL's collector runs the RL actor instead.
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.trainers import ReplayBufferTrainer, Trainer, TrainerHookBase

from torchrl_sc.collectors.noise import GaussianNoise, OUNoise
from torchrl_sc.collectors.population import EvaluationResult, PopulationCollector
from torchrl_sc.control.base import SurrogateControl, population_td
from torchrl_sc.fitness.episodes import EpisodeFitness
from torchrl_sc.fitness.record import ChampionRecord
from torchrl_sc.modules import registered_module
from torchrl_sc.population import Population

__all__ = ["ExplorationHook", "RankHook", "append_transitions", "ranking_of"]


def append_transitions(
    batch: TensorDictBase, transitions: TensorDictBase | None, keys: list | None = None
) -> TensorDictBase:
    """One generation's batch: a collector's ``batch`` (flattened) followed by
    ``transitions``, on ``keys`` (default: the entries both have), in ``batch``'s dtypes
    and without dim names, so that every generation's batch has the layout the replay
    buffer's storage took from the first one. A ``batch`` without entries (the library
    trainers' generation clock) is replaced by ``transitions``.

    Examples:
        >>> from tensordict import TensorDict
        >>> rl = TensorDict(observation=torch.zeros(2, 3, 11), batch_size=[2, 3])
        >>> pop = TensorDict(observation=torch.ones(5, 11), individual=torch.zeros(5), batch_size=[5])
        >>> append_transitions(rl, pop).batch_size
        torch.Size([11])
    """
    if transitions is not None and not batch.keys():
        return transitions
    flat = batch.reshape(-1)
    if keys is None:
        if transitions is None:
            raise ValueError("keys: needed when there are no transitions to take them from")
        keys = [k for k in flat.keys(True, True) if k in transitions.keys(True, True)]
    if not keys:
        raise ValueError("the collector's batch and the population's transitions share no entries")
    parts = [flat.select(*keys)]
    if transitions is not None and transitions.numel():
        ours = transitions.select(*keys)
        for key in keys:
            ours.set(key, ours.get(key).to(flat.get(key).dtype).reshape(-1, *flat.get(key).shape[1:]))
        parts.append(ours)
    out = torch.cat(parts, 0) if len(parts) > 1 else parts[0].clone()
    out.names = None
    return out


def _registered_replay_extend(trainer: Trainer) -> bool:
    """Whether a TorchRL ``ReplayBufferTrainer.extend`` is already a ``batch_process`` op
    (reads TorchRL's op list: there is no public accessor)."""
    ops = getattr(trainer, "_batch_process_ops", [])
    # TorchRL wraps each op in a timing closure that keeps the op as ``__wrapped__``
    return any(
        isinstance(getattr(getattr(op, "__wrapped__", op), "__self__", None), ReplayBufferTrainer) for op, _ in ops
    )


def ranking_of(trainer: Any) -> RankHook | None:
    """``trainer``'s :class:`RankHook` (found among its registered modules), or ``None``."""
    return registered_module(trainer, lambda m: isinstance(m, RankHook))


class RankHook(TrainerHookBase):
    """``batch_process``, first: rank this generation's population.

    The population TensorDict (:func:`~torchrl_sc.control.base.population_td`) goes
    through :attr:`rank`, ``TensorDictSequential(control?, episodes)``: the control (GC,
    Alg. 2; IC, Alg. 3) decides or preselects and marks what is evaluated for real, and
    :class:`~torchrl_sc.fitness.episodes.EpisodeFitness` runs those episodes. Then:

    - IC's preselected individuals (parameters and genetic memories) replace the
      population's;
    - a real generation makes the champion (:attr:`record`, a copy of its best);
    - the control books the generation (``sc/*`` metrics: surrogate share, frames saved,
      Spearman accuracy of ``"surrogate_fitness"`` against the real fitness, Eq. 6);
    - the real episodes' transitions are appended to the batch (so TorchRL counts them as
      frames and a replay buffer's ``extend``, registered after, stores them).

    Args:
        population: the population.
        episodes: the real fitness (its collector runs the episodes).

    Keyword Args:
        control: an SC control (or attach one later: ``control.register(trainer)``).

    Attributes:
        td: this generation's ranked population TensorDict ``[n]`` (``None`` before).
        record: the :class:`~torchrl_sc.fitness.record.ChampionRecord`.
        generation: generations ranked so far.
        frames: training frames of this generation's real episodes.
        metrics: this generation's ``sc/*`` metrics.
        timings: accumulated seconds: ``env`` (episodes), ``surrogate`` (the control's own
            surrogate work), ``accuracy`` (surrogate work done only to track accuracy).

    Examples:
        >>> from torchrl_sc import PopulationCollector, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), 3)
        >>> hook = RankHook(pop, EpisodeFitness(PopulationCollector("Hopper-v5", seed=0), pop))
        >>> transitions = hook.step()  # no control: real episodes
        >>> bool(hook.td["real"].all()), hook.record.fitness == float(hook.td["fitness"].max())
        (True, True)
    """

    def __init__(self, population: Population, episodes: EpisodeFitness, *, control: SurrogateControl | None = None):
        if not isinstance(episodes, EpisodeFitness):
            raise TypeError(f"episodes: must be an EpisodeFitness, got {type(episodes).__name__}")
        if episodes.template is None:
            episodes.set_actor(population)
        self.population = population
        self.episodes = episodes
        self.record = ChampionRecord()
        self.control: SurrogateControl | None = None
        self.rank = TensorDictSequential(episodes)
        self.td: TensorDictBase | None = None
        self.generation = 0
        self.frames = 0
        self.metrics: dict[str, float] = {}
        self.timings: dict[str, float] = defaultdict(float)
        self._keys: list | None = None  # the entries a generation's batch keeps (set by the first)
        self._empty: TensorDictBase | None = None  # a 0-row batch of that layout
        if control is not None:
            self.set_control(control)

    @property
    def collector(self) -> PopulationCollector:
        """The collector running the population's episodes."""
        return self.episodes.collector

    @property
    def last_evaluation(self) -> EvaluationResult | None:
        """This generation's real episodes (``None`` when the surrogate ranked it)."""
        return self.episodes.last_result if self.frames else None

    def set_control(self, control: SurrogateControl) -> None:
        """Rank through ``control`` from now on (``control.register(trainer)`` calls this)."""
        if not isinstance(control, SurrogateControl):
            raise TypeError(
                f"control: must be a SurrogateControl (GenerationControl, IndividualControl), got {type(control).__name__}"
            )
        if self.control is not None:
            raise RuntimeError("this trainer already has a surrogate control attached")
        if control.template is None:
            control.set_actor(self.population)
        control.record = self.record
        self.control = control
        self.rank = TensorDictSequential(control, self.episodes)

    def step(self) -> TensorDictBase | None:
        """Rank one generation; returns its real episodes' transitions (``None`` for a
        surrogate generation)."""
        self.generation += 1
        self.metrics = {}
        control = self.control
        spent = (control.eval_time, control.accuracy_time) if control is not None else (0.0, 0.0)
        t0 = time.perf_counter()
        td = self.rank(population_td(self.population))
        elapsed = time.perf_counter() - t0
        real = bool(td.get("real").all())
        self.frames = self.episodes.last_result.frames if real and self.episodes.last_result is not None else 0
        if control is not None:
            surrogate, accuracy = control.eval_time - spent[0], control.accuracy_time - spent[1]
            self.timings["surrogate"] += surrogate
            self.timings["accuracy"] += accuracy
            elapsed -= surrogate + accuracy
            preselection = getattr(control, "last_preselection", None)
            if "pool_index" in td.keys() and preselection is not None and not preselection.fallback:
                self.population.assign(preselection.population)  # parameters and genetic memories
        self.timings["env"] += elapsed
        if real:
            self.record.update(self.population, td.get("fitness"), generation=self.generation)
        if control is not None:
            control.count_frames(real, self.frames)
            if "candidate" in td.keys():
                self.metrics["sc/kept_candidates"] = int(td.get("candidate").sum())
            if real and control.track_accuracy and "surrogate_fitness" in td.keys():
                control.track_into(self.metrics, td.get("surrogate_fitness"), td.get("fitness"))
            self.metrics.update(control.metrics(not real))
        self.td = td
        return self.episodes.last_result.transitions if self.frames else None

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        transitions = self.step()
        if self._keys is None and transitions is not None:
            self._keys = [k for k in transitions.keys(True, True)]
            if batch.keys():
                self._keys = [k for k in batch.keys(True, True) if k in transitions.keys(True, True)]
        if transitions is None and not batch.keys():
            # a surrogate generation of a trainer without RL exploration (SCEM-RL-G) collects
            # nothing: an empty batch of the usual layout, with TorchRL's collector mask (also
            # empty) so that its loop counts 0 frames (a TensorDict's numel() is at least 1)
            if self._empty is None:
                raise RuntimeError("the first generation must be evaluated for real")
            return self._empty.clone().set(("collector", "mask"), torch.zeros(0, dtype=torch.bool))
        out = append_transitions(batch, transitions, self._keys)
        if self._empty is None:
            self._empty = out[:0].clone()
        return out

    def register(self, trainer: Trainer, name: str = "ranking") -> None:
        if ranking_of(trainer) is not None:
            raise RuntimeError("RankHook.register: this trainer already ranks a population")
        if _registered_replay_extend(trainer):
            raise RuntimeError(
                "RankHook.register: register it before the replay buffer's extend, "
                "so the population's transitions are stored"
            )
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "generation": self.generation,
            "record": self.record.state_dict(),
            "timings": dict(self.timings),
            "population": self.population.state_dict(),
            "collector": self.collector.state_dict(),
        }
        if self.control is not None:
            out["control"] = self.control.state_dict()
        if self._empty is not None:  # the batch layout, for frame-less generations
            out["empty"] = self._empty.to_dict()
            out["keys"] = list(self._keys or [])
        return out

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generation = int(state_dict["generation"])
        self.record.load_state_dict(state_dict["record"], population=self.population)
        self.timings.clear()
        self.timings.update(state_dict["timings"])
        self.population.load_state_dict(state_dict["population"])
        self.collector.load_state_dict(state_dict["collector"])
        if self.control is not None:
            self.control.load_state_dict(state_dict["control"])
        if state_dict.get("empty") is not None:
            self._empty = TensorDict(state_dict["empty"], batch_size=[0])
            self._keys = list(state_dict["keys"])


class ExplorationHook(TrainerHookBase):
    """``batch_process``, after the ranking: the RL actor's noisy exploration episode (one
    per generation, as in ERL), appended to the generation's batch.

    They run on the collector of the population's episodes, after them, as in ERL (the
    RL actor's episode follows the population's evaluation; the exploration noise draws one
    row per env slot, so the order is part of a seeded run's numbers).

    Args:
        collector: the :class:`~torchrl_sc.collectors.population.PopulationCollector`.
        actor: the RL actor.

    Keyword Args:
        noise: the exploration noise (OU for DDPG, Gaussian for TD3).

    Attributes:
        last_rollout: this generation's episode; frames: its frames;
        explore_return: its return; timings: ``env`` seconds.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sc import PopulationCollector, make_actor
        >>> hook = ExplorationHook(PopulationCollector("Hopper-v5", seed=0), make_actor(11, 3))
        >>> batch = hook(TensorDict(batch_size=[0]))
        >>> batch.numel() == hook.frames > 0
        True
    """

    def __init__(
        self,
        collector: PopulationCollector,
        actor: TensorDictModule,
        *,
        noise: OUNoise | GaussianNoise | None = None,
    ) -> None:
        self.collector = collector
        self.actor = actor
        self.noise = noise
        self.last_rollout: EvaluationResult | None = None
        self.frames = 0
        self.explore_return: float | None = None
        self.timings: dict[str, float] = defaultdict(float)
        self._shares_collector = False  # with the trainer's RankHook: its state is saved there

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        t0 = time.perf_counter()
        res = self.collector.rollout(self.actor, 1, noise=self.noise)
        self.timings["env"] += time.perf_counter() - t0
        self.last_rollout = res
        self.frames = res.frames
        self.explore_return = float(res.fitness.mean())
        if not batch.keys() or not batch.batch_size.numel():
            # the generation clock, or a surrogate generation's 0 rows (with their collector mask)
            return res.transitions
        return torch.cat([batch, res.transitions], 0)

    def register(self, trainer: Trainer, name: str = "exploration") -> None:
        ranking = ranking_of(trainer)
        self._shares_collector = ranking is not None and ranking.collector is self.collector
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"timings": dict(self.timings), "explore_return": self.explore_return}
        if self.noise is not None:
            out["noise"] = self.noise.state_dict()
        if not self._shares_collector:
            out["collector"] = self.collector.state_dict()
        return out

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if "collector" in state_dict:
            self.collector.load_state_dict(state_dict["collector"])
        self.timings.clear()
        self.timings.update(state_dict["timings"])
        self.explore_return = state_dict.get("explore_return")
        if self.noise is not None:
            self.noise.load_state_dict(state_dict["noise"])
