"""Opt-in native kernels for the no-gradient forward passes: fused bias + ELU for the
critic's hidden layers (:func:`bias_elu_`), its last hidden layer (with its LayerNorm, if
any) and the one-output layer (:func:`bias_elu_linear`), the actors' LayerNorm + affine +
tanh (:func:`layer_norm_tanh`) and whole stacks of small MLPs (:func:`stacked_mlp`).

PyTorch's CPU ops spend several element-wise passes on what these do in one vectorised
pass (bias, ``clamp``, ``exp``, ``max`` for a bias + ELU; torch's own ELU goes through a
slow ``expm1``); ``docs/performance.md`` has what that is worth. The C source
(``_csrc/activations.c``) is compiled on first use (:mod:`torchrl_sc.fast._build`); a
NaN propagates through every kernel as through the PyTorch ops.

Off unless turned on: ``torchrl_sc.fast.enable(kernels=True)`` (or :func:`set_enabled`).
Everything here has a PyTorch fallback with the same results (to ~1e-7 in float32): when
the kernels are off, when there is no compiler, when ``TORCHRL_SC_NATIVE=0``, under
autograd, or when the tensors are not contiguous CPU float32 / bfloat16 tensors, PyTorch
ops run instead. A compiled library is checked against PyTorch once after loading, and not
used if it disagrees.

Environment:
    ``TORCHRL_SC_NATIVE``: ``0`` keeps the native kernels off even when turned on.
    ``TORCHRL_SC_CACHE_DIR``: where the compiled library is kept (default
    ``$XDG_CACHE_HOME/torchrl_sc`` or ``~/.cache/torchrl_sc``).
    ``CC``: the C compiler (default ``cc``).
"""

from __future__ import annotations

import torch

from torchrl_sc.fast._native_actor import layer_norm_tanh, mlp_layers, stacked_mlp
from torchrl_sc.fast._native_lib import available, enabled, set_enabled
from torchrl_sc.fast._native_lib import library as _library
from torchrl_sc.fast._native_lib import plain as _plain
from torchrl_sc.fast._native_lib import zeros as _zeros
from torchrl_sc.fast._native_mlp import ACT_CODES as _ACT_CODES

__all__ = [
    "available",
    "bias_elu_",
    "bias_elu_linear",
    "elu_backward",
    "enabled",
    "first_layer",
    "layer_norm_tanh",
    "mlp_layers",
    "set_enabled",
    "stacked_mlp",
]

# Where things live: the switch (set_enabled / enabled / available), loading and the
# tensor checks in _native_lib (its _state holds the switch and the library), the actors' kernels
# (layer_norm_tanh, mlp_layers, stacked_mlp) in _native_actor, the critic's here.


def bias_elu_(h: torch.Tensor, bias: torch.Tensor | None, *, scratch: torch.Tensor | None = None) -> torch.Tensor:
    """``h = elu(h + bias)`` in place (ELU with ``alpha = 1``); returns ``h``.

    One native pass when :func:`available` and ``h`` / ``bias`` are contiguous CPU float32
    or bfloat16 tensors of the same dtype, in one of the layouts below; PyTorch ops (with
    ELU as ``max(z, exp(min(z, 0)) - 1)``, see :func:`torchrl_sc.fast.functional.elu`) otherwise.

    Args:
        h: activations ``[..., C]``, overwritten.
        bias: broadcast onto ``h`` as one of: ``[C]`` (one bias for every row),
            ``[P, C]`` with ``h`` ``[G, P, C]`` (a matrix repeated over groups, e.g. the
            first layer's state part shared by every actor), ``[m, 1, C]`` with ``h``
            ``[m, B, C]`` (one bias per stacked network); or ``None`` (no bias).

    Keyword Args:
        scratch: a buffer shaped like ``h`` for the PyTorch fallback (allocated if ``None``).

    Examples:
        >>> h = torch.tensor([[-1.0, 0.0, 2.0]])
        >>> bias_elu_(h, torch.tensor([0.0, 0.5, -1.0]))
        tensor([[-0.6321,  0.5000,  1.0000]])
    """
    if bias is not None and bias.shape[-1] != h.shape[-1]:
        raise ValueError(f"bias: last dim must match h's ({h.shape[-1]}), got shape {tuple(bias.shape)}")
    layout = _layout(h, bias)
    lib = _library() if layout is not None else None
    if lib is None:
        if bias is not None:
            h.add_(bias)
        if scratch is None:
            scratch = torch.empty_like(h)
        torch.clamp_max(h, 0, out=scratch)
        scratch.exp_().sub_(1)
        return torch.maximum(h, scratch, out=h)
    repeat, period = layout
    cols = h.shape[-1]
    rows = h.numel() // cols if cols else 0
    fn = lib.torchrl_sc_bias_elu_f32 if h.dtype == torch.float32 else lib.torchrl_sc_bias_elu_bf16
    if bias is None:
        bias = _zeros(cols, h.dtype)
    fn(h.data_ptr(), bias.data_ptr(), rows, cols, repeat, period)
    return h


