"""PDERL's genetic operators on a stacked-parameter population.

Bodnar, Day & Lio, "Proximal Distilled Evolutionary Reinforcement Learning" (AAAI 2020),
reference code ``crisbodnar/pderl`` (``core/mod_neuro_evo.py``, ``core/ddpg.py``):

* **genetic memory** (:class:`~torchrl_sc.population.GeneticMemory`): every individual keeps
  the newest 8,000 states it visited; copies of an individual copy its memory;
* **distillation crossover** (:func:`~torchrl_sc.evolution.distillation.distillation_crossover`): the child starts as a copy
  of the less fit parent and is trained by Q-filtered behaviour cloning on the newest half
  memory of each parent: on each state the target action is the action of the parent the
  critic values higher;
* **proximal mutation** (:func:`proximal_mutation`): Gaussian noise on the weight matrices,
  divided per parameter by the sensitivity of the actor's outputs to that parameter over a
  batch of the individual's own states;
* **selection** (:class:`PDERLGeneticAlgorithm`): ERL's ranking, elitism and tournament;
  unselected slots are refilled by distillation children of pairs of (new elites +
  selected) ranked by the sum of their fitness; everyone but the new elites is mutated.

All operators are batched over individuals: every child is trained at the same time (one
vmapped forward/backward per step, one Adam over the stacked children, which is exactly
``K`` independent Adams because Adam is element-wise), and the sensitivities of every
mutated individual come from one ``vmap(jacrev(...))``.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.devices import randn
from torchrl_sc.evolution.distillation import DistillationStats, distillation_crossover
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, GAResult, protect_elite
from torchrl_sc.population import Population

__all__ = ["PDERLGeneticAlgorithm", "proximal_mutation", "proximal_scale"]


def _weight_keys(params: TensorDictBase) -> list:
    # PDERL perturbs weight matrices only (2-D per individual): not biases, not LayerNorm.
    return [k for k in sorted(params.keys(True, True), key=str) if params.get(k).ndim == 3]


def proximal_scale(
    population: Population,
    params: TensorDictBase,
    states: torch.Tensor,
    mask: torch.Tensor | None = None,
) -> TensorDictBase:
    """Per-parameter sensitivity of each individual's outputs (PDERL's ``safe_mutate``):
    ``s_j = sqrt(sum_o (sum_b d pi(s_b)_o / d theta_j)^2)``, set to 1 where it is 0 and
    clamped below at 0.01, for the weight matrices.

    Args:
        population: supplies the architecture.
        params: stacked parameters ``[m]``.
        states: ``[m, B, obs_dim]``, each individual's own states.
        mask: ``[m, B]`` bool, the states each individual's sum over ``b`` counts (default:
            all). Individuals with fewer states than ``B`` are padded and masked, so each
            sums over its own batch, as PDERL mutates one individual at a time.

    Returns:
        A TensorDict ``[m]`` with one scale tensor per weight matrix.
    """
    keys = _weight_keys(params)

    if mask is None:
        mask = torch.ones(states.shape[:2], dtype=torch.bool, device=states.device)
    weight = mask.to(states.dtype)[..., None]  # x * 1.0 is exact: unmasked sums are unchanged

    def summed_output(p: TensorDictBase, obs: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        with p.to_module(population.template):
            return (population.template(obs) * w).sum(0)

    def jac(p: TensorDictBase, obs: torch.Tensor, w: torch.Tensor) -> TensorDictBase:
        return torch.func.jacrev(summed_output)(p, obs, w)

    jacobian = torch.vmap(jac)(params, states, weight)  # leaves [m, out, *shape]
    out = {}
    for key in keys:
        j = jacobian.get(key)
        s = j.pow(2).sum(1).sqrt()
        s = torch.where(s == 0, torch.ones_like(s), s).clamp_min(0.01)
        out[key] = s
    return TensorDict(out, batch_size=params.batch_size)


def proximal_mutation(
    population: Population,
    slots: list[int] | torch.Tensor,
    *,
    magnitude: float = TABLE2.mutation_mag,
    batch_size: int = TABLE2.mutation_batch_size,
    generator: torch.Generator | None = None,
) -> None:
    """Proximal (safe) mutation of ``slots``, in place: ``theta += N(0, magnitude^2) / s``
    with ``s`` from :func:`proximal_scale` over ``min(batch_size, count)`` of the
    individual's own states. Individuals with an empty memory are left unchanged.

    Examples:
        >>> from torchrl_sc.population import GeneticMemory, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), 2)
        >>> pop.memory = GeneticMemory(2, 32, 3)
        >>> pop.memory.push(torch.arange(40) % 2, torch.randn(40, 3))
        >>> before = pop.flat()
        >>> proximal_mutation(pop, [1], generator=torch.Generator().manual_seed(0))
        >>> torch.equal(pop.flat()[0], before[0]), torch.equal(pop.flat()[1], before[1])
        (True, False)
    """
    if population.memory is None:
        raise ValueError("proximal_mutation needs a population with a genetic memory")
    slots = torch.as_tensor(slots, dtype=torch.long).reshape(-1).to(population.memory.device)
    slots = slots[population.memory.count[slots] > 0]
    if not len(slots):
        return
    # PDERL: min(batch_size, count) of each individual's own states. ``sample`` puts a row's
    # states first, without replacement, then pads a shorter row with repeats; the mask
    # leaves the padding out of that row's sum (one batched Jacobian for all of them)
    own = population.memory.count[slots].clamp(max=batch_size)
    batch = int(own.max())
    states = population.memory.sample(slots, batch, generator)
    mask = torch.arange(batch, device=own.device) < own[:, None]
    params = population.params[slots]
    scale = proximal_scale(population, params, states, mask)
    with torch.no_grad():
        for key in scale.keys(True, True):
            s = scale.get(key)
            noise = randn(s.shape, generator=generator, device=s.device) * magnitude
            w = population.params.get(key)
            w[slots] = w[slots] + noise / s


class PDERLGeneticAlgorithm(ERLGeneticAlgorithm):
    """PDERL's evolution step (``SSNE.epoch`` with ``-distil -proximal_mut``).

    Ranking, elites and tournament selection are ERL's (:meth:`select`). Each elite is
    copied, with its genetic memory, into a free slot; the remaining unselected slots are
    filled, in turn, by distillation children of the pairs of (new elites + selected)
    ranked by the sum of their fitness (``distil_type="fitness"``; which fitness a new
    elite's slot has there is ``pairing``); everyone but the new elites is proximally mutated
    with probability ``mutation_prob``. PDERL's ``crossover_prob`` is 0, so selected
    individuals are not crossed.

    Args:
        elite_fraction: as in :class:`ERLGeneticAlgorithm` (Table 3); the population size
            is the stepped population's.
        critic: the RL critic that filters the distillation targets.

    Keyword Args:
        mutation_prob: Table 2 (0.9).
        mutation_magnitude: PDERL's ``mut_mag`` (0.05).
        mutation_batch_size, distillation_epochs, crossover_batch_size, genetic_actor_lr:
            Table 2 (256, 12, 128, 1e-3).
        pairing: the fitness a new elite's slot is ranked by when pairing: ``"actor"``
            (default) the elite's own, so an elite's copy and the elite itself (when it was
            also selected) can be paired, a child of one actor; ``"reference"`` PDERL's code,
            ``fitness_evals[slot]``: the fitness of the individual the copy overwrote
            (``docs/pderl.md``, difference 1, with what each does to the pairs).
        generator: a :class:`torch.Generator`.

    Examples:
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from torchrl_sc.population import GeneticMemory, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), 4)
        >>> pop.memory = GeneticMemory(4, 32, 3)
        >>> pop.memory.push(torch.arange(64) % 4, torch.randn(64, 3))
        >>> ga = PDERLGeneticAlgorithm(0.25, make_critic(3, 1), distillation_epochs=1)
        >>> ga.step(pop, torch.arange(4.0)).elite_sources
        [3]
    """

    def __init__(
        self,
        elite_fraction: float,
        critic: nn.Module,
        *,
        mutation_prob: float = TABLE2.mutation_prob,
        mutation_magnitude: float = TABLE2.mutation_mag,
        mutation_batch_size: int = TABLE2.mutation_batch_size,
        distillation_epochs: int = TABLE2.distillation_epochs,
        crossover_batch_size: int = TABLE2.crossover_batch_size,
        genetic_actor_lr: float = TABLE2.genetic_actor_lr,
        pairing: Literal["actor", "reference"] = "actor",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(elite_fraction, mutation_prob=mutation_prob, generator=generator)
        # the config's names of these values (pderl.*): one rule each
        checks.check("pderl.mutation_batch", mutation_batch_size)
        checks.check("pderl.distill_epochs", distillation_epochs)
        checks.check("pderl.distill_batch", crossover_batch_size)
        checks.check("pderl.mutation_mag", mutation_magnitude)
        checks.check("pderl.distill_lr", genetic_actor_lr)
        checks.check("pderl.pairing", pairing)
        self.pairing = pairing
        self.critic = critic
        self.mutation_magnitude = mutation_magnitude
        self.mutation_batch_size = mutation_batch_size
        self.distillation_epochs = distillation_epochs
        self.crossover_batch_size = crossover_batch_size
        self.genetic_actor_lr = genetic_actor_lr
        self.last_distillation: DistillationStats | None = None

    @staticmethod
    def fitness_pairs(genomes: list[int], fitness: torch.Tensor) -> list[tuple[int, int]]:
        """All pairs of ``genomes`` as ``(fitter, weaker)``, by decreasing fitness sum
        (PDERL's ``sort_groups_by_fitness``; stable for equal sums)."""
        groups = []
        for i, first in enumerate(genomes):
            for second in genomes[i + 1 :]:
                fa, fb = float(fitness[first]), float(fitness[second])
                pair = (second, first) if fa < fb else (first, second)
                groups.append((pair, fa + fb))
        groups.sort(key=lambda g: g[1], reverse=True)
        return [g[0] for g in groups]

    def distillation_pairs(
        self, fitness: torch.Tensor, elites: list[int], elite_slots: list[int], offspring: list[int]
    ) -> list[tuple[int, int]]:
        """The parent pairs of the distillation children, ``(fitter, weaker)`` slots by
        decreasing fitness sum (:meth:`fitness_pairs`), of the new elites' slots
        (``elite_slots``, copies of ``elites``) and the selected ``offspring``, after the
        elites were copied. A new elite's slot is ranked by the elite's own fitness
        (``pairing="actor"``) or by the fitness of the individual it overwrote
        (``"reference"``, PDERL's ``sort_groups_by_fitness(new_elitists + offsprings, fitness_evals)``).

        Args:
            fitness: ``[n]`` the generation's fitness (float64, as :meth:`check` returns it).
            elites: the elites' slots before copying, best first.
            elite_slots: the slot each elite was copied into (:meth:`elite_slots`).
            offspring: the selected slots that were not given to an elite.

        Examples:
            >>> from torchrl_sc.agents.ddpg import make_critic
            >>> fitness = torch.tensor([5.0, 1.0, 4.0, 0.0])  # 0 is the elite, copied to slot 3
            >>> [PDERLGeneticAlgorithm(0.25, make_critic(3, 1), pairing=p).distillation_pairs(fitness, [0], [3], [0, 2])[0]
            ...  for p in ("actor", "reference")]
            [(3, 0), (0, 2)]
        """
        slot_fitness = fitness.clone()
        if self.pairing == "actor":  # what each slot now holds; "reference": what it held
            slot_fitness[torch.tensor(elite_slots)] = fitness[torch.tensor(elites)]
        return self.fitness_pairs(elite_slots + offspring, slot_fitness)

    def step(  # type: ignore[override]
        self, population: Population, fitness: torch.Tensor, *, protect: Population | None = None
    ) -> GAResult:
        """One PDERL generation on ``population`` (in place), ranked by ``fitness``;
        ``protect``: an elite put back afterwards (:func:`~torchrl_sc.evolution.ga.protect_elite`)."""
        if population.memory is None:
            raise ValueError("PDERL needs a population with a genetic memory (population.memory)")
        ranking = fitness
        fitness = self.check(population, fitness)
        elites, selected, unselected = self.select(fitness)
        offspring, pool = list(selected), list(unselected)
        elite_slots = self.elite_slots(elites, pool, offspring)
        population.replace(elite_slots, population[elites])
        self.last_distillation = None
        pairs = self.distillation_pairs(fitness, elites, elite_slots, offspring) if pool else []
        if pairs:
            chosen = [pairs[i % len(pairs)] for i in range(len(pool))]
            children, self.last_distillation = distillation_crossover(
                population,
                [p[0] for p in chosen],
                [p[1] for p in chosen],
                self.critic,
                epochs=self.distillation_epochs,
                batch_size=self.crossover_batch_size,
                lr=self.genetic_actor_lr,
                generator=self.generator,
            )
            population.replace(pool, children)
        mutated = self.mutation_mask(len(population), elite_slots).nonzero().flatten()
        proximal_mutation(
            population,
            mutated,
            magnitude=self.mutation_magnitude,
            batch_size=self.mutation_batch_size,
            generator=self.generator,
        )
        result = GAResult(
            elite_sources=elites,
            elites=elite_slots,
            selected=selected,
            discarded=list(unselected),
            mutated=mutated.tolist(),
            refilled=list(pool),
        )
        return protect_elite(population, ranking, result, protect)
