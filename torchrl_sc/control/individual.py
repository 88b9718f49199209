"""Individual-based control (Wang et al., 2022, Alg. 3; Appendix B for ``candidates="best"``)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.control.base import SurrogateControl, population_td
from torchrl_sc.devices import randn
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.modules import registered_module
from torchrl_sc.population import Population

__all__ = ["IndividualControl", "Preselection", "architecture_mismatch"]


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
        fallback: the surrogate fitness of the pool held a NaN or ``inf``: the candidates
            were dropped and ``population`` is the input population, unchanged, for a
            real evaluation (``sc/fallback``).

    Examples:
        See :class:`IndividualControl` (``ic.preselect(...)`` returns one).
    """

    population: Population
    fitness: torch.Tensor
    candidates: Population
    pool_fitness: torch.Tensor
    kept: torch.Tensor
    index: torch.Tensor
    fallback: bool = False


def architecture_mismatch(population: Population, actor: nn.Module) -> str | None:
    """Why ``actor``'s parameters cannot be a member of ``population`` (another
    architecture), or ``None`` when they can.

    Args:
        population: the population.
        actor: an actor module (or a ``TensorDictModule`` wrapping one).

    Examples:
        >>> from torchrl_sc import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(4, 2), 3)
        >>> architecture_mismatch(pop, make_actor(4, 2)) is None
        True
        >>> architecture_mismatch(pop, make_actor(4, 1))
        "not the population's architecture: 6.bias has shape (1,), the population's (2,)"
    """
    net = actor.module if isinstance(actor, TensorDictModule) else actor
    if not isinstance(net, nn.Module):
        return f"must be an nn.Module of the population's architecture, got {type(actor).__name__}"

    def name(key: Any) -> str:
        return ".".join(key) if isinstance(key, tuple) else str(key)

    def listed(keys: set[Any]) -> str:
        names = sorted(map(name, keys))
        return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")

    have, want = TensorDict.from_module(net), population.params
    have_keys, want_keys = set(have.keys(True, True)), set(want.keys(True, True))
    if have_keys != want_keys:
        parts = []
        if have_keys - want_keys:
            parts.append(f"it has {listed(have_keys - want_keys)}, which the population has not")
        if want_keys - have_keys:
            parts.append(f"it lacks {listed(want_keys - have_keys)}")
        return "not the population's architecture: " + "; ".join(parts)
    for key in sorted(want_keys, key=name):
        shape, expected = tuple(have.get(key).shape), tuple(want.get(key).shape[1:])
        if shape != expected:
            return f"not the population's architecture: {name(key)} has shape {shape}, the population's {expected}"
    return None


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
    evaluated for real and evolved as usual. When the surrogate fitness of population +
    candidates holds a NaN or ``inf`` (a diverged critic), the candidates are dropped and
    the population is evaluated for real as it is (counted in ``sc/fallback``); Spearman
    accuracy is logged only from finite values.

    As a TensorDict module, ``ic(td)`` takes a population TensorDict ``[n]`` (its best
    ``"real"`` ``"fitness"`` is the recorded elite) and returns the preselected one, to be
    evaluated for real (Alg. 3): new ``"params"``, ``"real" = True`` with ``"fitness"``
    NaN until then (:class:`~torchrl_sc.fitness.episodes.EpisodeFitness` fills it),
    their ``"surrogate_fitness"``, ``"candidate"`` (which are new candidates) and
    ``"pool_index"`` (their index in population + candidates; -1 for the elite);
    :attr:`last_preselection` holds the whole :class:`Preselection` (all candidates, the
    pool's fitness, the ``kept`` mask).

    Args:
        alpha: candidate-population factor ``(n_c - n) / n`` (Section 5.2: 1.0), ``> 0``,
            with ``int(alpha * n) >= 1``.
        sigma: std of the candidates' Gaussian perturbation (Section 5.2: 0.01), ``> 0``.
        critic_fitness: see :class:`~torchrl_sc.control.base.SurrogateControl`.

    Keyword Args:
        candidates: ``"rl"`` (default), ``"best"``, or ``"distribution"``: ``m`` samples of
            the search distribution (CEM-RL; its default, see ``docs/cemrl.md``).
        perturb: ``"linear"`` (default, the authors') or ``"all"``: which parameters the
            noise perturbs.
        rl_actor: the actor the candidates perturb for ``"rl"`` (taken from the trainer's
            agent when attached; on a plain TorchRL ``Trainer``, which has no agent, give
            it: :meth:`register` raises without one, or when its architecture is not the
            population's). Not registered as a submodule: the control never owns it.
        sampler: ``m -> [m, num_params]`` flat samples for ``"distribution"`` (taken from
            the trainer's CEM when attached).
        see also :class:`~torchrl_sc.control.base.SurrogateControl`.

    Examples:
        >>> from torchrl_sc import CriticFitness, make_actor, make_critic, population_td
        >>> pop = Population.from_factory(lambda: make_actor(4, 2), 4)
        >>> ic = IndividualControl(1.0, 0.01, CriticFitness(make_critic(4, 2), k=64), actor=pop,
        ...                        rl_actor=make_actor(4, 2), seed=0)
        >>> pre = ic.preselect(pop, ic.make_candidates(pop, ic.rl_actor), elite=pop[[0]],
        ...                    states=torch.randn(64, 4))
        >>> len(pre.population), int(pre.kept.sum()), len(pre.candidates)
        (4, 3, 4)
    """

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
        checks.check("sc.alpha", alpha)
        checks.check("sc.sigma", sigma)
        checks.check_candidates(candidates)
        checks.check("sc.perturb", perturb)
        super().__init__(critic_fitness, **kwargs)
        self.alpha = float(alpha)
        self.sigma = float(sigma)
        self.candidates = candidates
        self.perturb = perturb
        self.rl_actor = rl_actor  # kept out of the submodules (__setattr__)
        self.sampler = sampler
        self.last_kept_candidates = 0
        self.preselections = 0
        self.last_preselection: Preselection | None = None

    @property
    def rl_actor(self) -> nn.Module | None:
        """The actor the candidates perturb for ``candidates="rl"``."""
        return self._rl_actor[0]

    def __setattr__(self, name: str, value: Any) -> None:
        # nn.Module.__setattr__ would register a module value as a submodule, bypassing
        # the property: the control must not own (or move, or save) the RL actor
        if name == "rl_actor":
            self.__dict__["_rl_actor"] = (value,)
            return
        super().__setattr__(name, value)

    def _update_keys(self) -> None:
        super()._update_keys()
        self.in_keys = [self.tensor_keys.params, self.tensor_keys.fitness, self.tensor_keys.real]
        self.out_keys = [
            self.tensor_keys.params,
            self.tensor_keys.fitness,
            self.tensor_keys.real,
            "surrogate_fitness",
            "candidate",
            "pool_index",
        ]

    def num_candidates(self, n: int) -> int:
        """``int(alpha * n)`` (the authors' ``range(int(self.alpha * pop_size))``)."""
        checks.check_candidate_count(self.alpha, n)
        return int(self.alpha * n)

    def make_candidates(self, population: Population, base: Population | nn.Module | None) -> Population:
        """``int(alpha * n)`` candidates (Alg. 3, lines 1-4): copies of ``base`` (each
        carries ``base``'s genetic memory where the population keeps one) with Gaussian
        noise on the parameters ``perturb`` names, or, for ``candidates="distribution"``,
        samples of the search distribution."""
        m = self.num_candidates(len(population))
        if self.candidates == "distribution":
            if self.sampler is None:
                raise RuntimeError(
                    "candidates='distribution' needs a sampler (attach to a CEM trainer or pass sampler=)"
                )
            out = population[[0] * m]
            out.set_flat(self.sampler(m).to(torch.float32))
            return out
        if base is None:
            raise ValueError(
                f"IndividualControl: candidates={self.candidates!r} needs an actor to perturb (center=, rl_actor= or an elite)"
            )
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
            leaf.add_(self.sigma * randn(leaf.shape, generator=self.generator, device=leaf.device))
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
        surrogate fitness (only needed to track accuracy: timed as such); ``states``:
        evaluation states instead of the surrogate's replay buffer."""
        n = len(population)
        pool = population.cat(candidates)
        f = self.surrogate(pool, states=states)
        if self.fell_back(f):  # a diverged critic: drop the candidates, evaluate the population for real
            self.last_kept_candidates = 0
            kept = torch.zeros(len(pool), dtype=torch.bool)
            kept[:n] = True
            self.last_preselection = Preselection(
                population, torch.full((n,), float("nan")), candidates, f, kept, torch.arange(n), fallback=True
            )
            return self.last_preselection
        keep = n - 1 if elite is not None else n
        top = torch.argsort(f, descending=True, stable=True)[:keep]
        kept = torch.zeros(len(pool), dtype=torch.bool)
        kept[top] = True
        new, fit = pool[top], f[top]
        if elite is not None:
            new = new.cat(elite)
            elite_fit = (
                self.surrogate(elite, accuracy=True, states=states) if score_elite else torch.full((1,), float("nan"))
            )
            fit = torch.cat([fit, elite_fit])
        self.preselections += 1
        self.last_kept_candidates = int(kept[n:].sum())
        self.last_preselection = Preselection(new, fit, candidates, f, kept, top)
        return self.last_preselection

    def attach(self, trainer: Any, population: Population) -> None:
        """Check ``int(alpha * n)`` now; take the CEM's sampler (``"distribution"``) and
        the RL actor (``"rl"``) from the trainer where not given.

        Raises:
            TypeError: ``candidates="rl"`` with no ``rl_actor=`` on a trainer without an
                agent (a plain TorchRL ``Trainer``): the control could never preselect.
            ValueError: the RL actor's parameters are not the population's architecture.
        """
        self.num_candidates(len(population))
        sampler = self.sampler
        if self.candidates == "distribution" and sampler is None:
            evolution = registered_module(
                trainer, lambda m: callable(getattr(getattr(m, "algorithm", None), "sample", None))
            )
            if evolution is None:
                raise TypeError(
                    "candidates='distribution' needs a trainer whose evolution samples a distribution (CEM)"
                )
            sampler = evolution.algorithm.sample
        rl_actor = self.rl_actor
        if rl_actor is None and getattr(trainer, "agent", None) is not None:
            rl_actor = trainer.agent.actor
        if self.candidates == "rl":
            if rl_actor is None:
                raise TypeError(
                    "IndividualControl.register: candidates='rl' perturbs the RL actor and this trainer has no "
                    "trainer.agent to take it from: give rl_actor= (the actor your loss trains)"
                )
            mismatch = architecture_mismatch(population, rl_actor)
            if mismatch is not None:
                raise ValueError(f"IndividualControl.register: rl_actor: {mismatch}")
        self.sampler, self.rl_actor = sampler, rl_actor

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        elite: Population | None = None,
        center: Population | nn.Module | None = None,
    ) -> TensorDictBase:
        """Preselect the population TensorDict ``[n]`` (see the class) once the surrogate is
        warm and there is an elite to protect (or protection is off); before that, mark it
        for a real evaluation unchanged.

        Keyword Args:
            elite: the recorded elite (a one-individual :class:`Population`; default: the
                champion of :attr:`record` in a trainer, else the best ``"real"``
                ``"fitness"`` of the input, if any).
            center: the actor the candidates perturb (default: :attr:`rl_actor` for
                ``candidates="rl"``, the recorded elite for ``"best"``).

        Raises:
            ValueError: no actor to perturb (``candidates="rl"`` without ``rl_actor`` or
                ``center``; ``"best"`` without an elite or ``center``).
        """
        keys = self.tensor_keys
        population = self.population(tensordict)
        n = len(population)
        self.real_generations += 1
        if elite is None:
            elite = self._recorded_elite(tensordict, population)
        if center is None and self.candidates != "distribution":
            center = self.rl_actor if self.candidates == "rl" else elite
        if center is None and self.candidates == "rl":
            raise ValueError("IndividualControl: candidates='rl' needs rl_actor= (at construction) or center=")
        if not (self.warm() and (elite is not None or not self.elite_protection)):
            tensordict.set(keys.fitness, torch.full((n,), float("nan")))
            tensordict.set(keys.real, torch.ones(n, dtype=torch.bool))
            return tensordict
        if center is None and self.candidates == "best":
            raise ValueError(
                "IndividualControl: candidates='best' needs real fitness in the input (an elite) or center="
            )
        pre = self.preselect(
            population,
            self.make_candidates(population, center),
            elite if self.elite_protection else None,
            score_elite=self.track_accuracy,
        )
        out = population_td(
            pre.population, fitness=torch.full((n,), float("nan")), real=torch.ones(n, dtype=torch.bool)
        )
        if not pre.fallback:
            out.set("surrogate_fitness", pre.fitness)
        if keys.params != "params":
            out.rename_key_("params", keys.params)
        for default, key in (("fitness", keys.fitness), ("real", keys.real)):
            if key != default:
                out.rename_key_(default, key)
        index = torch.cat([pre.index, torch.full((n - len(pre.index),), -1, dtype=torch.long)])
        out.set("pool_index", index)
        out.set("candidate", index >= n)
        return out

    def _recorded_elite(self, tensordict: TensorDictBase, population: Population) -> Population | None:
        """The elite: :attr:`record`'s champion in a trainer, else the input's best real one."""
        if self.record is not None:
            return self.record.champion
        keys = self.tensor_keys
        if keys.fitness not in tensordict.keys(True):
            return None
        n = len(population)
        real = tensordict.get(keys.real) if keys.real in tensordict.keys(True) else torch.ones(n, dtype=torch.bool)
        fit = torch.where(real, tensordict.get(keys.fitness), torch.tensor(float("-inf")))
        return population[[int(torch.argmax(fit))]] if bool(torch.isfinite(fit).any()) else None
