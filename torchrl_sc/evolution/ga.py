"""ERL's genetic algorithm (SSNE) on a stacked-parameter population.

Khadka & Tumer, "Evolution-Guided Policy Gradient in Reinforcement Learning" (NeurIPS 2018),
``core/mod_neuro_evo.py`` of the official ERL code and of the authors' SERL scripts. One
:meth:`ERLGeneticAlgorithm.step` is one ``SSNE.epoch``: rank, tournament-select, copy elites,
refill the unselected slots from (elite, offspring) pairs and cross them over, mutate
everyone but the new elites.

All parameter work is batched over individuals: elite copies and clones are one indexed
gather/scatter per leaf, crossover runs on all pairs at once, mutation on all individuals
at once (the operators: :mod:`torchrl_sc.evolution.operators`). Only the bookkeeping of
*indices* (ten integers) is Python, as in the reference.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.devices import rand, randperm
from torchrl_sc.evolution.operators import crossover_rows, draw_below, ssne_mutate
from torchrl_sc.population import Population

__all__ = [
    "ERLGeneticAlgorithm",
    "GAResult",
    "num_elites",
    "protect_elite",
    "replacement_slot",
    "rl_sync_slot",
]


def num_elites(population_size: int, elite_fraction: float) -> int:
    """ERL's elite count: ``int(elite_fraction * n)``, at least 1."""
    return max(1, int(elite_fraction * population_size))


@dataclass
class GAResult:
    """What one GA step did, in slot indices.

    Attributes:
        elite_sources: pre-step indices ranked as elites (best first).
        elites: post-step slots that hold the unchanged copies of ``elite_sources``
            (``elites[i]`` holds ``elite_sources[i]``). These slots are never mutated.
        selected: pre-step indices that won a tournament (unique).
        discarded: pre-step indices neither elite nor selected; their slots were refilled.
        mutated: post-step slots that were mutated.
        refilled: post-step slots refilled from the unselected ones (crossover or
            distillation children), in the order of the reference's ``unselects`` list
            after the step (ERL's odd-count duplicate last); the RL sync's fallback slot is
            the last one (:func:`rl_sync_slot`).
        replace_order: post-step slots in the order they should be overwritten by an
            outside copy (RL sync, elite protection); ``None``: worst fitness first.
        protected: the slot where elite protection put the recorded elite back
            (:func:`protect_elite`; ``None``: no protection this step).

    Examples:
        >>> res = GAResult(elite_sources=[2], elites=[0], selected=[1, 2], discarded=[0])
        >>> res.role_of(2), res.role_of(1), res.role_of(0)
        ('elite', 'selected', 'discarded')
    """

    elite_sources: list[int]
    elites: list[int]
    selected: list[int]
    discarded: list[int]
    mutated: list[int] = field(default_factory=list)
    refilled: list[int] = field(default_factory=list)
    replace_order: list[int] | None = None
    protected: int | None = None

    def role_of(self, index: int) -> str:
        """``"elite"``, ``"selected"`` or ``"discarded"`` for a pre-step index (ERL's RL
        selection-rate bookkeeping, Fig. 8)."""
        if index in self.elite_sources:
            return "elite"
        if index in self.selected:
            return "selected"
        return "discarded"


def replacement_slot(fitness: torch.Tensor, ga: GAResult | None, protected: Sequence[int] = ()) -> int:
    """The slot an outside copy (elite protection, RL sync of CEM-RL-like steps) overwrites
    after an evolution step: the worst by ``fitness`` (the step's input ranking) that holds
    neither a new elite of ``ga`` nor a ``protected`` slot; a step that gives a
    ``replace_order`` (CEM: fresh samples have no fitness) is followed in that order.

    Examples:
        >>> res = GAResult(elite_sources=[2], elites=[0], selected=[1, 2], discarded=[0])
        >>> replacement_slot(torch.tensor([0.0, 1.0, 2.0]), res)
        1
    """
    taken = set(protected) | (set(ga.elites) if ga is not None else set())
    order = ga.replace_order if ga is not None else None
    if order is None:
        order = torch.argsort(torch.as_tensor(fitness), stable=True).tolist()
    for slot in order:
        if slot not in taken:
            return slot
    raise RuntimeError("every slot is protected (elites); nothing can be replaced")


def protect_elite(
    population: Population, fitness: torch.Tensor, result: GAResult, elite: Population | None
) -> GAResult:
    """Elite protection after an evolution step ranked by the surrogate (Section 4.2.3):
    ``elite`` (the best actor of the latest real evaluation) replaces the individual at
    :func:`replacement_slot` (the worst by ``fitness`` that holds no new elite of the
    step), recorded as ``result.protected``. ``elite=None``: nothing is done. The evolution
    steps call it with their ``protect=`` argument.

    Examples:
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=3)
        >>> elite = Population.from_factory(lambda: make_actor(3, 1), n=1)
        >>> res = GAResult(elite_sources=[2], elites=[0], selected=[1, 2], discarded=[0])
        >>> protect_elite(pop, torch.tensor([0.0, 1.0, 2.0]), res, elite).protected
        1
    """
    if elite is not None:
        slot = replacement_slot(fitness, result)
        population.replace(slot, elite)
        result.protected = slot
    return result


