"""ERL's variation operators on stacked parameters: crossover of pairs and SSNE mutation.

Khadka & Tumer's ``crossover_inplace`` and ``mutate_inplace`` (``core/mod_neuro_evo.py`` of
the official ERL code), each batched over individuals: :func:`crossover_rows` runs on all
pairs at once, :func:`ssne_mutate` on all masked individuals at once, one pass per weight
leaf. :class:`~torchrl_sc.evolution.ga.ERLGeneticAlgorithm` applies them.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.devices import rand, randint, randn

__all__ = ["crossover_rows", "draw_below", "occurrence_rank", "ssne_mutate"]


def draw_below(
    high: int, size: tuple[int, ...], generator: torch.Generator | None, device: torch.device | None = None
) -> torch.Tensor:
    """Integers uniform in ``[0, high)`` of shape ``size``, as ERL's
    ``fastrand.pcg32bounded(high)``; ``high <= 0`` means "no draws": zeros, and the
    generator is not advanced. Drawn on the generator's device, returned on ``device``
    (default: the generator's).

    Examples:
        >>> draw_below(0, (3,), None).tolist()
        [0, 0, 0]
        >>> bool((draw_below(5, (100,), torch.Generator().manual_seed(0)) < 5).all())
        True
    """
    if high <= 0:
        return torch.zeros(size, dtype=torch.long, device=device if device is not None else _gen_device(generator))
    return randint(high, size, generator=generator, device=device)


def _gen_device(generator: torch.Generator | None) -> torch.device:
    return generator.device if generator is not None else torch.device("cpu")


def occurrence_rank(index: torch.Tensor) -> torch.Tensor:
    """For each entry of ``index``, how many earlier entries hold the same value: the
    round in which :func:`ssne_mutate` applies a draw of an entry drawn more than once.

    Examples:
        >>> occurrence_rank(torch.tensor([4, 2, 4, 4, 2])).tolist()
        [0, 0, 1, 2, 1]
    """
    order = torch.sort(index, stable=True).indices
    sorted_idx = index[order]
    new_group = torch.ones_like(sorted_idx, dtype=torch.bool)
    new_group[1:] = sorted_idx[1:] != sorted_idx[:-1]
    pos = torch.arange(len(sorted_idx), device=index.device)
    group_start = torch.cummax(torch.where(new_group, pos, 0), 0).values
    rank = torch.empty_like(pos)
    rank[order] = pos - group_start
    return rank


def crossover_rows(a: TensorDictBase, b: TensorDictBase, *, generator: torch.Generator | None = None) -> None:
    """ERL's ``crossover_inplace`` on a batch of pairs, in place.

    For each pair and each leaf, ``c ~ U{0, .., 2R-1}`` (weights, ``R`` rows) or
    ``U{0, .., R-1}`` (1-D leaves) exchange events are drawn; each picks a random row and a
    random receiver, which gets the other parent's row. The reference applies the events
    one after the other; once a row has been exchanged both parents hold the same row, so
    only the *first* event that touches a row matters. This is computed for all rows,
    pairs and events at once, which gives the same distribution of outcomes.

    Args:
        a, b: parameter TensorDicts of batch size ``[P]`` (pair ``p`` is ``a[p], b[p]``).

    Keyword Args:
        generator: the random stream, on any device (the draws are moved to the parameters').
    """
    num_pairs = a.batch_size[0]
    for key in a.keys(True, True):
        wa, wb = a.get(key), b.get(key)
        dev = wa.device  # the draws are moved to the parameters' device
        rows = wa.shape[1]
        max_events = 2 * rows if wa.ndim >= 3 else rows
        counts = draw_below(max_events, (num_pairs,), generator, dev)
        event_rows = draw_below(rows, (num_pairs, max_events), generator, dev)
        a_receives = rand((num_pairs, max_events), generator=generator, device=dev) < 0.5
        valid = torch.arange(max_events, device=dev) < counts[:, None]
        # hit[p, e, r]: event e of pair p is valid and touches row r
        hit = valid[..., None] & (event_rows[..., None] == torch.arange(rows, device=dev))
        touched = hit.any(1)  # [P, R]
        first = hit.to(torch.uint8).argmax(1)  # first event touching each row
        a_first = torch.gather(a_receives, 1, first) & touched
        b_first = ~torch.gather(a_receives, 1, first) & touched
        shape = (num_pairs, rows) + (1,) * (wa.ndim - 2)
        a_first, b_first = a_first.view(shape), b_first.view(shape)
        new_a = torch.where(a_first, wb, wa)
        new_b = torch.where(b_first, wa, wb)
        wa.copy_(new_a)
        wb.copy_(new_b)


def ssne_mutate(
    params: TensorDictBase,
    mask: torch.Tensor,
    *,
    mutation_frac: float = 0.1,
    mutation_strength: float = TABLE2.mutation_strength,
    super_mutation_prob: float = 0.05,
    super_mutation_strength: float = 10.0,
    reset_prob: float = 0.05,
    weight_limit: float = 1e6,
    generator: torch.Generator | None = None,
) -> None:
    """ERL's ``mutate_inplace`` for the individuals where ``mask`` is true, in place.

    For each weight matrix (2-D leaf per individual; biases and LayerNorm are left alone as
    in ERL), with probability ``U(0, 1) * 2`` (so about 3/4 of the time):
    ``m ~ U{0, .., ceil(mutation_frac * N) - 1}`` entries are drawn with replacement; each is
    super-mutated ``w += N(0, (10 |w|)^2)`` with probability 0.05, reset ``w = N(0, 1)`` with
    probability 0.05, else ``w += N(0, (0.1 |w|)^2)``; then clamped to ``±weight_limit``.
    An entry drawn twice is mutated twice, in draw order (applied in rounds of first,
    second, ... occurrence, each round batched over all individuals).

    Args:
        params: stacked parameters, batch size ``[n]``.
        mask: ``[n]`` boolean, which individuals to mutate.
    """
    n = params.batch_size[0]
    mask = mask.to(torch.bool)
    if not mask.any():
        return
    for key in sorted(params.keys(True, True), key=str):
        w = params.get(key)
        if w.ndim != 3:
            continue
        numel = w[0].numel()
        dev = w.device  # the draws are moved to the parameters' device
        max_mut = math.ceil(mutation_frac * numel)
        tensor_prob = rand(n, generator=generator, device=dev) * 2
        active = mask.to(dev) & (rand(n, generator=generator, device=dev) < tensor_prob)
        counts = draw_below(max_mut, (n,), generator, dev)
        entries = draw_below(numel, (n, max_mut), generator, dev)
        kind = rand((n, max_mut), generator=generator, device=dev)
        noise = randn((n, max_mut), generator=generator, device=dev)
        valid = active[:, None] & (torch.arange(max_mut, device=dev) < counts[:, None])
        if not valid.any():
            continue
        flat_index = (torch.arange(n, device=dev)[:, None] * numel + entries)[valid]
        kind, noise = kind[valid], noise[valid]
        rank = occurrence_rank(flat_index)
        flat_w = w.view(-1)
        for r in range(int(rank.max()) + 1):
            sel = rank == r
            idx, k, z = flat_index[sel], kind[sel], noise[sel]
            cur = flat_w[idx]
            super_mut = cur + z * super_mutation_strength * cur.abs()
            normal = cur + z * mutation_strength * cur.abs()
            new = torch.where(
                k < super_mutation_prob,
                super_mut,
                torch.where(k < super_mutation_prob + reset_prob, z, normal),
            )
            flat_w[idx] = new.clamp(-weight_limit, weight_limit)
