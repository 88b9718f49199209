"""Functional forwards of small ``nn.Sequential`` MLPs and the activations the hand-written
kernels use (:mod:`torchrl_sc.fast.kernel`, :mod:`torchrl_sc.fast.fused`)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_sc.fast._math import tanh
from torchrl_sc.fast.native import elu_backward, mlp_layers, stacked_mlp

__all__ = ["elu", "mlp_apply", "mlp_function", "native_mlp_function"]


def elu(z: torch.Tensor) -> torch.Tensor:
    """ELU (``alpha = 1``) as ``max(z, exp(min(z, 0)) - 1)``.

    The same function (``e^z - 1 >= z``), equal to :func:`torch.nn.functional.elu` up to
    ~6e-8 absolute (``exp(z) - 1`` instead of ``expm1(z)`` for ``z < 0``; exact for
    ``z >= 0``), without torch's ELU kernel's slow ``expm1``. When ``z`` needs a
    gradient, :func:`torch.nn.functional.elu` runs instead (the kernels' own backward uses
    the output, ``elu'(z) = elu(z) + 1`` for ``z < 0``).

    Examples:
        >>> z = torch.linspace(-3, 3, 7)
        >>> torch.allclose(elu(z), torch.nn.functional.elu(z), atol=1e-6)
        True
    """
    if z.requires_grad and torch.is_grad_enabled():
        return torch.nn.functional.elu(z)
    m = z.clamp_max(0).exp_().sub_(1)
    return torch.maximum(m, z, out=m)


def _elu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return elu_backward(grad, out)  # in place on grad when native: MLPKernel.backward's grads are fresh


def _tanh_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.tanh_backward(grad, out)


def _relu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.threshold_backward(grad, out, 0)


# activation module -> (forward, backward from the forward's output)
_ACTS: dict[type, tuple[Callable, Callable]] = {
    nn.ELU: (elu, _elu_backward),
    nn.Tanh: (tanh, _tanh_backward),
    nn.ReLU: (torch.relu, _relu_backward),
}
_ACT_NAMES: dict[type | None, str | None] = {nn.ELU: "elu", nn.Tanh: "tanh", nn.ReLU: "relu", None: None}


def mlp_function(
    net: nn.Sequential, params: TensorDictBase, prefix: tuple[str, ...] = ()
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The differentiable forward of an ``nn.Sequential`` MLP (``Linear``, 1-D
    ``LayerNorm``, activations) with the parameters in ``params``, as direct
    ``torch.nn.functional`` calls on tensors looked up here, once: no module / TensorDict
    plumbing per call. The function keeps those tensors (updates in place are seen)."""
    ops: list[Callable[[torch.Tensor], torch.Tensor]] = []
    for name, layer in net.named_children():
        if isinstance(layer, nn.Linear):
            w = params.get((*prefix, name, "weight"))
            b = params.get((*prefix, name, "bias")) if layer.bias is not None else None
            ops.append(lambda h, w=w, b=b: torch.nn.functional.linear(h, w, b))
        elif isinstance(layer, nn.LayerNorm):
            w, b = params.get((*prefix, name, "weight")), params.get((*prefix, name, "bias"))
            ops.append(
                lambda h, w=w, b=b, shape=layer.normalized_shape, eps=layer.eps: torch.nn.functional.layer_norm(
                    h, shape, w, b, eps
                )
            )
        elif type(layer) in _ACTS:
            ops.append(_ACTS[type(layer)][0])
        else:
            ops.append(layer)

    def forward(x: torch.Tensor) -> torch.Tensor:
        for op in ops:
            x = op(x)
        return x

    return forward


def mlp_apply(
    net: nn.Sequential, params: TensorDictBase, x: torch.Tensor, prefix: tuple[str, ...] = ()
) -> torch.Tensor:
    """:func:`mlp_function` of ``net`` with ``params``, applied to ``x`` (differentiable)."""
    return mlp_function(net, params, prefix)(x)


def native_mlp_function(
    net: nn.Sequential, params: TensorDictBase, prefix: tuple[str, ...] = ()
) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """A no-gradient forward of one ``nn.Sequential`` MLP as a one-network
    :func:`~torchrl_sc.fast.native.stacked_mlp` (one native call), or ``None`` when the layers
    are not ``Linear`` [-> ``LayerNorm``] [-> Tanh / ReLU / ELU] groups or the native
    kernels are unavailable. Its weights are re-read at every call (``pack_once=False``):
    TorchRL writes target parameters through ``.data``."""

    def get(name: str, leaf: str) -> torch.Tensor:
        return params.get((*prefix, name, leaf)).detach().unsqueeze(0)  # a stack of one network

    steps: list[tuple] = []
    for name, layer in net.named_children():
        if isinstance(layer, nn.Linear):
            steps.append(("linear", get(name, "weight"), get(name, "bias") if layer.bias is not None else None))
        elif (
            isinstance(layer, nn.LayerNorm)
            and len(layer.normalized_shape) == 1
            and layer.elementwise_affine
            and layer.bias is not None
        ):
            steps.append(("layer_norm", get(name, "weight"), get(name, "bias"), layer.eps))
        elif type(layer) in _ACT_NAMES and getattr(layer, "alpha", 1.0) == 1.0 and not getattr(layer, "inplace", False):
            steps.append(("act", _ACT_NAMES[type(layer)]))
        else:
            return None
    layers = mlp_layers(steps)
    fn = stacked_mlp(layers, pack_once=False) if layers is not None else None
    if fn is None:
        return None
    return lambda x: fn(x.reshape(-1, x.shape[-1]))[0].reshape(*x.shape[:-1], -1)
