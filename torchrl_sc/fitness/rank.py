"""Spearman's rank correlation (Eq. 6), ties handled as ``scipy.stats.spearmanr``."""

from __future__ import annotations

import torch

__all__ = ["rankdata", "spearman"]


def rankdata(x: torch.Tensor) -> torch.Tensor:
    """Ranks ``1..n`` of a 1-D tensor, ties given their average rank (scipy's default)."""
    x = torch.as_tensor(x, dtype=torch.float64).reshape(-1)
    n = x.numel()
    order = torch.argsort(x, stable=True)
    sorted_x = x[order]
    new_group = torch.ones(n, dtype=torch.bool)
    new_group[1:] = sorted_x[1:] != sorted_x[:-1]
    group_id = torch.cumsum(new_group.to(torch.int64), 0) - 1
    positions = torch.arange(1, n + 1, dtype=torch.float64)
    sums = torch.zeros(int(group_id[-1]) + 1 if n else 0, dtype=torch.float64).index_add_(0, group_id, positions)
    counts = torch.zeros_like(sums).index_add_(0, group_id, torch.ones(n, dtype=torch.float64))
    ranks = torch.empty(n, dtype=torch.float64)
    ranks[order] = (sums / counts)[group_id]
    return ranks


def spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman's rho between ``x`` and ``y`` (Eq. 6): the Pearson correlation of their
    ranks, which equals ``1 - 6 sum d^2 / (n (n^2 - 1))`` when there are no ties.

    Returns ``nan`` when either input is constant, holds a NaN, or ``n < 2``: the
    behaviour of ``scipy.stats.spearmanr`` with its default ``nan_policy="propagate"``
    (one NaN anywhere gives NaN; an all-NaN input too). ``inf`` is ranked as a value, as
    scipy does.

    Examples:
        >>> spearman(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0, 30.0, 20.0]))
        0.5
        >>> spearman(torch.tensor([1.0, 2.0, float("nan")]), torch.tensor([1.0, 2.0, 3.0]))
        nan
    """
    x = torch.as_tensor(x, dtype=torch.float64).reshape(-1)
    y = torch.as_tensor(y, dtype=torch.float64).reshape(-1)
    if x.numel() != y.numel():
        raise ValueError(f"x and y must have the same length, got {x.numel()} and {y.numel()}")
    if x.numel() < 2 or bool(torch.isnan(x).any() or torch.isnan(y).any()):
        return float("nan")
    rx, ry = rankdata(x), rankdata(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = torch.sqrt((rx * rx).sum() * (ry * ry).sum())
    if denom == 0:
        return float("nan")
    return float((rx * ry).sum() / denom)
