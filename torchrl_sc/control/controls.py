"""The model-management strategies of SC (Section 4.2): when to trust the surrogate.

* :class:`GenerationControl` (Alg. 2): with probability ``x`` a whole generation is ranked by
  :class:`~torchrl_sc.fitness.critic.CriticFitness` instead of the environment; after such a
  surrogate-driven evolution step the best actor of the latest real evaluation is put back
  (elite protection, Section 4.2.3).
* :class:`IndividualControl` (Alg. 3, Appendix B): every generation ``int(alpha * n)``
  candidates are sampled around the RL actor (or the best actor, or, for CEM-RL, from the
  CEM search distribution); the surrogate keeps the
  best ``n - 1`` of population + candidates, the recorded elite is added, and that
  population is evaluated for real.

Both are :class:`~torchrl.trainers.TrainerHookBase` hooks: ``control.register(trainer)``
attaches one to any trainer built on :class:`~torchrl_sc.trainers.hybrid.GenerationCollector`
(it exposes the population, the critic, the replay buffer and the real evaluator). Not
attaching a control gives the plain hybrid. Each is also a transform usable without our
trainer: ``control(population_td)`` takes a population TensorDict (``"params"``, and
``"fitness"`` / ``"real"`` where known) and returns one with ``"fitness"`` and a boolean
``"real"`` mask written (see :meth:`GenerationControl.forward`, :meth:`IndividualControl.forward`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.evolution.ga import replacement_slot
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.population import Population

__all__ = ["GenerationControl", "IndividualControl", "Preselection", "SurrogateControl", "population_td"]

# The authors' scripts force a real evaluation while the buffer holds <= 1,000 transitions.
MIN_REAL_BUFFER = 1_000


def population_td(population: Population, fitness: torch.Tensor | None = None, real: torch.Tensor | None = None) -> TensorDictBase:
    """A population as a TensorDict ``[n]``: ``"params"``, and ``"fitness"`` / ``"real"``."""
    n = len(population)
    td = TensorDict({"params": population.params}, batch_size=[n])
    if fitness is not None:
        td.set("fitness", torch.as_tensor(fitness, dtype=torch.float32).reshape(n))
    if real is not None:
        td.set("real", torch.as_tensor(real, dtype=torch.bool).reshape(n))
    return td


class SurrogateControl(TrainerHookBase):
    """What GC and IC share: the surrogate, warm-up, elite record, metrics, attachment.

    Args:
        critic_fitness: the :class:`CriticFitness` surrogate (it may be ``None`` when the
            control is attached to a trainer: one is built from the trainer's critic and
            replay buffer with ``k``).

    Keyword Args:
        k: evaluation-memory size when the surrogate is built here (Section 5.2: 50,000).
        min_real_buffer: real evaluation is forced while the buffer holds at most this
            many transitions (authors' code: 1,000).
        elite_protection: keep the best actor of the latest real evaluation (Section 4.2.3);
            switch off for the Fig. 7 ablation.
        track_accuracy: also score what is evaluated for real with the surrogate, for
            ``sc/spearman`` (Eq. 6, Fig. 3). Not part of SC (the authors' scripts do not
            do it): its cost is timed apart (``time/accuracy``, ``sc/accuracy_time``) from
            the control's own surrogate work (``time/surrogate``, ``sc/eval_time``).
        seed: seeds the control's own random stream.
    """

    name = "sc"

    def __init__(
        self,
        critic_fitness: CriticFitness | None = None,
        *,
        k: int = TABLE2.eval_memory_k,
        min_real_buffer: int = MIN_REAL_BUFFER,
        elite_protection: bool = True,
        track_accuracy: bool = True,
        seed: int | None = None,
    ) -> None:
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"sc.k must be an integer >= 1, got {k!r}")
        if not isinstance(min_real_buffer, int) or min_real_buffer < 0:
            raise ValueError(f"min_real_buffer must be an integer >= 0, got {min_real_buffer!r}")
        self.critic_fitness = critic_fitness
        self.k = k
        self.min_real_buffer = min_real_buffer
        self.elite_protection = bool(elite_protection)
        self.track_accuracy = bool(track_accuracy)
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator().manual_seed(int(self.rng.integers(2**62)))
        self.collector: Any = None
        self.trainer: Trainer | None = None
        self.surrogate_generations = 0
        self.real_generations = 0
        self.frames_saved = 0.0
        self.eval_time = 0.0
        self.accuracy_time = 0.0
        self.surrogate_calls = 0
        self.last_spearman = float("nan")
        self._real_eval_frames: list[int] = []

    # ------------------------------------------------------------------ helpers
    def _buffer_len(self) -> int:
        rb = self.critic_fitness.replay_buffer if self.critic_fitness is not None else None
        return 0 if rb is None else len(rb)

    def warm(self) -> bool:
        """Whether the surrogate may be used (enough states in the buffer)."""
        return self.critic_fitness is not None and self._buffer_len() > self.min_real_buffer

    def surrogate(self, population: Population, *, accuracy: bool = False) -> torch.Tensor:
        """Surrogate fitness of ``population``, timed as the control's own work or, with
        ``accuracy=True``, as accuracy tracking."""
        assert self.critic_fitness is not None
        t0 = time.perf_counter()
        f = self.critic_fitness(population)
        elapsed = time.perf_counter() - t0
        if accuracy:
            self.accuracy_time += elapsed
        else:
            self.eval_time += elapsed
            self.surrogate_calls += 1
        if self.collector is not None:
            self.collector.state.timings["accuracy" if accuracy else "surrogate"] += elapsed
        return f

    def _track_accuracy(self, surrogate_fitness: torch.Tensor, real_fitness: torch.Tensor) -> None:
        self.last_spearman = spearman(surrogate_fitness, real_fitness)
        self.collector.state.metrics["sc/spearman"] = self.last_spearman

    def _metrics(self, surrogate_generation: bool) -> None:
        m = self.collector.state.metrics
        m["sc/surrogate_generation"] = int(surrogate_generation)
        m["sc/surrogate_share"] = self.surrogate_generations / max(1, self.surrogate_generations + self.real_generations)
        m["sc/real_frames_saved"] = self.frames_saved
        m["sc/eval_time"] = self.eval_time
        m["sc/accuracy_time"] = self.accuracy_time

    def _real(self) -> TensorDictBase | None:
        """Real evaluation through the collector, keeping the cost statistics."""
        td = self.collector.real_evaluation()
        self.real_generations += 1
        self._real_eval_frames.append(self.collector.state.pop_frames)
        return td

    # ------------------------------------------------------------------ attachment
    def register(self, trainer: Trainer, name: str | None = None) -> None:
        """Attach to a trainer whose collector is a ``GenerationCollector``."""
        collector = trainer.collector
        if not hasattr(collector, "real_evaluation") or getattr(collector, "population", None) is None:
            raise TypeError("a surrogate control needs a trainer with a GenerationCollector and a population")
        if getattr(collector, "control", None) is not None:
            raise RuntimeError("this trainer already has a surrogate control attached")
        if self.critic_fitness is None:
            agent = getattr(trainer, "agent", None)
            if agent is None:
                raise TypeError("a surrogate control needs the trainer's RL critic (trainer.agent.critic)")
            critics = getattr(agent, "critics", None) or agent.critic
            self.critic_fitness = CriticFitness(critics, trainer.replay_buffer, k=self.k)
        elif self.critic_fitness.replay_buffer is None:
            self.critic_fitness.replay_buffer = trainer.replay_buffer
        collector.control = self
        self.collector = collector
        self.trainer = trainer
        if hasattr(trainer, "control"):  # HybridTrainer declares it
            trainer.control = self
        trainer.register_module(name or self.name, self)

    def evaluate_population(self, collector) -> TensorDictBase | None:  # pragma: no cover
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        return {
            "rng": self.rng.bit_generator.state,
            "generator": self.generator.get_state(),
            "surrogate_generations": self.surrogate_generations,
            "real_generations": self.real_generations,
            "frames_saved": self.frames_saved,
            "eval_time": self.eval_time,
            "accuracy_time": self.accuracy_time,
            "real_eval_frames": list(self._real_eval_frames),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state_dict["rng"]
        self.generator.set_state(state_dict["generator"])
        self.surrogate_generations = int(state_dict["surrogate_generations"])
        self.real_generations = int(state_dict["real_generations"])
        self.frames_saved = float(state_dict["frames_saved"])
        self.eval_time = float(state_dict.get("eval_time", 0.0))
        self.accuracy_time = float(state_dict.get("accuracy_time", 0.0))
        self._real_eval_frames = list(state_dict["real_eval_frames"])


class GenerationControl(SurrogateControl):
    """Generation-based control (Alg. 2).

    Each generation, once the buffer is warm, the population is ranked by the surrogate
    with probability ``x`` and by real episodes otherwise. With ``track_accuracy`` (the
    default) the population of a real generation is also scored by the surrogate, so that
    its accuracy (``sc/spearman``, Eq. 6) is tracked over training, as in Fig. 3; that is
    ``1 / x`` times the control's own surrogate work at ``x = 0.6`` and is timed apart. After an evolution
    step driven by surrogate fitness, the recorded elite (best actor of the latest real
    evaluation) replaces the worst individual that is not a new elite (elite protection).
    The RL actor is synchronised only after real evaluations (the trainer's sync hook
    checks ``state.real``).

    Args:
        x: probability of a surrogate generation, in ``[0, 1)`` (Section 5.2: 0.6).
        critic_fitness: see :class:`SurrogateControl`.

    Keyword Args:
        see :class:`SurrogateControl`.

    Examples:
        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=1_500, pop_size=3, trials=1,
        ...                            progress_bar=False)
        >>> GenerationControl(x=0.6).register(trainer)   # ERL -> SERL-G
        >>> trainer.train()
    """

    name = "generation_control"

    def __init__(self, x: float = TABLE2.gc_x, critic_fitness: CriticFitness | None = None, **kwargs: Any) -> None:
        if not isinstance(x, (int, float)) or isinstance(x, bool) or not 0.0 <= x < 1.0:
            raise ValueError(f"sc.x must be a number in [0, 1), got {x!r}")
        super().__init__(critic_fitness, **kwargs)
        self.x = float(x)

    def use_surrogate(self) -> bool:
        """Draw this generation's decision (``G_rand > x`` means real, Alg. 2 line 1)."""
        draw = float(self.rng.random())
        return self.warm() and draw < self.x

    # --------------------------------------------------------------- trainer path
    def evaluate_population(self, collector) -> TensorDictBase | None:
        st = collector.state
        if self.use_surrogate():
            st.fitness = st.surrogate_fitness = self.surrogate(collector.population)
            st.real = False
            st.pop_frames = 0
            self.surrogate_generations += 1
            if self._real_eval_frames:
                self.frames_saved += float(np.mean(self._real_eval_frames))
            self._metrics(True)
            return None
        td = self._real()
        if self.track_accuracy and self.warm():
            st.surrogate_fitness = self.surrogate(collector.population, accuracy=True)
            self._track_accuracy(st.surrogate_fitness, st.fitness)
        self._metrics(False)
        return td

    def after_evolution(self, batch: TensorDictBase | None = None) -> None:
        """``batch_process`` (after the evolution hook): elite protection."""
        st = self.collector.state
        if st.real or not self.elite_protection or st.champion is None:
            return
        slot = replacement_slot(st.fitness, st.ga, [st.protected_slot] if st.protected_slot is not None else [])
        self.collector.population.replace(slot, st.champion)
        st.protected_slot = slot

    def register(self, trainer: Trainer, name: str | None = None) -> None:
        super().register(trainer, name)
        trainer.register_op("batch_process", self.after_evolution)

    # --------------------------------------------------------------- transform path
    def forward(
        self,
        td: TensorDictBase,
        population: Population,
        evaluate: Callable[[Population], torch.Tensor] | None = None,
    ) -> TensorDictBase:
        """Decide one generation for a user's own loop (no trainer needed).

        Args:
            td: ``population_td(population)``.
            population: the population (its template runs the stacked parameters).
            evaluate: real fitness function; called on real generations.

        Returns:
            ``td`` with ``"fitness"`` (surrogate or real) and ``"real"`` set. On a
            real generation without ``evaluate``, ``"fitness"`` is NaN: evaluate it yourself.
        """
        n = len(population)
        if self.use_surrogate():
            td.set("fitness", self.surrogate(population))
            td.set("real", torch.zeros(n, dtype=torch.bool))
            self.surrogate_generations += 1
        else:
            fit = evaluate(population) if evaluate is not None else torch.full((n,), float("nan"))
            td.set("fitness", torch.as_tensor(fit, dtype=torch.float32))
            td.set("real", torch.ones(n, dtype=torch.bool))
            self.real_generations += 1
        return td

    __call__ = forward  # type: ignore[assignment]


