"""Optional native kernels for the no-gradient forward passes: fused bias + ELU for the
critic's hidden layers (:func:`bias_elu_`), its last hidden layer with the one-output layer
(:func:`bias_elu_linear`), and the actors' LayerNorm + affine + tanh (:func:`layer_norm_tanh`).

The surrogate fitness (Eq. 5) runs the critic on ``n * k`` state-action pairs. Its
``400`` / ``300``-wide hidden layers are one matrix product each, then bias + ELU, which
PyTorch's CPU ops spend four element-wise passes on (bias, ``clamp``, ``exp``, ``max``;
torch's own ELU goes through a slow ``expm1``). On the reference machine those passes cost
a quarter of the surrogate's time (``docs/performance.md``). ``torchrl_sc/_csrc/activations.c``
does each of these in one vectorised pass; this module compiles it with the system C
compiler on first use (~0.3 s), caches the shared library, and calls it through
:mod:`ctypes`, the way ``torch.compile``'s CPU backend builds its kernels. No Python or
PyTorch headers are needed, only a C compiler.

Everything here has a PyTorch fallback with the same results (to ~1e-7 in float32): when
there is no compiler, when ``TORCHRL_SC_NATIVE=0``, under autograd, or when the tensors are
not contiguous CPU float32 / bfloat16 tensors, PyTorch ops run instead. A compiled library
is checked against PyTorch once after loading, and not used if it disagrees.

Environment:
    ``TORCHRL_SC_NATIVE``: ``0`` disables the native kernels.
    ``TORCHRL_SC_CACHE_DIR``: where the compiled library is kept (default
    ``$XDG_CACHE_HOME/torchrl_sc`` or ``~/.cache/torchrl_sc``).
    ``CC``: the C compiler (default ``cc``).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch

__all__ = ["available", "bias_elu_", "bias_elu_linear", "layer_norm_tanh"]

_SOURCE = Path(__file__).resolve().parent / "_csrc" / "activations.c"
_ABI_VERSION = 4
# -march=native: the library is built on, and cached for, the machine that runs it (the
# CPU's flags are part of the cache key); the second set is for compilers without it.
_FLAG_SETS = (
    ["-O3", "-ffp-contract=fast", "-fno-math-errno", "-march=native"],
    ["-O3", "-ffp-contract=fast", "-fno-math-errno"],
)
_lock = threading.Lock()
_state: dict[str, object] = {}


def available() -> bool:
    """Whether the native kernels are loaded (compiling them on the first call).

    Examples:
        >>> isinstance(available(), bool)
        True
    """
    return _library() is not None


def bias_elu_(h: torch.Tensor, bias: torch.Tensor | None, *, scratch: torch.Tensor | None = None) -> torch.Tensor:
    """``h = elu(h + bias)`` in place (ELU with ``alpha = 1``); returns ``h``.

    One native pass when :func:`available` and ``h`` / ``bias`` are contiguous CPU float32
    or bfloat16 tensors of the same dtype, in one of the layouts below; PyTorch ops (with
    ELU as ``max(z, exp(min(z, 0)) - 1)``, see :func:`torchrl_sc.kernels.elu`) otherwise.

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


def bias_elu_linear(h: torch.Tensor, bias: torch.Tensor | None, weight: torch.Tensor, out_bias: torch.Tensor | None) -> torch.Tensor:
    """``elu(h + bias) @ weight.T + out_bias`` for a one-output last layer (the critic's
    ``300 -> 1``), in float32 whatever ``h``'s dtype; ``h`` is left unchanged.

    Native: one read of ``h``, the activations are never stored (the separate matrix-vector
    product re-read them from memory). Otherwise :func:`bias_elu_` on a float32 copy, then
    the product.

    Args:
        h: ``[R, C]`` pre-activations (float32 or bfloat16).
        bias: ``[C]`` (or ``None``).
        weight: ``[1, C]``: the last layer's weight.
        out_bias: ``[1]`` (or ``None``).

    Returns:
        ``[R, 1]`` float32.

    Examples:
        >>> bias_elu_linear(torch.tensor([[-1.0, 2.0]]), None, torch.tensor([[1.0, 1.0]]), torch.tensor([0.5]))
        tensor([[1.8679]])
    """
    if weight.numel() != h.shape[-1] or h.ndim != 2:
        raise ValueError(f"bias_elu_linear needs h [R, C] and a weight of C elements, got {tuple(h.shape)}, {tuple(weight.shape)}")
    lib = _library() if _layout(h, bias) == (1, 1) and weight.dtype == h.dtype and weight.is_contiguous() else None
    if lib is None:  # float32 activations, as in the native kernel
        z = bias_elu_(h.to(torch.float32, copy=True), None if bias is None else bias.float())
        w = weight.float().reshape(1, -1)
        return torch.addmm(out_bias.float(), z, w.t()) if out_bias is not None else z @ w.t()
    out = torch.empty(h.shape[0], 1, dtype=torch.float32)
    fn = lib.torchrl_sc_bias_elu_dot_f32 if h.dtype == torch.float32 else lib.torchrl_sc_bias_elu_dot_bf16
    if bias is None:
        bias = _zeros(h.shape[-1], h.dtype)
    fn(h.data_ptr(), bias.data_ptr(), h.shape[0], h.shape[1], weight.data_ptr(),
       0.0 if out_bias is None else float(out_bias), out.data_ptr())
    return out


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
        return torch.tanh(y) if tanh else y
    lib.torchrl_sc_layer_norm_tanh_f32(
        h.data_ptr(), weight.data_ptr(), bias.data_ptr(), h.shape[0] * h.shape[1], h.shape[2], h.shape[1],
        float(eps), int(tanh),
    )
    return h


