"""What the two SC controls share (Section 4.2): the surrogate, its warm-up, the elite
record, the accuracy bookkeeping and the TensorDict-module protocol.

A control is a :class:`~tensordict.nn.TensorDictModuleBase` over a *population
TensorDict* ``[n]`` (:func:`population_td`): it reads the stacked ``"params"`` and writes
``"fitness"`` and a boolean ``"real"`` (keys renamable with :meth:`SurrogateControl.set_keys`,
as TorchRL's objectives do). A trainer ranks its population each generation through
``TensorDictSequential(control, EpisodeFitness)`` (:class:`~torchrl_sc.trainers.ranking.RankHook`);
:meth:`SurrogateControl.register` puts a control into that sequence. This layer imports
nothing from :mod:`torchrl_sc.trainers`: it finds the ranking among the modules the trainer
registered (:func:`~torchrl_sc.modules.registered_module`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.fitness.record import ChampionRecord
from torchrl_sc.modules import PopulationModule, registered_module
from torchrl_sc.population import Population

__all__ = [
    "RUN_SEED_OFFSET",
    "SurrogateControl",
    "agent_critic_fitness",
    "population_td",
    "run_seed",
]

_log = logging.getLogger(__name__)

RUN_SEED_OFFSET = 11
"""A control registered without ``seed=`` is seeded ``run_seed(trainer) + RUN_SEED_OFFSET``:
the seed the library's builder gives the control of a run (``cfg.seed + 11``), so
``make_erl_trainer(seed=s)`` plus ``GenerationControl().register(trainer)`` draws what
``make_erl_trainer(seed=s, control="generation")`` draws."""


def population_td(
    population: Population, fitness: torch.Tensor | None = None, real: torch.Tensor | None = None
) -> TensorDictBase:
    """A population as a TensorDict ``[n]``: ``"params"`` (and ``"memory"``: the genetic
    memories' ``states`` / ``count``, where it has them), and ``"fitness"`` / ``"real"``.

    Examples:
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=4)
        >>> population_td(pop, fitness=torch.arange(4.0)).batch_size
        torch.Size([4])
    """
    n = len(population)
    td = TensorDict({"params": population.params}, batch_size=[n])
    if population.memory is not None:  # PDERL: each individual's genetic memory travels with it
        td.set("memory", TensorDict(states=population.memory.states, count=population.memory.count, batch_size=[n]))
    if fitness is not None:
        td.set("fitness", torch.as_tensor(fitness, dtype=torch.float32).reshape(n))
    if real is not None:
        td.set("real", torch.as_tensor(real, dtype=torch.bool).reshape(n))
    return td


class SurrogateControl(PopulationModule):
    """What GC and IC share: the surrogate, warm-up, elite record, statistics, keys.

    Args:
        critic_fitness: the :class:`~torchrl_sc.fitness.critic.CriticFitness` surrogate (it
            may be ``None`` when the control is attached to a trainer: one is built from the
            trainer's critic and replay buffer with ``k``).

    Keyword Args:
        actor: the actors' architecture (an actor module, or a :class:`Population` whose
            architecture is used), needed to run the ``"params"`` of a population
            TensorDict; taken from the trainer's population when attached.
        k: evaluation-memory size of the surrogate built here when the control is
            attached (default: :class:`~torchrl_sc.fitness.critic.CriticFitness`'s,
            Section 5.2: 50,000); a given ``critic_fitness`` keeps its own.
        min_real_buffer: real evaluation is forced while the buffer holds at most this
            many transitions (authors' code: 1,000).
        elite_protection: keep the best actor of the latest real evaluation (Section 4.2.3);
            switch off for the Fig. 7 ablation.
        track_accuracy: also score what is evaluated for real with the surrogate, for
            ``sc/spearman`` (Eq. 6, Fig. 3). Not part of SC (the authors' scripts do not
            do it): its cost is timed apart (``time/accuracy``, ``sc/accuracy_time``) from
            the control's own surrogate work (``time/surrogate``, ``sc/eval_time``).
        seed: seeds the control's own random stream (GC's decisions, IC's candidate
            noise). ``None``: when the control is registered on a trainer, the run's seed
            + :data:`RUN_SEED_OFFSET` (:func:`run_seed`), so a seeded run is reproducible
            without one; a control never registered draws from OS entropy.
        device: where the control's random generator draws (the candidates' noise of
            IC); draws are moved to the population's device either way, so this only
            saves a transfer (the library trainers pass theirs). Default CPU.

    Attributes:
        record: the :class:`~torchrl_sc.fitness.record.ChampionRecord` of the ranking the
            control is part of (set by the ranking; ``None`` standalone): the elite that
            elite protection keeps and, for IC's ``candidates="best"``, the candidates'
            centre.

    Examples:
        >>> from torchrl_sc import GenerationControl, IndividualControl
        >>> [isinstance(c, SurrogateControl) for c in (GenerationControl(0.6), IndividualControl(1.0, 0.01))]
        [True, True]
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the population TensorDict (renamable with :meth:`set_keys`).

        Attributes:
            params: the stacked actor parameters (read).
            fitness: the fitness (written: surrogate or, for a real generation, left for
                the real evaluation).
            real: whether ``fitness`` is (to be) a real evaluation (written).
        """

        params: NestedKey = "params"
        fitness: NestedKey = "fitness"
        real: NestedKey = "real"

    def __init__(
        self,
        critic_fitness: CriticFitness | None = None,
        *,
        actor: nn.Module | Population | None = None,
        k: int | None = None,
        min_real_buffer: int = TABLE2.min_real_buffer,
        elite_protection: bool = True,
        track_accuracy: bool = True,
        seed: int | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if k is not None:
            checks.check("sc.k", k)
            if critic_fitness is not None and k != critic_fitness.k:
                raise ValueError(f"sc.k: the critic_fitness given has k={critic_fitness.k}; give k to it, not here")
        checks.check("sc.min_real_buffer", min_real_buffer)
        super().__init__(actor=actor)
        self.critic_fitness = critic_fitness
        self.k = k
        self.min_real_buffer = min_real_buffer
        self.elite_protection = bool(elite_protection)
        self.track_accuracy = bool(track_accuracy)
        self.seed = seed
        self.generator = torch.Generator(device=device or "cpu")
        self._seed(seed)
        self.surrogate_generations = 0
        self.real_generations = 0
        self.frames_saved = 0.0
        self.eval_time = 0.0
        self.accuracy_time = 0.0
        self.surrogate_calls = 0
        self.last_spearman = float("nan")
        self.real_eval_frames: list[int] = []
        self.fallbacks = 0
        self.record: ChampionRecord | None = None

    def _seed(self, seed: int | None) -> None:
        """(Re)start the control's streams from ``seed`` (``None``: OS entropy)."""
        self.rng = np.random.default_rng(seed)
        self.generator.manual_seed(int(self.rng.integers(2**62)))

    def _seed_from(self, trainer: Any) -> None:
        """A control given no ``seed`` takes ``run_seed(trainer) + RUN_SEED_OFFSET``."""
        if self.seed is None:
            self.seed = run_seed(trainer) + RUN_SEED_OFFSET
            self._seed(self.seed)

    # ------------------------------------------------------------------ keys
    def _update_keys(self) -> None:
        keys = self.tensor_keys
        self.in_keys = [keys.params]
        self.out_keys = [keys.fitness, keys.real]

    # ------------------------------------------------------------------ surrogate
    def _buffer_len(self) -> int:
        rb = self.critic_fitness.replay_buffer if self.critic_fitness is not None else None
        return 0 if rb is None else len(rb)

    def warm(self) -> bool:
        """Whether the surrogate may be used: its replay buffer holds more than
        ``min_real_buffer`` transitions (a surrogate without a buffer, used on states it is
        given, is always warm; in a trainer it evaluates on the trainer's buffer)."""
        if self.critic_fitness is None:
            return False
        return self.critic_fitness.replay_buffer is None or self._buffer_len() > self.min_real_buffer

    def surrogate(
        self, population: Population, *, accuracy: bool = False, states: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Surrogate fitness of ``population`` (Eq. 5), timed as the control's own work or,
        with ``accuracy=True``, as accuracy tracking; ``states``: evaluation states
        instead of the surrogate's replay buffer."""
        if self.critic_fitness is None:
            raise RuntimeError(f"{type(self).__name__}: no surrogate (critic_fitness=, or attach it to a trainer)")
        t0 = time.perf_counter()
        f = self.critic_fitness.evaluate(population, states=states)
        elapsed = time.perf_counter() - t0
        if accuracy:
            self.accuracy_time += elapsed
        else:
            self.eval_time += elapsed
            self.surrogate_calls += 1
        return f

    def track(self, surrogate_fitness: torch.Tensor, real_fitness: torch.Tensor) -> float:
        """Record the surrogate's accuracy on one population (Spearman's rho, Eq. 6)."""
        self.last_spearman = spearman(surrogate_fitness, real_fitness)
        return self.last_spearman

    def track_into(
        self, metrics: dict[str, float], surrogate_fitness: torch.Tensor, real_fitness: torch.Tensor
    ) -> None:
        """:meth:`track` into ``metrics["sc/spearman"]``, only when both are finite: a
        rank correlation of NaN or ``inf`` fitness means nothing and is not logged."""
        if bool(torch.isfinite(surrogate_fitness).all()) and bool(torch.isfinite(real_fitness).all()):
            metrics["sc/spearman"] = self.track(surrogate_fitness, real_fitness)

    def fell_back(self, fitness: torch.Tensor) -> bool:
        """Whether this surrogate ``fitness`` is unusable (a NaN or ``inf``: a diverged
        critic); counts the fallback to a real evaluation (``sc/fallback``)."""
        if bool(torch.isfinite(fitness).all()):
            return False
        self.fallbacks += 1
        _log.warning(
            "%s: the surrogate fitness is not finite (the critic gives NaN / inf); falling back to a real evaluation",
            type(self).__name__,
        )
        return True

    def metrics(self, surrogate_generation: bool) -> dict[str, float]:
        """This generation's ``sc/*`` metrics (``sc/real_frames_saved``: episodes the
        surrogate generations saved, each counted at the mean frames of the real
        evaluations before it)."""
        total = max(1, self.surrogate_generations + self.real_generations)
        return {
            "sc/surrogate_generation": int(surrogate_generation),
            "sc/surrogate_share": self.surrogate_generations / total,
            "sc/real_frames_saved": self.frames_saved,
            "sc/eval_time": self.eval_time,
            "sc/accuracy_time": self.accuracy_time,
            "sc/fallback": self.fallbacks,
        }

    def count_frames(self, real: bool, frames: int) -> None:
        """Book one ranked generation: a real one's ``frames``, or, for a surrogate one,
        the frames it saved (the mean of the real evaluations so far)."""
        if real:
            self.real_eval_frames.append(int(frames))
        elif self.real_eval_frames:
            self.frames_saved += float(np.mean(self.real_eval_frames))

    # ------------------------------------------------------------------ attachment
    def register(self, trainer: Any) -> SurrogateControl:
        """Rank ``trainer``'s population through this control from the next generation on
        (ERL -> SERL-G / SERL-I, and likewise for PDERL and CEM-RL); returns the control.

        The trainer needs a ranking this control can join (a module registered with a
        ``set_control`` method: :class:`~torchrl_sc.trainers.ranking.RankHook`, which every
        library trainer has), a replay buffer (``trainer.replay_buffer``) and the agent's
        critic (``trainer.agent``) unless the control was given its ``critic_fitness``,
        plus what the control itself needs (:meth:`attach`); :meth:`register` raises when
        one is missing, before changing anything. The control's state is then saved with
        the ranking's. A control given no ``seed=`` takes the run's (:func:`run_seed` +
        :data:`RUN_SEED_OFFSET`).

        Examples:
            >>> from torchrl_sc import GenerationControl, make_erl_trainer
            >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
            >>> control = GenerationControl(0.6).register(trainer)  # ERL -> SERL-G
            >>> trainer.control is control, control.seed == 0 + RUN_SEED_OFFSET
            (True, True)
        """
        what = type(self).__name__
        ranking = registered_module(trainer, lambda m: callable(getattr(m, "set_control", None)))
        if ranking is None:
            raise TypeError(
                f"{what}.register: nothing on this trainer ranks a population: use a library trainer, "
                "or register a RankHook(population, EpisodeFitness(...)) first"
            )
        if ranking.control is not None:
            raise RuntimeError("this trainer already has a surrogate control attached")
        replay_buffer = getattr(trainer, "replay_buffer", None)
        critic_fitness = self.critic_fitness
        if critic_fitness is None:
            agent = getattr(trainer, "agent", None)
            if agent is None or replay_buffer is None:
                raise TypeError(
                    f"{what}.register: the trainer needs an RL agent (trainer.agent) and a replay "
                    "buffer (trainer.replay_buffer), or give the control its critic_fitness="
                )
        elif critic_fitness.replay_buffer is None and replay_buffer is None:
            raise TypeError(f"{what}.register: critic_fitness has no replay buffer and neither has the trainer")
        self.attach(trainer, ranking.population)  # raises before anything is changed
        if critic_fitness is None:
            self.critic_fitness = agent_critic_fitness(trainer.agent, replay_buffer, self.k)
        elif critic_fitness.replay_buffer is None:
            critic_fitness.replay_buffer = replay_buffer
        if self.template is None:
            self.set_actor(ranking.population)
        self._seed_from(trainer)
        ranking.set_control(self)
        return self

    def attach(self, trainer: Any, population: Population) -> None:
        """What this control needs from ``trainer`` beyond the surrogate, for ranking
        ``population`` (called by :meth:`register`; raises when it is missing)."""

    # ------------------------------------------------------------------ state
    def get_extra_state(self) -> dict[str, Any]:
        return {
            "rng": self.rng.bit_generator.state,
            "generator": self.generator.get_state(),
            "surrogate_generations": self.surrogate_generations,
            "real_generations": self.real_generations,
            "frames_saved": self.frames_saved,
            "eval_time": self.eval_time,
            "accuracy_time": self.accuracy_time,
            "surrogate_calls": self.surrogate_calls,
            "real_eval_frames": list(self.real_eval_frames),
            "fallbacks": self.fallbacks,
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.generator.set_state(state["generator"])
        self.surrogate_generations = int(state["surrogate_generations"])
        self.real_generations = int(state["real_generations"])
        self.frames_saved = float(state["frames_saved"])
        self.eval_time = float(state["eval_time"])
        self.accuracy_time = float(state["accuracy_time"])
        self.surrogate_calls = int(state["surrogate_calls"])
        self.real_eval_frames = list(state["real_eval_frames"])
        self.fallbacks = int(state.get("fallbacks", 0))


def run_seed(trainer: Any) -> int:
    """The seed of the run ``trainer`` trains: ``trainer.config.seed`` (the library
    trainers, built from a :class:`~torchrl_sc.configs.train.TrainConfig`), else
    ``trainer.seed``, else ``torch.initial_seed()``: a plain TorchRL ``Trainer`` has no seed,
    and ``torch.manual_seed(s)`` (what seeds its modules and collector) makes this ``s``; a
    script that never seeds torch gets torch's own random seed, reproducible as the rest
    of that run is (not at all).

    Examples:
        >>> from types import SimpleNamespace
        >>> run_seed(SimpleNamespace(config=SimpleNamespace(seed=3)))
        3
        >>> run_seed(object()) == torch.initial_seed()
        True
    """
    for seed in (getattr(getattr(trainer, "config", None), "seed", None), getattr(trainer, "seed", None)):
        if isinstance(seed, int) and not isinstance(seed, bool):
            return seed
    return int(torch.initial_seed())


def agent_critic_fitness(agent: Any, replay_buffer: Any, k: int | None = None) -> CriticFitness:
    """Eq. 5 on an RL agent's critic (TD3: both critics, ``agent.critics``) over the ``k``
    latest states of ``replay_buffer`` (``None``: :class:`CriticFitness`'s default): the
    surrogate :meth:`SurrogateControl.register` gives a control that has none."""
    critics = getattr(agent, "critics", None) or agent.critic
    return CriticFitness(critics, replay_buffer, **({} if k is None else {"k": k}))
