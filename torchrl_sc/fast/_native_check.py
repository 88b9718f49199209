"""The self-check a freshly loaded native library must pass before it is used."""

from __future__ import annotations

import ctypes
from collections.abc import Callable

import torch

__all__ = ["self_check"]


def self_check(lib: ctypes.CDLL, stacked: Callable, act_codes: dict) -> None:
    """Compare every kernel of ``lib`` with PyTorch on a grid of values, in both dtypes
    (``stacked``: the stacked-MLP wrapper, ``act_codes``: the activations' codes).

    Raises:
        RuntimeError: a kernel disagrees with PyTorch.
    """
    _check_bias_elu(lib)
    _check_layer_norm_tanh(lib)
    _check_elu_backward(lib)
    gen = _check_critic_layers(lib, act_codes)
    _check_stacked_mlp(lib, stacked, gen)


def _check_bias_elu(lib: ctypes.CDLL) -> None:
    z = torch.linspace(-100.0, 100.0, 4002, dtype=torch.float64).reshape(3, 1, -1)
    z = z + torch.tensor([0.0, 0.3, -0.7], dtype=torch.float64).view(3, 1, 1) * 1e-3
    bias = torch.linspace(-2.0, 2.0, z.shape[-1], dtype=torch.float64)
    for dtype, fn, tol in (
        (torch.float32, lib.torchrl_sc_bias_elu_f32, 1e-5),
        (torch.bfloat16, lib.torchrl_sc_bias_elu_bf16, 1e-2),
    ):
        h, b = z.to(dtype).contiguous(), bias.to(dtype).contiguous()
        expected = torch.nn.functional.elu(h.double() + b.double()).to(dtype).double()
        fn(h.data_ptr(), b.data_ptr(), h.numel() // h.shape[-1], h.shape[-1], 1, 1)
        err = ((h.double() - expected).abs() / expected.abs().clamp_min(1.0)).max().item()
        if not err <= tol:
            raise RuntimeError(f"self-check failed for {dtype}: relative error {err:.2e} > {tol:.0e}")


def _check_layer_norm_tanh(lib: ctypes.CDLL) -> None:
    h = torch.linspace(-30.0, 30.0, 2 * 3 * 70).reshape(2, 3, 70) ** 3 / 100  # wide range, tanh saturates
    w, b = torch.linspace(-3.0, 3.0, 140).reshape(2, 70), torch.linspace(-1.0, 1.0, 140).reshape(2, 70)
    for apply_tanh in (1, 0):
        y = torch.nn.functional.layer_norm(h.double(), (70,), eps=1e-5) * w.double()[:, None] + b.double()[:, None]
        expected = torch.tanh(y) if apply_tanh else y
        out = h.clone()
        lib.torchrl_sc_layer_norm_tanh_f32(out.data_ptr(), w.data_ptr(), b.data_ptr(), 6, 70, 3, 1e-5, apply_tanh)
        err = ((out.double() - expected).abs() / expected.abs().clamp_min(1.0)).max().item()
        if not err <= 1e-5:
            raise RuntimeError(f"self-check failed for layer_norm_tanh: relative error {err:.2e} > 1e-05")


def _check_elu_backward(lib: ctypes.CDLL) -> None:
    g, y = torch.linspace(-2.0, 2.0, 37), torch.nn.functional.elu(torch.linspace(-5.0, 5.0, 37))
    expected = torch.ops.aten.elu_backward(g, 1.0, 1, 1, True, y)
    lib.torchrl_sc_elu_backward_f32(g.data_ptr(), y.data_ptr(), 37)
    if not torch.allclose(g, expected, atol=1e-6):
        raise RuntimeError("self-check failed for elu_backward")


def _check_critic_layers(lib: ctypes.CDLL, act_codes: dict) -> torch.Generator:
    """The critic's first and last layers, on widths with partial vectors; returns the
    generator, drawn on by the stacked-MLP check."""
    gen = torch.Generator().manual_seed(0)
    base, x, wx = (torch.randn(*shape, generator=gen) for shape in ((5, 37), (15, 3), (3, 37)))
    expected = torch.nn.functional.elu((x.double() @ wx.double()).view(3, 5, 37) + base.double()).view(15, 37)
    h = torch.randn(6, 37, generator=gen) * 3
    bias, weight = torch.randn(37, generator=gen), torch.randn(37, generator=gen)
    ln_w, ln_b = torch.randn(37, generator=gen), torch.randn(37, generator=gen)
    # (bfloat16's degree-4 exponential, ~4e-5 relative, shows in Q where the LayerNorm puts
    # the activations around 0)
    for dtype, fl, fd, tol, tol_q in (
        (torch.float32, lib.torchrl_sc_first_layer_f32, lib.torchrl_sc_bias_elu_dot_f32, 1e-5, 1e-5),
        (torch.bfloat16, lib.torchrl_sc_first_layer_bf16, lib.torchrl_sc_bias_elu_dot_bf16, 1e-2, 2e-4),
    ):
        out = torch.empty(15, 37, dtype=dtype)
        wt = wx.contiguous()  # [k, C]: the kernel's layout
        fl(out.data_ptr(), base.data_ptr(), 5, x.data_ptr(), 3, wt.data_ptr(), 15, 37, act_codes["elu"])
        err = ((out.double() - expected).abs() / expected.abs().clamp_min(1.0)).max().item()
        hq = h.to(dtype)
        q = torch.empty(6)
        fd(hq.data_ptr(), bias.data_ptr(), 1, 6, 37, None, None, 0.0, weight.data_ptr(), 0.0, q.data_ptr())
        ref = torch.nn.functional.elu(hq.double() + bias.double()) @ weight.double()
        err_q = ((q.double() - ref).abs() / ref.abs().clamp_min(1.0)).max().item()
        # with a [2, C] bias repeated over the rows and a LayerNorm (the authors' critic)
        fd(
            hq.data_ptr(),
            base[:2].data_ptr(),
            2,
            6,
            37,
            ln_w.data_ptr(),
            ln_b.data_ptr(),
            1e-5,
            weight.data_ptr(),
            0.5,
            q.data_ptr(),
        )
        z = (hq.double().view(3, 2, 37) + base[:2].double()).view(6, 37)
        z = torch.nn.functional.layer_norm(z, (37,), ln_w.double(), ln_b.double(), 1e-5)
        ref = torch.nn.functional.elu(z) @ weight.double() + 0.5
        err_q = max(err_q, ((q.double() - ref).abs() / ref.abs().clamp_min(1.0)).max().item())
        if not (err <= tol and err_q <= tol_q):
            raise RuntimeError(
                f"self-check failed for the critic's first / last layer in {dtype}: {err:.2e}, {err_q:.2e}"
            )
    return gen


def _check_stacked_mlp(lib: ctypes.CDLL, stacked: Callable, gen: torch.Generator) -> None:
    """A stack of MLPs, on widths with partial vectors."""
    layers = []
    for k, n, norm, act in ((7, 21, True, "tanh"), (21, 3, False, "relu")):
        w, b = torch.randn(2, n, k, generator=gen) / k**0.5, torch.randn(2, n, generator=gen)
        ln = (torch.randn(2, n, generator=gen), torch.randn(2, n, generator=gen), 1e-5) if norm else None
        layers.append((w, b, ln, act))
    x = torch.randn(2, 19, 7, generator=gen)
    y = x.double()
    for w, b, ln, act in layers:
        y = y @ w.double().transpose(1, 2) + b.double()[:, None]
        if ln is not None:
            y = (
                torch.nn.functional.layer_norm(y, (y.shape[-1],), eps=ln[2]) * ln[0].double()[:, None]
                + ln[1].double()[:, None]
            )
        y = torch.tanh(y) if act == "tanh" else torch.relu(y)
    out = stacked(lib, layers)(x)
    err = (out.double() - y).abs().max().item()
    if not err <= 1e-5:
        raise RuntimeError(f"self-check failed for stacked_mlp: error {err:.2e} > 1e-05")
