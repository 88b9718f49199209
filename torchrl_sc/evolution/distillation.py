"""PDERL's distillation crossover (Bodnar, Day & Lio, AAAI 2020, Section 4.1), batched over
children.

A child starts as a copy of the less fit parent and is trained by Q-filtered behaviour
cloning on the newest half memory of each parent: on each state the target action is the
action of the parent the critic values higher (:func:`q_filter_targets`). Every child is
trained at the same time: one vmapped forward/backward per step, one Adam over the stacked
children, which is exactly ``K`` independent Adams because Adam is element-wise. Reference:
``crisbodnar/pderl`` (``core/mod_neuro_evo.py``, ``core/ddpg.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.devices import randperm
from torchrl_sc.optim import make_adam, stacked_params
from torchrl_sc.population import GeneticMemory, Population

__all__ = ["DistillationStats", "distillation_crossover", "q_filter_targets"]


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
        >>> from torchrl_sc.population import make_actor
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
    a, b = torch.as_tensor(fitter), torch.as_tensor(weaker)
    merged = _merged_memory(population.memory, a, b, generator)
    children = population[weaker]
    children.memory = merged
    counts = merged.count
    bs = torch.clamp(counts, max=batch_size)
    iters = torch.where(bs > 0, counts // bs.clamp_min(1), torch.zeros_like(counts))
    steps = iters * epochs  # per child; children with an empty memory stay copies
    total = int(steps.max())
    if total == 0:
        return children, DistillationStats(0, float("nan"), float("nan"))
    # Q-filtered targets of every stored state, computed once (rows and slots without
    # states get targets too; they are never trained on)
    targets = q_filter_targets(population, population.params[a], population.params[b], merged.states, critic)
    first, last = _distill(population, children, targets, bs, iters, steps, lr, generator)
    return children, DistillationStats(total, first, last)


def _merged_memory(
    mem: GeneticMemory, a: torch.Tensor, b: torch.Tensor, generator: torch.Generator | None
) -> GeneticMemory:
    """Each child's distillation memory: the newest ``capacity // 2`` states of each of its
    parents ``a[k]``, ``b[k]``, merged into one right-aligned row of capacity ``2 * half``
    and shuffled as PDERL's ``new_agent.buffer.shuffle()``: the child's "newest" states
    (what its own children inherit) are then a random mix of both parents' states."""
    half = mem.capacity // 2
    child_mem = mem.latest(a, half).cat(mem.latest(b, half))
    K = len(a)
    merged = GeneticMemory(K, mem.capacity, mem.states.shape[-1], dtype=mem.states.dtype, device=mem.device)
    for k in range(K):  # K <= n rows of bookkeeping
        part = torch.cat([child_mem.valid(k), child_mem.valid(K + k)])
        part = part[randperm(len(part), generator=generator, device=part.device)]
        merged.states[k, merged.capacity - len(part) :] = part
        merged.count[k] = len(part)
    merged._sources = mem._sources
    return merged


def _distill(
    population: Population,
    children: Population,
    targets: torch.Tensor,
    bs: torch.Tensor,
    iters: torch.Tensor,
    steps: torch.Tensor,
    lr: float,
    generator: torch.Generator | None,
) -> tuple[float, float]:
    """Train ``children`` (in place) towards ``targets`` on their memories: child ``k``
    runs ``steps[k]`` Adam steps, epochs of ``iters[k]`` batches of ``bs[k]`` states, a
    fresh random order at each of its epochs (PDERL trains one child at a time). A child's
    rows are padded to the widest batch and the padding masked out. Returns the mean loss
    of the first and of the last step."""
    merged = children.memory
    K, total = len(children), int(steps.max())
    rows = torch.arange(K, device=merged.device)
    params, leaves = stacked_params(children.params)
    optim = make_adam(leaves, lr=lr)
    first = last = float("nan")
    perm = merged.random_order(rows, generator)
    columns = torch.arange(int(bs.max()), device=merged.device)
    weight = (columns[None, :] < bs[:, None]).to(torch.float32)  # [K, batch]
    for step in range(total):
        active = step < steps
        if step:
            new_epoch = active & (step % iters.clamp_min(1) == 0)
            if new_epoch.any():
                perm[new_epoch] = merged.random_order(rows[new_epoch], generator)
        offset = (step % iters.clamp_min(1)) * bs  # [K]
        pick = perm.gather(1, (offset[:, None] + columns[None, :]).clamp_max(merged.capacity - 1))
        out = population.apply(params, merged.states[rows[:, None], pick])
        w = weight * active[:, None].to(torch.float32)
        sq = ((out - targets[rows[:, None], pick]) ** 2).sum(2)  # [K, batch]
        # PDERL's loss per batch: sum of squared errors + mean of the squared actions
        per_child = (sq * w).sum(1) + ((out**2).mean(2) * w).sum(1) / bs.clamp_min(1)
        optim.zero_grad(set_to_none=True)
        per_child.sum().backward()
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
    return first, last
