"""The actors' native kernels (re-exported by :mod:`torchrl_sc.fast.native`): LayerNorm +
affine + tanh for a stack of networks' hidden layers (:func:`layer_norm_tanh`) and a whole
stack of small MLPs, the population's no-gradient forward, in one call
(:func:`stacked_mlp`, its layers grouped by :func:`mlp_layers`)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchrl_sc.fast._math import tanh as _tanh
from torchrl_sc.fast._native_lib import library as _library
from torchrl_sc.fast._native_lib import on_cpu as _on_cpu
from torchrl_sc.fast._native_lib import plain as _plain
from torchrl_sc.fast._native_mlp import ACT_CODES as _ACT_CODES
from torchrl_sc.fast._native_mlp import stacked_mlp_function

__all__ = ["layer_norm_tanh", "mlp_layers", "stacked_mlp"]


def layer_norm_tanh(
    h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float, *, tanh: bool = True
) -> torch.Tensor:
    """``tanh(layer_norm(h) * weight[i] + bias[i])`` for a stack of networks (the actors'
    hidden layers: ``Linear -> LayerNorm -> Tanh``); ``tanh=False`` leaves out the tanh.

    Native (one pass, in place: ``h`` is overwritten and returned) when :func:`available`,
    without autograd, and for contiguous CPU float32 tensors; otherwise PyTorch ops, out of
    place, differentiable.

    Args:
        h: ``[m, R, C]`` pre-normalisation activations of ``m`` networks.
        weight, bias: ``[m, C]`` or ``[m, 1, C]``: each network's LayerNorm affine.
        eps: LayerNorm's epsilon.

    Examples:
        >>> h = torch.tensor([[[1.0, 3.0]]])
        >>> layer_norm_tanh(h, torch.ones(1, 2), torch.zeros(1, 2), 1e-6)
        tensor([[[-0.7616,  0.7616]]])
    """
    if h.ndim != 3 or weight.numel() != h.shape[0] * h.shape[-1] or bias.numel() != weight.numel():
        raise ValueError(
            f"layer_norm_tanh needs h [m, R, C] with weight and bias of m * C elements, got {tuple(h.shape)}, "
            f"{tuple(weight.shape)}, {tuple(bias.shape)}"
        )
    native_ok = h.numel() > 0 and all(_plain(t, (torch.float32,)) for t in (h, weight, bias))
    lib = _library() if native_ok else None
    if lib is None:
        m, c = h.shape[0], h.shape[-1]
        y = torch.nn.functional.layer_norm(h, (c,), eps=eps) * weight.reshape(m, 1, c) + bias.reshape(m, 1, c)
        return _tanh(y) if tanh else y
    lib.torchrl_sc_layer_norm_tanh_f32(
        h.data_ptr(),
        weight.data_ptr(),
        bias.data_ptr(),
        h.shape[0] * h.shape[1],
        h.shape[2],
        h.shape[1],
        float(eps),
        int(tanh),
    )
    return h


def mlp_layers(steps) -> list[tuple] | None:
    """Group a network's steps into :func:`stacked_mlp` layers: each ``("linear", weight,
    bias)`` starts a layer, an optional ``("layer_norm", weight, bias, eps)`` and then an
    optional ``("act", "elu" | "relu" | "tanh")`` complete it. ``None`` when the steps come
    in another order (e.g. a LayerNorm first, two activations in a row) or an activation is
    not one of those.

    Examples:
        >>> w, b = torch.zeros(1, 2, 3), torch.zeros(1, 2)
        >>> len(mlp_layers([("linear", w, b), ("act", "tanh"), ("linear", w[:, :, :2], None)]))
        2
        >>> mlp_layers([("act", "tanh")]) is None
        True
    """
    layers: list[list] = []
    for step in steps:
        if step[0] == "linear":
            layers.append([step[1], step[2], None, None])
        elif step[0] == "layer_norm" and layers and layers[-1][2] is None and layers[-1][3] is None:
            layers[-1][2] = tuple(step[1:4])
        elif step[0] == "act" and layers and layers[-1][3] is None and step[1] in _ACT_CODES and step[1] is not None:
            layers[-1][3] = step[1]
        else:
            return None
    return [tuple(layer) for layer in layers] or None


def stacked_mlp(layers: list[tuple], *, pack_once: bool = True) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """A no-gradient function running a stack of ``m`` MLPs (the population's actors) in
    one native call, or ``None`` when the native kernels are not available or a tensor is
    not a contiguous CPU float32 one (callers then keep their PyTorch ops).

    The function reads the tensors when called. The linear layers are transposed into the
    kernel's layout on the first call and again after an in-place change, detected by the
    tensors' version counters (``pack_once=False``: at every call, for tensors written
    through ``.data``, whose version counter is not the tensor's, like TorchRL's target
    parameters); build a new function if tensors are replaced. It never builds an autograd graph: callers use it only where no gradient
    is needed. The rows of each network go through every layer in blocks of 16, the
    activations staying in cache: no intermediate tensors, one call instead of ~3 PyTorch
    ops per layer.

    Args:
        layers: per layer ``(weight [m, out, in], bias [m, out] | None, layer_norm,
            activation)``; ``layer_norm`` is ``None`` or ``(weight [m, out], bias [m, out],
            eps)`` (applied after the linear part, before the activation); ``activation``
            is ``"elu"``, ``"relu"``, ``"tanh"`` or ``None``.

    Keyword Args:
        pack_once: re-transpose the weights only after a version change (default) or at
            every call (``False``).

    Returns:
        ``f(x)``: ``x`` ``[m, R, in]`` (one input per network) or ``[R, in]`` (shared),
        float32; returns ``[m, R, out]``. ``f`` raises for other shapes.

    Examples:
        >>> w = torch.randn(3, 4, 2)
        >>> f = stacked_mlp([(w, None, None, "relu")])
        >>> x = torch.randn(3, 5, 2)
        >>> f is None or torch.allclose(f(x), torch.relu(x @ w.transpose(1, 2)), atol=1e-5)
        True
    """
    if not layers:
        raise ValueError("stacked_mlp needs at least one layer")
    m = layers[0][0].shape[0]
    dims = [layers[0][0].shape[2]]
    for weight, bias, norm, activation in layers:
        if activation not in _ACT_CODES:
            raise ValueError(f"activation must be one of {sorted(map(str, _ACT_CODES))}, got {activation!r}")
        n = weight.shape[1]
        if weight.ndim != 3 or weight.shape[0] != m or weight.shape[2] != dims[-1]:
            raise ValueError(
                f"layer weights must chain as [m, out, in], got {tuple(weight.shape)} after width {dims[-1]}"
            )
        parts = [weight] + ([bias] if bias is not None else []) + (list(norm[:2]) if norm is not None else [])
        for t in parts[1:]:
            if t.numel() != m * n:
                raise ValueError(
                    f"bias and LayerNorm tensors must hold m * out = {m * n} elements, got {tuple(t.shape)}"
                )
        if not all(_on_cpu(t) and t.dtype == torch.float32 and t.is_contiguous() for t in parts):
            return None
        dims.append(n)
    lib = _library()
    if lib is None:
        return None
    return stacked_mlp_function(lib, layers, pack_once)
