"""The optimiser the agents and the batched operators build."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["make_adam", "stacked_params"]


def make_adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    """:class:`torch.optim.Adam` with PyTorch's fused implementation (one kernel over all
    parameters), ``foreach`` where this build or device has no fused Adam.

    Fused rather than foreach because it is the faster of the two for the small networks
    of ERL-style updates on CPU (torch 2.14; figures in ``docs/performance.md``); both run
    the same update rule as the default implementation.

    Examples:
        >>> opt = make_adam([torch.zeros(3, requires_grad=True)], lr=1e-3)
        >>> opt.defaults["lr"], opt.defaults["fused"]
        (0.001, True)
    """
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError, TypeError):  # pragma: no cover - builds / devices without fused Adam
        return torch.optim.Adam(params, lr=lr, foreach=True)


def stacked_params(values: TensorDictBase) -> tuple[TensorDictBase, list[torch.Tensor]]:
    """Leaf copies of stacked parameters ``[m]`` that require grad, as a TensorDict (for
    :meth:`~torchrl_sc.population.Population.apply`) and as the list an optimiser takes:
    several individuals trained at once (distillation children, CEM-RL gradient actors).

    One Adam over these leaves is exactly ``m`` independent Adams: Adam's update is
    element-wise, every row's gradient comes from its own loss only, and all rows share
    the step count (``tests/test_pderl.py``, ``tests/test_cemrl.py`` check it).

    Examples:
        >>> td, leaves = stacked_params(TensorDict(w=torch.zeros(4, 2), batch_size=[4]))
        >>> td.batch_size, [leaf.requires_grad for leaf in leaves]
        (torch.Size([4]), [True])
    """
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in values.items(True, True)}
    return TensorDict(leaves, batch_size=values.batch_size), list(leaves.values())