def _plain(t: torch.Tensor, dtypes: tuple[torch.dtype, ...]) -> bool:
    """Whether a kernel can read ``t`` directly: a contiguous CPU tensor of one of
    ``dtypes`` that autograd does not need to track."""
    return (
        t.device.type == "cpu" and t.dtype in dtypes and t.is_contiguous()
        and not (t.requires_grad and torch.is_grad_enabled())
    )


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


def _zeros(cols: int, dtype: torch.dtype) -> torch.Tensor:
    key = f"zeros-{cols}-{dtype}"
    z = _state.get(key)
    if z is None:
        z = _state[key] = torch.zeros(cols, dtype=dtype)
    return z  # type: ignore[return-value]


# ---------------------------------------------------------------------------- loading
def _library() -> ctypes.CDLL | None:
    if "lib" in _state:
        return _state["lib"]  # type: ignore[return-value]
    with _lock:
        if "lib" not in _state:
            lib = None
            if os.environ.get("TORCHRL_SC_NATIVE", "1") != "0":
                try:
                    lib = _load()
                    _self_check(lib)
                except Exception as err:  # no compiler, a read-only cache, a wrong result ...
                    warnings.warn(
                        f"torchrl_sc native kernels unavailable, using PyTorch ops instead: {err}",
                        RuntimeWarning,
                        stacklevel=3,
                    )
                    lib = None
            _state["lib"] = lib
    return _state["lib"]  # type: ignore[return-value]


def _cache_dir() -> Path:
    root = os.environ.get("TORCHRL_SC_CACHE_DIR")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "torchrl_sc"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _load() -> ctypes.CDLL:
    source = _SOURCE.read_bytes()
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC)")
    cache = _cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    errors = []
    for flags in _FLAG_SETS:
        key = hashlib.sha256(b"\0".join([source, compiler.encode(), " ".join(flags).encode(),
                                          _cpu_flags().encode(), platform.machine().encode()])).hexdigest()[:16]
        path = cache / f"activations-{key}.so"
        if not path.exists():
            # compile next to the target, then rename: concurrent processes never load a
            # half-written file
            fd, tmp = tempfile.mkstemp(suffix=".so", dir=cache)
            os.close(fd)
            cmd = [compiler, *flags, "-std=c99", "-shared", "-fPIC", str(_SOURCE), "-o", tmp]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                os.unlink(tmp)
                errors.append(f"{' '.join(cmd)}: {proc.stderr.strip()[-300:]}")
                continue
            os.replace(tmp, path)
        lib = ctypes.CDLL(str(path))
        if lib.torchrl_sc_abi_version() != _ABI_VERSION:
            raise RuntimeError(f"{path} is not this version's library")
        for name in ("torchrl_sc_bias_elu_f32", "torchrl_sc_bias_elu_bf16"):
            fn = getattr(lib, name)
            fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [ctypes.c_int64] * 4
            fn.restype = None
        for name in ("torchrl_sc_bias_elu_dot_f32", "torchrl_sc_bias_elu_dot_bf16"):
            fn = getattr(lib, name)
            fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p,
                           ctypes.c_float, ctypes.c_void_p]
            fn.restype = None
        fn = lib.torchrl_sc_layer_norm_tanh_f32
        fn.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_int64] * 3 + [ctypes.c_float, ctypes.c_int]
        fn.restype = None
        return lib
    raise RuntimeError("compilation failed: " + " | ".join(errors))


def _self_check(lib: ctypes.CDLL) -> None:
    """Compare the kernel with PyTorch's ELU on a grid of values, in both dtypes."""
    z = torch.linspace(-100.0, 100.0, 4002, dtype=torch.float64).reshape(3, 1, -1)
    z = z + torch.tensor([0.0, 0.3, -0.7], dtype=torch.float64).view(3, 1, 1) * 1e-3
    bias = torch.linspace(-2.0, 2.0, z.shape[-1], dtype=torch.float64)
    for dtype, fn, tol in ((torch.float32, lib.torchrl_sc_bias_elu_f32, 1e-5),
                           (torch.bfloat16, lib.torchrl_sc_bias_elu_bf16, 1e-2)):
        h, b = z.to(dtype).contiguous(), bias.to(dtype).contiguous()
        expected = torch.nn.functional.elu(h.double() + b.double()).to(dtype).double()
        fn(h.data_ptr(), b.data_ptr(), h.numel() // h.shape[-1], h.shape[-1], 1, 1)
        err = ((h.double() - expected).abs() / expected.abs().clamp_min(1.0)).max().item()
        if not err <= tol:
            raise RuntimeError(f"self-check failed for {dtype}: relative error {err:.2e} > {tol:.0e}")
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