def bias_elu_linear(
    h: torch.Tensor,
    bias: torch.Tensor | None,
    weight: torch.Tensor,
    out_bias: torch.Tensor | None,
    *,
    layer_norm: tuple[torch.Tensor, torch.Tensor, float] | None = None,
) -> torch.Tensor:
    """``elu(norm(h + bias)) @ weight.T + out_bias`` for a one-output last layer (the
    critic's ``300 -> 1``), in float32 whatever ``h``'s dtype; ``h`` is left unchanged.

    Native: one read of ``h`` from memory, the activations are never stored (the separate
    matrix-vector product re-read them). Otherwise PyTorch ops on a float32 copy.

    Args:
        h: ``[R, C]`` pre-activations (float32 or bfloat16).
        bias: ``[C]``, or ``[P, C]`` repeated over groups of ``P`` rows (row ``i`` gets
            ``bias[i % P]``: the authors' critic's state-stream part, the same for every
            actor), or ``None``.
        weight: ``[1, C]``: the last layer's weight.
        out_bias: ``[1]`` (or ``None``).

    Keyword Args:
        layer_norm: ``(weight [C], bias [C], eps)`` of a LayerNorm between the bias and
            the ELU (``None``: none).

    Returns:
        ``[R, 1]`` float32.

    Examples:
        >>> bias_elu_linear(torch.tensor([[-1.0, 2.0]]), None, torch.tensor([[1.0, 1.0]]), torch.tensor([0.5]))
        tensor([[1.8679]])
        >>> norm = (torch.ones(2), torch.zeros(2), 0.0)  # rows normalised to [-1, 1]
        >>> bias_elu_linear(torch.tensor([[3.0, 5.0]]), None, torch.tensor([[1.0, 1.0]]), None, layer_norm=norm)
        tensor([[0.3679]])
    """
    if weight.numel() != h.shape[-1] or h.ndim != 2:
        raise ValueError(
            f"bias_elu_linear needs h [R, C] and a weight of C elements, got {tuple(h.shape)}, {tuple(weight.shape)}"
        )
    cols = h.shape[-1]
    period = 1 if bias is None or bias.ndim == 1 else bias.shape[0]
    if bias is not None and (bias.numel() != period * cols or h.shape[0] % period):
        raise ValueError(
            f"bias must be [C] or [P, C] with P dividing h's rows, got {tuple(bias.shape)} for h {tuple(h.shape)}"
        )
    if layer_norm is not None and not (layer_norm[0].numel() == layer_norm[1].numel() == cols):
        raise ValueError(f"layer_norm's weight and bias must have C = {cols} elements")
    lib = _library() if _layout(h, None) is not None else None
    if lib is None:  # float32 activations, as in the native kernel
        z = h.to(torch.float32, copy=True)
        if bias is not None:
            z.view(-1, period, cols).add_(bias.float().reshape(period, cols))
        if layer_norm is not None:
            z = torch.nn.functional.layer_norm(
                z, (cols,), layer_norm[0].float().reshape(-1), layer_norm[1].float().reshape(-1), layer_norm[2]
            )
        z = bias_elu_(z, None)
        w = weight.float().reshape(1, -1)
        return torch.addmm(out_bias.float(), z, w.t()) if out_bias is not None else z @ w.t()
    out = torch.empty(h.shape[0], 1, dtype=torch.float32)
    fn = lib.torchrl_sc_bias_elu_dot_f32 if h.dtype == torch.float32 else lib.torchrl_sc_bias_elu_dot_bf16
    vectors = [_f32(bias, cols * period), _f32(weight, cols)]  # float32 copies of a few vectors, if needed
    norm = [_f32(t, cols) for t in layer_norm[:2]] if layer_norm is not None else [None, None]
    fn(
        h.data_ptr(),
        vectors[0].data_ptr(),
        period,
        h.shape[0],
        cols,
        *(t.data_ptr() if t is not None else None for t in norm),
        0.0 if layer_norm is None else float(layer_norm[2]),
        vectors[1].data_ptr(),
        0.0 if out_bias is None else float(out_bias),
        out.data_ptr(),
    )
    return out


def _f32(t: torch.Tensor | None, numel: int) -> torch.Tensor:
    """``t`` as a contiguous float32 vector for a kernel (zeros for ``None``)."""
    if t is None:
        return _zeros(numel, torch.float32)
    return t.detach().reshape(-1).to(torch.float32).contiguous()


