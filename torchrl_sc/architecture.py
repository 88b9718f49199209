"""An actor's architecture as the :func:`~torchrl_sc.actors.make_actor_net` arguments that
rebuild it: what an exported actor's spec stores (:mod:`torchrl_sc.export`), read off a
network and checked against what a caller expects.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_sc.actors import make_actor_net

__all__ = ["actor_architecture", "actor_keys", "as_net", "check_architecture"]


def as_net(module: nn.Module) -> nn.Module:
    """The network of a TorchRL actor (a :class:`~tensordict.nn.TensorDictModule`'s
    ``module``), or ``module`` itself when it is a bare network.

    Examples:
        >>> from torchrl_sc.actors import make_actor
        >>> actor = make_actor(3, 1)
        >>> as_net(actor) is actor.module, as_net(actor.module) is actor.module
        (True, True)
    """
    return module.module if isinstance(module, TensorDictModule) else module


def actor_architecture(net: nn.Module) -> dict[str, Any]:
    """The :func:`~torchrl_sc.actors.make_actor_net` arguments that rebuild ``net``:
    ``obs_dim``, ``action_dim``, ``hidden`` and ``layer_norm``.

    Raises:
        ValueError: ``net`` is not a ``make_actor_net`` network (a rebuilt one differs).

    Examples:
        >>> actor_architecture(make_actor_net(11, 3, hidden=(8,)))
        {'obs_dim': 11, 'action_dim': 3, 'hidden': [8], 'layer_norm': True}
    """
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    if not linears:
        raise ValueError("actor: must be a make_actor / make_actor_net network (no Linear layer found)")
    arch = {
        "obs_dim": int(linears[0].in_features),
        "action_dim": int(linears[-1].out_features),
        "hidden": [int(m.out_features) for m in linears[:-1]],
        "layer_norm": any(isinstance(m, nn.LayerNorm) for m in net.modules()),
    }
    with torch.device("meta"):
        rebuilt = make_actor_net(
            arch["obs_dim"], arch["action_dim"], hidden=arch["hidden"], layer_norm=arch["layer_norm"]
        )
    if repr(rebuilt) != repr(net):
        raise ValueError(
            "actor: must have the architecture of torchrl_sc.population.make_actor_net "
            "(Linear [+ LayerNorm] + Tanh layers); this one cannot be rebuilt from a spec"
        )
    return arch


def check_architecture(arch: dict[str, Any], **given: Any) -> None:
    """Raise a one-line ``ValueError`` where a ``given`` value (not ``None``) differs from
    ``arch``'s (:func:`actor_architecture`).

    Examples:
        >>> check_architecture({"obs_dim": 11, "hidden": [64, 64]}, obs_dim=11, hidden=None)
        >>> check_architecture({"obs_dim": 11}, obs_dim=17)
        Traceback (most recent call last):
        ...
        ValueError: obs_dim: the actor has obs_dim=11, got 17
    """
    for name, value in given.items():
        if value is None:
            continue
        want = list(value) if name == "hidden" else value
        if want != arch[name]:
            raise ValueError(f"{name}: the actor has {name}={arch[name]!r}, got {want!r}")


def actor_keys(module: nn.Module | None) -> tuple[str, str]:
    """``(observation_key, action_key)`` of a TorchRL actor; a bare network (or ``None``)
    reads ``"observation"`` and writes ``"action"``.

    Examples:
        >>> from torchrl_sc.actors import make_actor
        >>> actor_keys(make_actor(3, 1)), actor_keys(None)
        (('observation', 'action'), ('observation', 'action'))
    """
    if isinstance(module, TensorDictModule):
        in_key, out_key = module.in_keys[0], module.out_keys[0]
        if not (isinstance(in_key, str) and isinstance(out_key, str)):
            raise ValueError(f"actor: keys must be strings to export, got {in_key!r} -> {out_key!r}")
        return in_key, out_key
    return "observation", "action"
