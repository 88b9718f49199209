"""The paper's actor (Section 5.2), as a plain network and as a TorchRL actor: the
architecture every individual of a :class:`~torchrl_sc.population.Population` shares."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict  # noqa: F401  (the doctests use it)
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_sc.configs.presets import TABLE2

__all__ = ["make_actor", "make_actor_net"]


def make_actor_net(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: Sequence[int] = TABLE2.actor_hidden,
    layer_norm: bool = True,
    out_scale: float | None = None,
) -> nn.Sequential:
    """The actor of the paper (Section 5.2): ``obs -> 64 -> 64 -> action``, tanh everywhere.

    Args:
        obs_dim: observation size.
        action_dim: action size; outputs lie in ``[-1, 1]``.

    Keyword Args:
        hidden: hidden layer widths (Table 2: ``(64, 64)``).
        layer_norm: put a LayerNorm after each hidden linear layer, before tanh, as the
            authors' (and ERL's) code does. Default ``True``: the paper's results were
            produced by that code, and LayerNorm keeps GA mutations from saturating tanh.
        out_scale: multiply the output layer's initial weights and bias by this factor
            (ERL scales the RL actor's output layer by 0.1; population actors are unscaled).

    Examples:
        >>> net = make_actor_net(11, 3)
        >>> net(torch.zeros(2, 11)).shape
        torch.Size([2, 3])
    """
    layers: list[nn.Module] = []
    last = obs_dim
    for width in hidden:
        layers.append(nn.Linear(last, width))
        if layer_norm:
            layers.append(nn.LayerNorm(width, eps=1e-6))
        layers.append(nn.Tanh())
        last = width
    out = nn.Linear(last, action_dim)
    if out_scale is not None:
        with torch.no_grad():
            out.weight.mul_(out_scale)
            out.bias.mul_(out_scale)
    layers += [out, nn.Tanh()]
    return nn.Sequential(*layers)


def make_actor(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: Sequence[int] = TABLE2.actor_hidden,
    layer_norm: bool = True,
    out_scale: float | None = None,
    observation_key: str = "observation",
    action_key: str = "action",
) -> TensorDictModule:
    """:func:`make_actor_net` wrapped as a TorchRL actor (``observation -> action``).

    Examples:
        >>> actor = make_actor(11, 3)
        >>> actor(TensorDict(observation=torch.zeros(11)))["action"].shape
        torch.Size([3])
    """
    net = make_actor_net(obs_dim, action_dim, hidden=hidden, layer_norm=layer_norm, out_scale=out_scale)
    return TensorDictModule(net, in_keys=[observation_key], out_keys=[action_key])
