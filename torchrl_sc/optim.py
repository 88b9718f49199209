"""Optimiser construction shared by the agents and the batched operators."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["make_adam", "stacked_params"]


def make_adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    """Adam with PyTorch's fused implementation where this build supports it.

    The fused kernel runs the same update rule as the default one in one pass over all
    parameters instead of a loop of small per-parameter ops: the critic's Adam step takes
    0.30 ms instead of 0.64 ms on the 2-core reference machine (400-300 critic, one thread).
    Falls back to the default implementation when ``fused`` is not available.

    Examples:
        >>> opt = make_adam([torch.zeros(3, requires_grad=True)], lr=1e-3)
        >>> opt.defaults["lr"]
        0.001
    """
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError, TypeError):  # pragma: no cover - builds without fused Adam
        return torch.optim.Adam(params, lr=lr)


def stacked_params(values: TensorDictBase) -> tuple[TensorDictBase, list[torch.Tensor]]:
    """Leaf copies of stacked parameters ``[m]`` that require grad, as a TensorDict (for
    :meth:`~torchrl_sc.population.Population.apply`) and as the list an optimiser takes:
    several individuals trained at once (distillation children, CEM-RL gradient actors)."""
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in values.items(True, True)}
    return TensorDict(leaves, batch_size=values.batch_size), list(leaves.values())