@dataclass
class Preselection:
    """What one individual-based preselection did (Alg. 3, lines 1-6).

    Attributes:
        population: the ``n`` individuals to evaluate for real: the surrogate's best
            ``n - 1`` of population + candidates, then the recorded elite (or the best
            ``n`` without elite protection).
        fitness: ``[n]`` their surrogate fitness (NaN for an elite that was not scored).
        candidates: the candidates made this generation (``int(alpha * n)``).
        pool_fitness: ``[n + m]`` surrogate fitness of ``population.cat(candidates)``
            (the population first, then the candidates).
        kept: ``[n + m]`` boolean mask over that pool: which the surrogate kept.
        index: pool indices of the kept ones, best first.
        td: :func:`population_td` of ``population`` with ``"fitness"`` (surrogate) and
            ``"real"`` (all false); set by :meth:`IndividualControl.forward`.
    """

    population: Population
    fitness: torch.Tensor
    candidates: Population
    pool_fitness: torch.Tensor
    kept: torch.Tensor
    index: torch.Tensor
    td: TensorDictBase | None = None


class IndividualControl(SurrogateControl):
    """Individual-based control (Alg. 3; Appendix B for ``candidates="best"``).

    Each generation after warm-up, ``int(alpha * n)`` candidates (the authors' count) are
    made by adding ``sigma * N(0, I)`` to the RL actor (``candidates="rl"``) or to the
    best actor of the latest real evaluation (``"best"``, the Swimmer preset). As in the
    authors' ``SERL-I.py``, only the weights and biases of the ``Linear`` layers are
    perturbed (``perturb="linear"``; LayerNorm gains and biases are copied unchanged);
    ``perturb="all"`` perturbs every parameter. The surrogate ranks population +
    candidates, the best ``n - 1`` are kept, the recorded elite is added (elite protection;
    with it off, the best ``n`` are kept), and that population of exactly ``n`` is
    evaluated for real and evolved as usual.

    Args:
        alpha: candidate-population factor ``(n_c - n) / n`` (Section 5.2: 1.0), ``> 0``,
            with ``int(alpha * n) >= 1``.
        sigma: std of the candidates' Gaussian perturbation (Section 5.2: 0.01), ``> 0``.
        critic_fitness: see :class:`SurrogateControl`.

    Keyword Args:
        candidates: ``"rl"`` (default), ``"best"``, or ``"distribution"``: ``m`` samples of
            the search distribution (CEM-RL; its default, see ``docs/cemrl.md``).
        perturb: ``"linear"`` (default, the authors') or ``"all"``: which parameters the
            noise perturbs.
        rl_actor: the actor to perturb for ``"rl"`` (taken from the trainer when attached).
        sampler: ``m -> [m, num_params]`` flat samples for ``"distribution"`` (taken from
            the trainer's CEM when attached).
        see also :class:`SurrogateControl`.

    Examples:
        >>> from torchrl_sc import CriticFitness, make_actor, make_critic
        >>> pop = Population.from_factory(lambda: make_actor(4, 2), 4)
        >>> ic = IndividualControl(alpha=1.0, sigma=0.01, seed=0,
        ...                        critic_fitness=CriticFitness(make_critic(4, 2), k=64))
        >>> ic.critic_fitness.replay_buffer = None  # states are given below instead
        >>> pre = ic.preselect(pop, ic.make_candidates(pop, make_actor(4, 2)), elite=pop[[0]],
        ...                    states=torch.randn(64, 4))
        >>> len(pre.population), int(pre.kept.sum()), len(pre.candidates)
        (4, 3, 4)
    """

    name = "individual_control"

    def __init__(
        self,
        alpha: float = TABLE2.ic_alpha,
        sigma: float = TABLE2.ic_sigma,
        critic_fitness: CriticFitness | None = None,
        *,
        candidates: Literal["rl", "best", "distribution"] = "rl",
        perturb: Literal["linear", "all"] = "linear",
        rl_actor: nn.Module | None = None,
        sampler: Callable[[int], torch.Tensor] | None = None,
        **kwargs: Any,
    ) -> None:
        if not isinstance(alpha, (int, float)) or isinstance(alpha, bool) or not alpha > 0:
            raise ValueError(f"sc.alpha must be a number > 0, got {alpha!r}")
        if not isinstance(sigma, (int, float)) or isinstance(sigma, bool) or not sigma > 0:
            raise ValueError(f"sc.sigma must be a number > 0, got {sigma!r}")
        if candidates not in ("rl", "best", "distribution"):
            raise ValueError(f"sc.candidates must be 'rl', 'best' or 'distribution', got {candidates!r}")
        if perturb not in ("linear", "all"):
            raise ValueError(f"sc.perturb must be 'linear' or 'all', got {perturb!r}")
        super().__init__(critic_fitness, **kwargs)
        self.alpha = float(alpha)
        self.sigma = float(sigma)
        self.candidates = candidates
        self.perturb = perturb
        self.rl_actor = rl_actor
        self.sampler = sampler
        self.last_kept_candidates = 0
        self.preselections = 0

    def num_candidates(self, n: int) -> int:
        """``int(alpha * n)`` (the authors' ``range(int(self.alpha * pop_size))``)."""
        m = int(self.alpha * n)
        if m < 1:
            raise ValueError(f"sc.alpha: int(alpha * pop_size) must be >= 1, got int({self.alpha} * {n}) = {m}")
        return m

    def make_candidates(self, population: Population, base: Population | nn.Module | None) -> Population:
        """``int(alpha * n)`` candidates (Alg. 3, lines 1-4): copies of ``base`` (each
        carries ``base``'s genetic memory where the population keeps one) with Gaussian
        noise on the parameters ``perturb`` names, or, for ``candidates="distribution"``,
        samples of the search distribution."""
        m = self.num_candidates(len(population))
        if self.candidates == "distribution":
            if self.sampler is None:
                raise RuntimeError("candidates='distribution' needs a sampler (attach to a CEM trainer or pass sampler=)")
            out = population[[0] * m]
            out.set_flat(self.sampler(m).to(torch.float32))
            return out
        if base is None:
            raise ValueError(f"IndividualControl: candidates={self.candidates!r} needs an actor to perturb (center=, rl_actor= or an elite)")
        if isinstance(base, Population):
            src = base[[0]]
        else:
            src = population[[0]]
            src.replace(0, base)
        out = src[[0] * m]
        keys = out.parameter_keys(nn.Linear) if self.perturb == "linear" else out.parameter_keys()
        if not keys:
            raise ValueError("sc.perturb='linear' needs nn.Linear layers in the actor; use perturb='all'")
        for key in keys:
            leaf = out.params.get(key)
            leaf.add_(self.sigma * torch.randn(leaf.shape, generator=self.generator))
        return out

    def preselect(
        self,
        population: Population,
        candidates: Population,
        elite: Population | None,
        *,
        score_elite: bool = True,
        states: torch.Tensor | None = None,
    ) -> Preselection:
        """Keep the surrogate's best ``n - 1`` of population + candidates and add ``elite``
        (or keep the best ``n`` without one). ``score_elite``: also compute the elite's
        surrogate fitness (only needed to track accuracy); ``states``: evaluation states
        instead of the surrogate's replay buffer."""
        n = len(population)
        pool = population.cat(candidates)
        f = self.critic_fitness(pool, states=states) if states is not None else self.surrogate(pool)
        keep = n - 1 if elite is not None else n
        top = torch.argsort(f, descending=True, stable=True)[:keep]
        kept = torch.zeros(len(pool), dtype=torch.bool)
        kept[top] = True
        new, fit = pool[top], f[top]
        if elite is not None:
            new = new.cat(elite)
            if not score_elite:
                elite_fit = torch.full((1,), float("nan"))
            elif states is not None:
                elite_fit = self.critic_fitness(elite, states=states)
            else:
                elite_fit = self.surrogate(elite, accuracy=True)
            fit = torch.cat([fit, elite_fit])
        return Preselection(new, fit, candidates, f, kept, top)

    # --------------------------------------------------------------- trainer path
    def _base(self, st) -> Population | nn.Module | None:
        # "best": the champion of the latest real evaluation, as in the authors' SERL-I.py
        if self.candidates == "distribution":
            return st.champion  # unused: candidates are sampled; only checks readiness
        return st.champion if self.candidates == "best" else self.rl_actor

    def evaluate_population(self, collector) -> TensorDictBase | None:
        st = collector.state
        base = self._base(st)
        if self.warm() and st.champion is not None and base is not None:
            pop = collector.population
            n = len(pop)
            cands = self.make_candidates(pop, base)
            elite = st.champion if self.elite_protection else None
            pre = self.preselect(pop, cands, elite, score_elite=self.track_accuracy)
            pop.assign(pre.population)  # parameters and, for PDERL, genetic memories
            self.preselections += 1
            self.last_kept_candidates = int(pre.kept[n:].sum())
            st.metrics["sc/kept_candidates"] = self.last_kept_candidates
            # the RL actor's copy survives preselection only if its slot was kept
            if st.rl_slot is not None:
                hits = (pre.index == st.rl_slot).nonzero().flatten()
                st.rl_slot = int(hits[0]) if len(hits) else None
            td = self._real()
            st.surrogate_fitness = pre.fitness
            if self.track_accuracy:
                self._track_accuracy(pre.fitness, st.fitness)
        else:
            td = self._real()
        self._metrics(False)
        return td

    def register(self, trainer: Trainer, name: str | None = None) -> None:
        if self.candidates == "distribution" and self.sampler is None:
            algorithm = getattr(getattr(trainer, "evolution", None), "algorithm", None)
            if not hasattr(algorithm, "sample"):
                raise TypeError("candidates='distribution' needs a trainer whose evolution samples a distribution (CEM)")
        super().register(trainer, name)
        self.num_candidates(len(self.collector.population))  # fail now on a bad alpha * n
        if self.candidates == "distribution" and self.sampler is None:
            self.sampler = trainer.evolution.algorithm.sample
        if self.rl_actor is None and getattr(trainer, "agent", None) is not None:
            self.rl_actor = trainer.agent.actor

    # --------------------------------------------------------------- transform path
    def forward(
        self,
        td: TensorDictBase,
        population: Population,
        elite: Population | None = None,
        *,
        center: Population | nn.Module | None = None,
    ) -> Preselection:
        """Preselect a population for a user's own loop (no trainer needed).

        Args:
            td: ``population_td(population, fitness=..., real=...)``; when it
                holds real fitness and no ``elite`` is given, the best real individual is
                the recorded elite.
            population: the population.
            elite: the recorded elite (a one-individual :class:`Population`).

        Keyword Args:
            center: the actor the candidates perturb (default: ``rl_actor`` for
                ``candidates="rl"``, the elite for ``"best"``).

        Returns:
            a :class:`Preselection`: the ``n`` individuals to evaluate for real, with
            ``td`` holding their surrogate ``"fitness"`` and ``"real"`` all false, the
            candidates and the mask of which individuals the surrogate kept.

        Raises:
            ValueError: no actor to perturb (``candidates="rl"`` without ``rl_actor`` or
                ``center``; ``"best"`` without an elite or ``center``).
        """
        if elite is None and self.elite_protection and "fitness" in td.keys():
            real = td.get("real", torch.ones(len(population), dtype=torch.bool))
            fit = torch.where(real, td.get("fitness"), torch.tensor(float("-inf")))
            if torch.isfinite(fit).any():
                elite = population[[int(torch.argmax(fit))]]
        if center is None and self.candidates != "distribution":
            center = self.rl_actor if self.candidates == "rl" else elite
            if center is None:
                need = "rl_actor= (at construction) or center=" if self.candidates == "rl" else "an elite (real fitness or elite=) or center="
                raise ValueError(f"IndividualControl: candidates={self.candidates!r} needs {need}")
        cands = self.make_candidates(population, center)
        pre = self.preselect(population, cands, elite if self.elite_protection else None)
        pre.td = population_td(pre.population, fitness=pre.fitness, real=torch.zeros(len(pre.population), dtype=torch.bool))
        return pre

    __call__ = forward  # type: ignore[assignment]
