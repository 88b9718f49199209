"""The stacked-MLP kernel's ctypes wrapper (:func:`torchrl_sc.fast.native.stacked_mlp`,
also used by the library's self-check)."""

from __future__ import annotations

import ctypes
import itertools
from collections.abc import Callable

import torch

__all__ = ["ACT_CODES", "stacked_mlp_function"]

# the activations' codes in the C source
ACT_CODES: dict[str | None, int] = {None: 0, "elu": 1, "relu": 2, "tanh": 3}


def stacked_mlp_function(
    lib: ctypes.CDLL, layers: list[tuple], pack_once: bool = True
) -> Callable[[torch.Tensor], torch.Tensor]:
    """:func:`stacked_mlp`'s function for checked ``layers`` (also the self-check's)."""
    dims = [layers[0][0].shape[2]] + [w.shape[1] for w, _, _, _ in layers]
    m, count = layers[0][0].shape[0], len(layers)
    ptrs = ctypes.c_void_p * count
    c_dims = (ctypes.c_int64 * (count + 1))(*dims)
    c_w = ptrs(*[w.data_ptr() for w, _, _, _ in layers])
    c_b = ptrs(*[b.data_ptr() if b is not None else None for _, b, _, _ in layers])
    c_gw = ptrs(*[ln[0].data_ptr() if ln is not None else None for _, _, ln, _ in layers])
    c_gb = ptrs(*[ln[1].data_ptr() if ln is not None else None for _, _, ln, _ in layers])
    c_eps = (ctypes.c_float * count)(*[float(ln[2]) if ln is not None else 0.0 for _, _, ln, _ in layers])
    c_act = (ctypes.c_int32 * count)(*[ACT_CODES[a] for _, _, _, a in layers])
    per_net = sum((k + 1) * -(-n // 16) * 16 for k, n in itertools.pairwise(dims))  # padded widths, as in the C code
    # the linear layers transposed into the kernel's layout once, and again only after an
    # in-place change of a weight or bias (their version counters): the population's
    # policy is called at every env step with ~10 rows, where packing would cost more than
    # the arithmetic
    sources = [t for w, b, _, _ in layers for t in (w, b) if t is not None]
    norms = [t for _, _, ln, _ in layers if ln is not None for t in ln[:2]]
    packed = torch.zeros(m * per_net)
    state: dict[str, tuple] = {"versions": ()}

    def forward(x: torch.Tensor) -> torch.Tensor:
        shared = x.ndim == 2
        if x.shape[-1] != dims[0] or not (shared or (x.ndim == 3 and x.shape[0] == m)):
            raise ValueError(f"x must be [{m}, R, {dims[0]}] or [R, {dims[0]}], got {tuple(x.shape)}")
        if not shared and x.stride(0) == 0:  # one input expanded over the networks: read it once
            x, shared = x[0], True
        x = x.detach().to(torch.float32).contiguous()
        rows = x.shape[-2]
        out = torch.empty(m, rows, dims[-1])
        if rows and m:
            versions = tuple(t._version for t in sources) if pack_once else None
            if versions is None or versions != state["versions"]:
                lib.torchrl_sc_mlp_pack_f32(packed.data_ptr(), m, count, c_dims, c_w, c_b)
                state["versions"] = versions
            status = lib.torchrl_sc_mlp_f32(
                x.data_ptr(),
                0 if shared else rows * dims[0],
                dims[0],
                out.data_ptr(),
                m,
                rows,
                count,
                c_dims,
                packed.data_ptr(),
                c_gw,
                c_gb,
                c_eps,
                c_act,
            )
            if status != 0:
                raise MemoryError("torchrl_sc_mlp_f32: activation buffers could not be allocated")
        return out

    forward._tensors = sources + norms  # type: ignore[attr-defined]  # kept alive with the function
    return forward
