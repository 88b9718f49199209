"""PDERL's genetic operators on a stacked-parameter population.

Bodnar, Day & Lio, "Proximal Distilled Evolutionary Reinforcement Learning" (AAAI 2020),
reference code ``crisbodnar/pderl`` (``core/mod_neuro_evo.py``, ``core/ddpg.py``):

* **genetic memory** (:class:`~torchrl_sc.population.GeneticMemory`): every individual keeps
  the newest 8,000 states it visited; copies of an individual copy its memory;
* **distillation crossover** (:func:`distillation_crossover`): the child starts as a copy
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

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.devices import rand, randn, randperm
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, GAResult, protect_elite
from torchrl_sc.optim import make_adam, stacked_params
from torchrl_sc.population import GeneticMemory, Population

__all__ = [
    "DistillationStats",
    "PDERLGeneticAlgorithm",
    "distillation_crossover",
    "proximal_mutation",
    "proximal_scale",
    "q_filter_targets",
]


def _q(critic: nn.Module, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    td = TensorDict({"observation": obs, "action": action}, batch_size=obs.shape[:-1])
    return critic(td).get("state_action_value").squeeze(-1)


@torch.no_grad()
def q_filter_targets(
    population: Population,
    parent_a: TensorDictBase,
    parent_b: TensorDictBase,
    states: torch.Tensor,
    critic: nn.Module,
) -> torch.Tensor:
    """PDERL's Q-filter: for each child ``k`` and state ``s`` the action of the parent the
    critic prefers, ``a(s) = pi_a(s) if Q(s, pi_a(s)) > Q(s, pi_b(s)) else pi_b(s)`` (ties
    go to ``b``, as in ``GeneticAgent.update_parameters``).

    The parents and the critic do not change during a crossover, so the targets of all of a
    child's training states are computed once, in one batched pass, instead of per batch.

    Args:
        population: supplies the architecture.
        parent_a, parent_b: stacked parameters ``[K]`` of each child's parents.
        states: ``[K, S, obs_dim]``.
        critic: ``(observation, action) -> state_action_value``.

    Returns:
        ``[K, S, action_dim]`` target actions.
    """
    act_a = population.apply(parent_a, states)
    act_b = population.apply(parent_b, states)
    qa, qb = _q(critic, states, act_a), _q(critic, states, act_b)
    return torch.where((qa > qb)[..., None], act_a, act_b)


@dataclass
class DistillationStats:
    """What one batched distillation did."""

    steps: int
    first_loss: float
    last_loss: float


def distillation_crossover(
    population: Population,
    fitter: list[int],
    weaker: list[int],
    critic: nn.Module,
    *,
    epochs: int = TABLE2.distillation_epochs,
    batch_size: int = TABLE2.crossover_batch_size,
    lr: float = TABLE2.genetic_actor_lr,
    generator: torch.Generator | None = None,
) -> tuple[Population, DistillationStats]:
    """Distillation crossover (PDERL, Section 4.1) for ``K`` parent pairs at once.

    Child ``k`` starts as a copy of ``weaker[k]`` and receives the newest
    ``capacity // 2`` states of each parent's genetic memory, shuffled (PDERL). For ``epochs`` passes of
    ``len(memory) // batch_size`` steps (each pass one random order of those states) it
    takes one Adam step per batch of ``batch_size`` states (fresh Adam, ``lr``) on PDERL's loss
    ``sum((pi_child(s) - a(s))^2) + mean(pi_child(s)^2)`` with ``a`` from
    :func:`q_filter_targets`.

    Args:
        population: holds the parents (``population.memory`` must be set).
        fitter, weaker: parent slots; ``fitter[k]`` has the higher fitness.
        critic: the RL critic.

    Keyword Args:
        epochs, batch_size, lr: Table 2 (12, 128, 1e-3).
        generator: for the batch draws.

    Returns:
        ``(children, stats)``: a population of ``K`` children carrying their distillation
        memory, and loss statistics.

    Examples:
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from torchrl_sc.population import GeneticMemory, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(3, 1), 2)
        >>> pop.memory = GeneticMemory(2, 32, 3)
        >>> pop.memory.push(torch.arange(64) % 2, torch.randn(64, 3))
        >>> children, stats = distillation_crossover(pop, [0], [1], make_critic(3, 1), epochs=2, batch_size=8)
        >>> len(children), int(children.memory.count[0]), stats.steps
        (1, 32, 8)
    """
    if population.memory is None:
        raise ValueError("distillation_crossover needs a population with a genetic memory")
    if len(fitter) != len(weaker) or not fitter:
        raise ValueError("fitter and weaker must be non-empty lists of equal length")
    mem = population.memory
    half = mem.capacity // 2
    a = torch.as_tensor(fitter)
    b = torch.as_tensor(weaker)
    child_mem = mem.latest(a, half).cat(mem.latest(b, half))
    # merge the two halves of each child into one right-aligned row of capacity 2 * half,
    # shuffled as PDERL's ``new_agent.buffer.shuffle()``: the child's "newest" states
    # (what its own children inherit) are then a random mix of both parents' states
    K = len(fitter)
    merged = GeneticMemory(K, mem.capacity, mem.states.shape[-1], dtype=mem.states.dtype, device=mem.device)
    for k in range(K):  # K <= n rows of bookkeeping
        part = torch.cat([child_mem.valid(k), child_mem.valid(K + k)])
        part = part[randperm(len(part), generator=generator, device=part.device)]
        merged.states[k, merged.capacity - len(part) :] = part
        merged.count[k] = len(part)
    merged._sources = mem._sources

    children = population[weaker]
    children.memory = merged
    counts = merged.count
    bs = torch.clamp(counts, max=batch_size)
    iters = torch.where(bs > 0, counts // bs.clamp_min(1), torch.zeros_like(counts))
    steps = iters * epochs  # per child; children with an empty memory stay copies
    total = int(steps.max()) if K else 0
    if total == 0:
        return children, DistillationStats(0, float("nan"), float("nan"))

    rows = torch.arange(K, device=mem.device)
    # Q-filtered targets of every stored state, computed once (rows and slots without
    # states get targets too; they are never trained on)
    targets = q_filter_targets(population, population.params[a], population.params[b], merged.states, critic)
    params, leaves = stacked_params(children.params)
    optim = make_adam(leaves, lr=lr)
    batch = int(bs.max())
    first = last = float("nan")
    # each child runs its own schedule (PDERL trains one child at a time): epochs of
    # iters[k] batches of bs[k] states, a fresh random order at each of its epochs; a
    # child's rows are padded to the widest batch, and the padding is masked out
    perm = merged.random_order(rows, generator)
    columns = torch.arange(batch, device=mem.device)
    weight = (columns[None, :] < bs[:, None]).to(torch.float32)  # [K, batch]
    for step in range(total):
        active = step < steps
        if step:
            new_epoch = active & (step % iters.clamp_min(1) == 0)
            if new_epoch.any():
                perm[new_epoch] = merged.random_order(rows[new_epoch], generator)
        offset = (step % iters.clamp_min(1)) * bs  # [K]
        pick = perm.gather(1, (offset[:, None] + columns[None, :]).clamp_max(merged.capacity - 1))
        obs = merged.states[rows[:, None], pick]
        target = targets[rows[:, None], pick]
        out = population.apply(params, obs)
        w = weight * active[:, None].to(torch.float32)
        sq = ((out - target) ** 2).sum(2)  # [K, batch]
        # PDERL's loss per batch: sum of squared errors + mean of the squared actions
        per_child = (sq * w).sum(1) + ((out**2).mean(2) * w).sum(1) / bs.clamp_min(1)
        loss = per_child.sum()
        optim.zero_grad(set_to_none=True)
        loss.backward()
        # one Adam over the stacked children is K independent Adams (element-wise), but
        # momentum would keep moving a child whose own steps are over: keep it where it is
        done = ~active
        kept = [leaf.detach()[done].clone() for leaf in leaves] if done.any() else None
        optim.step()
        if kept is not None:
            with torch.no_grad():
                for leaf, value in zip(leaves, kept):
                    leaf[done] = value
        if step == 0 or step == total - 1:
            value = float(per_child.detach()[active].mean())
            first = value if step == 0 else first
            last = value
    with torch.no_grad():
        children.params.update_(params.detach())
    return children, DistillationStats(total, first, last)


def _weight_keys(params: TensorDictBase) -> list:
    # PDERL perturbs weight matrices only (2-D per individual): not biases, not LayerNorm.
    return [k for k in sorted(params.keys(True, True), key=str) if params.get(k).ndim == 3]


def proximal_scale(population: Population, params: TensorDictBase, states: torch.Tensor) -> TensorDictBase:
    """Per-parameter sensitivity of each individual's outputs (PDERL's ``safe_mutate``):
    ``s_j = sqrt(sum_o (sum_b d pi(s_b)_o / d theta_j)^2)``, set to 1 where it is 0 and
    clamped below at 0.01, for the weight matrices.

    Args:
        population: supplies the architecture.
        params: stacked parameters ``[m]``.
        states: ``[m, B, obs_dim]``, each individual's own states.

    Returns:
        A TensorDict ``[m]`` with one scale tensor per weight matrix.
    """
    keys = _weight_keys(params)

    def summed_output(p: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
        with p.to_module(population.template):
            return population.template(obs).sum(0)

    def jac(p: TensorDictBase, obs: torch.Tensor) -> TensorDictBase:
        return torch.func.jacrev(summed_output)(p, obs)

    jacobian = torch.vmap(jac)(params, states)  # leaves [m, out, *shape]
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
    batch = int(min(batch_size, int(population.memory.count[slots].min())))
    states = population.memory.sample(slots, batch, generator)
    params = population.params[slots]
    scale = proximal_scale(population, params, states)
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
    ranked by the sum of their fitness (``distil_type="fitness"``); everyone but the new
    elites is proximally mutated with probability ``mutation_prob``. PDERL's
    ``crossover_prob`` is 0, so selected individuals are not crossed.

    Args:
        elite_fraction: as in :class:`ERLGeneticAlgorithm` (Table 3); the population size
            is the stepped population's.
        critic: the RL critic that filters the distillation targets.

    Keyword Args:
        mutation_prob: Table 2 (0.9).
        mutation_magnitude: PDERL's ``mut_mag`` (0.05).
        mutation_batch_size, distillation_epochs, crossover_batch_size, genetic_actor_lr:
            Table 2 (256, 12, 128, 1e-3).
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
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(elite_fraction, mutation_prob=mutation_prob, generator=generator)
        # the config's names of these values (pderl.*): one rule each
        checks.check("pderl.mutation_batch", mutation_batch_size)
        checks.check("pderl.distill_epochs", distillation_epochs)
        checks.check("pderl.distill_batch", crossover_batch_size)
        checks.check("pderl.mutation_mag", mutation_magnitude)
        checks.check("pderl.distill_lr", genetic_actor_lr)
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

    def step(  # type: ignore[override]
        self, population: Population, fitness: torch.Tensor, *, protect: Population | None = None
    ) -> GAResult:
        """One PDERL generation on ``population`` (in place), ranked by ``fitness``;
        ``protect``: an elite put back afterwards (:func:`~torchrl_sc.evolution.ga.protect_elite`)."""
        if population.memory is None:
            raise ValueError("PDERL needs a population with a genetic memory (population.memory)")
        ranking = fitness
        fitness = self.check(population, fitness)
        n = len(population)
        elites, selected, unselected = self.select(fitness)
        discarded = list(unselected)
        offspring = list(selected)
        pool = list(unselected)
        elite_slots = [pool.pop(0) if pool else offspring.pop(0) for _ in elites]
        population.replace(elite_slots, population[elites])
        # fitness of what each slot now holds (the reference reads the overwritten
        # individual's fitness for a new elite's slot; see docs/pderl.md)
        slot_fitness = fitness.clone()
        slot_fitness[torch.tensor(elite_slots)] = fitness[torch.tensor(elites)]
        self.last_distillation = None
        if pool:
            pairs = self.fitness_pairs(elite_slots + offspring, slot_fitness)
            if pairs:
                chosen = [pairs[i % len(pairs)] for i in range(len(pool))]
                children, stats = distillation_crossover(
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
                self.last_distillation = stats
        mask = rand(n, generator=self.generator) < self.mutation_prob  # on the generator's device
        mask[torch.tensor(elite_slots, dtype=torch.long, device=mask.device)] = False
        mutated = mask.nonzero().flatten()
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
            discarded=discarded,
            mutated=mutated.tolist(),
            refilled=list(pool),
        )
        return protect_elite(population, ranking, result, protect)