def rl_sync_slot(fitness: torch.Tensor, ga: GAResult | None) -> int:
    """The slot the RL actor's copy replaces after a real evaluation, as the authors'
    SERL scripts (``SERL-G.py`` / ``SERL-I.py``): the worst individual of the evaluation
    before the evolution step, unless that slot now holds a new elite; then the last slot
    the step refilled from unselected individuals (``unselects[-1]``), else the last new
    elite. A step with a ``replace_order`` (CEM) uses :func:`replacement_slot`.

    Examples:
        >>> res = GAResult(elite_sources=[2], elites=[0], selected=[1, 2], discarded=[0, 3], refilled=[3])
        >>> rl_sync_slot(torch.tensor([0.0, 1.0, 2.0, 0.5]), res)  # slot 0 now holds the elite
        3
    """
    if ga is None or ga.replace_order is not None:
        return replacement_slot(fitness, ga)
    worst = int(torch.argmin(torch.as_tensor(fitness)))  # the first minimum, as list.index(min(...))
    if worst not in ga.elites:
        return worst
    return ga.refilled[-1] if ga.refilled else ga.elites[-1]


class ERLGeneticAlgorithm:
    """The SSNE genetic algorithm of ERL, as an ask/tell-free ``step(population, fitness)``.

    Fitness is maximised. Every call mutates ``population.params`` in place and returns a
    :class:`GAResult` naming which indices were elites, selected and discarded.

    The population size ``n`` is the stepped population's (at least 2, the ``pop_size``
    rule); nothing here stores it.

    Args:
        elite_fraction: fraction of elites in ``(0, 1)`` (Table 3); ``int(f * n)``, min 1.

    Keyword Args:
        tournament_size: rank-based tournament size (ERL: 3).
        mutation_prob: probability that a non-elite individual is mutated (Table 2: 0.9).
        crossover_prob: probability that a pair of selected individuals is crossed over
            (ERL's ``crossover_prob``; 0.0 in ERL and SERL).
        mutation_strength: std factor of the normal mutation (Table 2: 0.1).
        generator: a :class:`torch.Generator` for reproducible steps, on any device
            (best: the population's; selection draws stay on it, mutation and crossover
            draws are moved to the parameters' device).

    Examples:
        >>> from torchrl_sc.population import Population, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=10)
        >>> ga = ERLGeneticAlgorithm(0.3)
        >>> res = ga.step(pop, torch.arange(10.0))
        >>> res.elite_sources
        [9, 8, 7]
    """

    def __init__(
        self,
        elite_fraction: float,
        *,
        tournament_size: int = 3,
        mutation_prob: float = TABLE2.mutation_prob,
        crossover_prob: float = 0.0,
        mutation_strength: float = TABLE2.mutation_strength,
        generator: torch.Generator | None = None,
    ) -> None:
        self.elite_fraction = checks.check("elite_fraction", elite_fraction)
        self.tournament_size = checks.check("tournament_size", tournament_size)
        self.mutation_prob = checks.check("mutation_prob", mutation_prob)
        self.crossover_prob = checks.check("crossover_prob", crossover_prob)
        self.mutation_strength = mutation_strength
        self.generator = generator

    def check_population(self, population: Population) -> int:
        """The size ``n`` of a population this algorithm can step (the ``pop_size`` rule).

        Args:
            population: the population to step.

        Raises:
            ConfigError: fewer than 2 individuals.

        Examples:
            >>> from torchrl_sc.population import make_actor
            >>> ERLGeneticAlgorithm(0.3).check_population(Population.from_factory(lambda: make_actor(3, 1), 1))
            Traceback (most recent call last):
            ...
            torchrl_sc.configs.checks.ConfigError: pop_size: must be an integer >= 2, got 1
        """
        return checks.check("pop_size", len(population))

    def _choice(self, options: list[int]) -> int:
        return options[int(draw_below(len(options), (1,), self.generator))]

    def select(self, fitness: torch.Tensor) -> tuple[list[int], list[int], list[int]]:
        """Rank, elites and tournament selection of ``n = len(fitness)`` individuals:
        ``(elites, selected, unselected)``."""
        n = fitness.numel()
        elite_count = num_elites(n, self.elite_fraction)
        rank = torch.argsort(fitness, descending=True, stable=True).tolist()
        elites = rank[:elite_count]
        draws = draw_below(n, (n - elite_count, self.tournament_size), self.generator)
        winners = draws.min(1).values.tolist()
        selected = sorted({rank[w] for w in winners})
        if len(selected) % 2:
            selected.append(self._choice(selected))
        unselected = [i for i in range(n) if i not in selected and i not in elites]
        perm = randperm(len(unselected), generator=self.generator).tolist()
        return elites, selected, [unselected[p] for p in perm]

    def check(self, population: Population, fitness: torch.Tensor) -> torch.Tensor:
        """Validate a step's inputs; return the fitness as a float64 ``[n]`` tensor."""
        n = self.check_population(population)
        fitness = torch.as_tensor(fitness, dtype=torch.float64).reshape(-1)
        if fitness.numel() != n:
            raise ValueError(f"fitness must have {n} entries (one per individual), got {fitness.numel()}")
        if not torch.isfinite(fitness).all():
            raise ValueError("fitness must be finite")
        return fitness

    @staticmethod
    def elite_slots(elites: list[int], pool: list[int], offspring: list[int]) -> list[int]:
        """The slot each elite is copied into: the next free (unselected) slot of ``pool``,
        else the next selected one of ``offspring`` (both lists are consumed in place)."""
        return [pool.pop(0) if pool else offspring.pop(0) for _ in elites]

    def mutation_mask(self, n: int, elite_slots: list[int]) -> torch.Tensor:
        """``[n]`` which individuals to mutate: each with probability ``mutation_prob``,
        never a new elite's slot (drawn on the generator's device)."""
        mask = rand(n, generator=self.generator) < self.mutation_prob
        mask[torch.tensor(elite_slots, dtype=torch.long, device=mask.device)] = False
        return mask

    @torch.no_grad()
    def step(self, population: Population, fitness: torch.Tensor, *, protect: Population | None = None) -> GAResult:
        """One generation of SSNE on ``population`` (in place), ranked by ``fitness``;
        ``protect``: an elite put back afterwards (:func:`protect_elite`)."""
        ranking = fitness
        fitness = self.check(population, fitness)
        params = population.params
        elites, selected, unselected = self.select(fitness)
        offspring, pool = list(selected), list(unselected)
        # Elitism: copy each elite into a free slot. Sources are gathered before any write,
        # so no elite is overwritten before it is copied.
        elite_slots = self.elite_slots(elites, pool, offspring)
        params[torch.tensor(elite_slots)] = params[torch.tensor(elites)].clone()
        refilled = self._refill(params, pool, elite_slots, offspring)
        if self.crossover_prob > 0 and len(offspring) >= 2:  # ERL: crossover_prob = 0
            self._cross_selected(params, offspring)
        mask = self.mutation_mask(len(population), elite_slots)  # everyone but the new elites
        ssne_mutate(params, mask, mutation_strength=self.mutation_strength, generator=self.generator)
        result = GAResult(
            elite_sources=elites,
            elites=elite_slots,
            selected=selected,
            discarded=list(unselected),
            mutated=mask.nonzero().flatten().tolist(),
            refilled=refilled,
        )
        return protect_elite(population, ranking, result, protect)

    def _refill(
        self, params: TensorDictBase, pool: list[int], elite_slots: list[int], offspring: list[int]
    ) -> list[int]:
        """Refill the ``pool`` slots with pairs cloned from (new elite, offspring) and
        crossed over; returns the refilled slots in the reference's ``unselects`` order.
        With an odd count the reference pairs the last slot with a duplicate slot (appended
        to ``unselects``); here that duplicate's second result is dropped."""
        refilled = list(pool)
        if not pool:
            return refilled
        dest_a, dest_b = pool[0::2], pool[1::2]
        keep_last_b = len(dest_b) >= len(dest_a)
        if not keep_last_b:
            dest_b.append(self._choice(pool))
            refilled.append(dest_b[-1])
        src_a = [self._choice(elite_slots) for _ in dest_a]
        src_b = [self._choice(offspring) if offspring else self._choice(elite_slots) for _ in dest_b]
        child_a = params[torch.tensor(src_a)].clone()
        child_b = params[torch.tensor(src_b)].clone()
        crossover_rows(child_a, child_b, generator=self.generator)
        params[torch.tensor(dest_a)] = child_a
        if not keep_last_b:
            dest_b, child_b = dest_b[:-1], child_b[:-1]
        if dest_b:
            params[torch.tensor(dest_b)] = child_b
        return refilled

    def _cross_selected(self, params: TensorDictBase, offspring: list[int]) -> None:
        """ERL's optional crossover of the selected pairs, each with ``crossover_prob``."""
        pa, pb = offspring[0::2], offspring[1::2]
        m = min(len(pa), len(pb))
        do = (rand(m, generator=self.generator) < self.crossover_prob).tolist()
        pa = [p for p, d in zip(pa[:m], do) if d]
        pb = [p for p, d in zip(pb[:m], do) if d]
        if pa:
            ca, cb = params[torch.tensor(pa)].clone(), params[torch.tensor(pb)].clone()
            crossover_rows(ca, cb, generator=self.generator)
            params[torch.tensor(pa)] = ca
            params[torch.tensor(pb)] = cb

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state() if self.generator is not None else None}

    def load_state_dict(self, state_dict: dict) -> None:
        if self.generator is not None and state_dict.get("generator") is not None:
            self.generator.set_state(state_dict["generator"])