def elu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """The gradient through an ELU (``alpha = 1``) from its output: ``grad * (1 if out > 0
    else out + 1)``. Native: in place, ``grad`` is overwritten and returned (for the hand-
    written backward's fresh gradient buffers); otherwise ``aten.elu_backward``, a new tensor.

    Args:
        grad: the gradient w.r.t. the ELU's output.
        out: the ELU's output, same shape.

    Examples:
        >>> elu_backward(torch.ones(3), torch.tensor([-0.5, 0.0, 2.0]))
        tensor([0.5000, 1.0000, 1.0000])
    """
    native_ok = grad.shape == out.shape and grad.numel() > 0 and all(_plain(t, (torch.float32,)) for t in (grad, out))
    lib = _library() if native_ok else None
    if lib is None:
        return torch.ops.aten.elu_backward(grad, 1.0, 1, 1, True, out)
    lib.torchrl_sc_elu_backward_f32(grad.data_ptr(), out.data_ptr(), grad.numel())
    return grad


_ACT_TORCH = {
    None: lambda z: z,
    "elu": lambda z: bias_elu_(z, None),
    "relu": lambda z: z.clamp_min_(0),
    "tanh": lambda z: z.tanh_(),
}


def first_layer(
    base: torch.Tensor, x: torch.Tensor, weight_x: torch.Tensor, activation: str | None, out: torch.Tensor
) -> torch.Tensor:
    """``out = act(base[i % P] + x[i] @ weight_x.T)`` row by row: a first layer on
    ``cat([shared, x], -1)`` whose shared part's product (with the bias) is ``base``,
    computed once for every group of ``P`` rows (the critic's state part, the same for
    every actor), and ``x`` small (the actions). Native: the few multiply-adds of ``x``'s
    part are done in the activation pass, in float32, and ``out`` is written once.

    Args:
        base: ``[P, C]`` float32: ``shared @ weight_shared.T + bias``.
        x: ``[G * P, k]`` float32 (row ``i`` goes with ``base[i % P]``).
        weight_x: ``[C, k]``: the layer's weight columns for ``x``.
        activation: ``"elu"`` (alpha = 1), ``"relu"``, ``"tanh"`` or ``None``.
        out: ``[G * P, C]`` float32 or bfloat16, overwritten (the result rounded to its
            dtype) and returned.

    Examples:
        >>> base = torch.tensor([[0.0, 1.0]])
        >>> out = torch.empty(2, 2)
        >>> first_layer(base, torch.tensor([[1.0], [-1.0]]), torch.tensor([[1.0], [-2.0]]), "relu", out)
        tensor([[1., 0.],
                [0., 3.]])
    """
    if activation not in _ACT_CODES:
        raise ValueError(f"activation must be one of {sorted(map(str, _ACT_CODES))}, got {activation!r}")
    rows, cols = out.shape
    if (
        base.ndim != 2
        or base.shape[1] != cols
        or base.shape[0] == 0
        or rows % base.shape[0]
        or x.shape != (rows, weight_x.shape[1])
        or weight_x.shape[0] != cols
    ):
        raise ValueError(
            f"first_layer needs base [P, C], x [G * P, k], weight_x [C, k], out [G * P, C], got {tuple(base.shape)}, "
            f"{tuple(x.shape)}, {tuple(weight_x.shape)}, {tuple(out.shape)}"
        )
    native_ok = (
        rows > 0
        and _plain(out, (torch.float32, torch.bfloat16))
        and all(_plain(t, (torch.float32,)) for t in (base, x))
        and weight_x.dtype == torch.float32
    )
    lib = _library() if native_ok else None
    if lib is None:
        z = torch.mm(x.float(), weight_x.float().t()).view(-1, *base.shape).add_(base.float())
        out.copy_(_ACT_TORCH[activation](z).view(rows, cols))
        return out
    wt = weight_x.t().contiguous()
    fn = lib.torchrl_sc_first_layer_f32 if out.dtype == torch.float32 else lib.torchrl_sc_first_layer_bf16
    fn(
        out.data_ptr(),
        base.data_ptr(),
        base.shape[0],
        x.data_ptr(),
        x.shape[1],
        wt.data_ptr(),
        rows,
        cols,
        _ACT_CODES[activation],
    )
    return out


def _layout(h: torch.Tensor, bias: torch.Tensor | None) -> tuple[int, int] | None:
    """``(repeat, period)`` for the native kernel (bias row ``(i // repeat) % period`` for
    row ``i`` of ``h`` as ``[rows, C]``), or ``None`` when it must take the PyTorch path."""
    if h.numel() == 0 or not _plain(h, (torch.float32, torch.bfloat16)):
        return None
    if bias is None:
        return 1, 1
    if not _plain(bias, (h.dtype,)):
        return None
    if bias.ndim == 1 or bias.numel() == bias.shape[-1]:
        return 1, 1
    if bias.ndim == 2 and h.ndim >= 2 and h.shape[-2] == bias.shape[0]:
        return 1, bias.shape[0]
    if bias.ndim == 3 and h.ndim == 3 and bias.shape[1] == 1 and bias.shape[0] == h.shape[0]:
        return h.shape[1], bias.shape[0]
    return None
