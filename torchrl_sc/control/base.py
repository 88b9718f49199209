"""What the two SC controls share (Section 4.2): the surrogate, its warm-up, the elite
record, the accuracy bookkeeping and the TensorDict-module protocol.

A control is a :class:`~tensordict.nn.TensorDictModuleBase` over a *population
TensorDict* ``[n]`` (:func:`population_td`): it reads the stacked ``"params"`` and writes
``"fitness"`` and a boolean ``"real"`` (keys renamable with :meth:`SurrogateControl.set_keys`,
as TorchRL's objectives do). It is attached to a trainer by the thin :class:`ControlHook` adapter
(:meth:`SurrogateControl.register`).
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
from torchrl.trainers import TrainerHookBase

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.modules import PopulationModule
from torchrl_sc.population import Population
from torchrl_sc.registry import population_evaluation

__all__ = [
    "MIN_REAL_BUFFER",
    "RUN_SEED_OFFSET",
    "ControlHook",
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

# The authors' scripts force a real evaluation while the buffer holds <= 1,000 transitions
# (an alias of the preset, kept for code that imports it).
MIN_REAL_BUFFER = TABLE2.min_real_buffer


def population_td(
    population: Population, fitness: torch.Tensor | None = None, real: torch.Tensor | None = None
) -> TensorDictBase:
    """A population as a TensorDict ``[n]``: ``"params"``, and ``"fitness"`` / ``"real"``.

    Examples:
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=4)
        >>> population_td(pop, fitness=torch.arange(4.0)).batch_size
        torch.Size([4])
    """
    n = len(population)
    td = TensorDict({"params": population.params}, batch_size=[n])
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
        """Whether the surrogate may be used (enough states in the buffer)."""
        return self.critic_fitness is not None and self._buffer_len() > self.min_real_buffer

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
        """This generation's ``sc/*`` metrics."""
        total = max(1, self.surrogate_generations + self.real_generations)
        return {
            "sc/surrogate_generation": int(surrogate_generation),
            "sc/surrogate_share": self.surrogate_generations / total,
            "sc/real_frames_saved": self.frames_saved,
            "sc/eval_time": self.eval_time,
            "sc/accuracy_time": self.accuracy_time,
            "sc/fallback": self.fallbacks,
        }

    # ------------------------------------------------------------------ attachment
    def register(self, trainer: Any, name: str | None = None) -> ControlHook:
        """Attach to ``trainer`` through a :class:`ControlHook` (returned); see there for
        what the trainer needs."""
        hook = ControlHook(self)
        hook.register(trainer, name)
        return hook

    def attach(self, trainer: Any, hook: ControlHook) -> None:
        """What this control needs from ``trainer`` beyond the surrogate (called by
        :meth:`ControlHook.register`; raises when it is missing)."""

    def rank_generation(self, evaluation: Any) -> TensorDictBase | None:  # pragma: no cover - abstract
        """Rank one generation of ``evaluation.population`` (a
        :class:`~torchrl_sc.trainers.state.PopulationEvaluation`): decide, run the real
        evaluation when needed, record the generation state; returns the real episodes'
        transitions (``None`` for a surrogate generation)."""
        raise NotImplementedError

    def _real(self, evaluation: Any) -> TensorDictBase | None:
        td = evaluation.real_evaluation()
        self.real_eval_frames.append(evaluation.state.pop_frames)
        return td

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
    surrogate :class:`ControlHook` gives a control that has none."""
    critics = getattr(agent, "critics", None) or agent.critic
    return CriticFitness(critics, replay_buffer, **({} if k is None else {"k": k}))


class ControlHook(TrainerHookBase):
    """The thin trainer adapter of a control (``control.register(trainer)`` builds one):
    each generation's population ranking goes through the control.

    The trainer needs what the control uses, and :meth:`register` raises when it is missing
    instead of training the plain hybrid: a population ranking a control can steer (a
    :class:`~torchrl_sc.trainers.state.PopulationEvaluation`: the library trainers'
    collector has one; on a plain TorchRL trainer, an
    :class:`~torchrl_sc.trainers.hooks.EvolutionHook` with ``evaluator=``), a replay buffer
    (``trainer.replay_buffer``) and the agent's critic (``trainer.agent``) unless the control
    was given its ``critic_fitness``, plus what the control itself needs
    (:meth:`SurrogateControl.attach`). A control given no ``seed=`` takes the run's
    (:func:`run_seed` + :data:`RUN_SEED_OFFSET`) here. It duck-types the trainer: this
    layer imports nothing from :mod:`torchrl_sc.trainers`.

    Args:
        control: the control.

    Examples:
        >>> from torchrl_sc import GenerationControl, make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> hook = GenerationControl(0.6).register(trainer)  # ERL -> SERL-G
        >>> type(hook).__name__, trainer.control is hook.control
        ('ControlHook', True)
    """

    def __init__(self, control: SurrogateControl) -> None:
        if not isinstance(control, SurrogateControl):
            raise TypeError(
                f"control: must be a SurrogateControl (GenerationControl, IndividualControl), got {type(control).__name__}"
            )
        self.control = control
        self.evaluation: Any = None

    def register(self, trainer: Any, name: str | None = None) -> None:
        control, what = self.control, type(self.control).__name__
        evaluation = population_evaluation(trainer)
        if evaluation is None:
            raise TypeError(
                f"{what}.register: nothing on this trainer ranks a population: use a library trainer, "
                "or register an EvolutionHook(..., evaluator=PopulationCollector(...)) first"
            )
        if getattr(evaluation, "control", None) is not None:
            raise RuntimeError("this trainer already has a surrogate control attached")
        replay_buffer = getattr(trainer, "replay_buffer", None)
        if control.critic_fitness is None:
            agent = getattr(trainer, "agent", None)
            if agent is None or replay_buffer is None:
                raise TypeError(
                    f"{what}.register: the trainer needs an RL agent (trainer.agent) and a replay "
                    "buffer (trainer.replay_buffer), or give the control its critic_fitness="
                )
            control.critic_fitness = agent_critic_fitness(agent, replay_buffer, control.k)
        elif control.critic_fitness.replay_buffer is None:
            if replay_buffer is None:
                raise TypeError(f"{what}.register: critic_fitness has no replay buffer and neither has the trainer")
            control.critic_fitness.replay_buffer = replay_buffer
        if control.template is None:
            control.set_actor(evaluation.population)
        self.evaluation = evaluation
        control.attach(trainer, self)
        control._seed_from(trainer)  # once attached: a register that raised leaves the control as it was
        evaluation.control = self
        if hasattr(trainer, "control"):  # HybridTrainer declares it
            trainer.control = control
        trainer.register_module(name or type(control).__name__.replace("Control", "_control").lower(), self)

    def evaluate_population(self, evaluation: Any) -> TensorDictBase | None:
        """Rank this generation through the control; its surrogate work is timed apart
        from the env (``surrogate``) and from accuracy tracking (``accuracy``)."""
        control, st = self.control, evaluation.state
        spent = (control.eval_time, control.accuracy_time)
        td = control.rank_generation(evaluation)
        st.timings["surrogate"] += control.eval_time - spent[0]
        st.timings["accuracy"] += control.accuracy_time - spent[1]
        st.metrics.update(control.metrics(not st.real))
        return td

    def state_dict(self) -> dict[str, Any]:
        return self.control.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.control.load_state_dict(state_dict)
