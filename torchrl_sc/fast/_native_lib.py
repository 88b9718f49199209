"""The native kernels' switch and library: turned on or off (:func:`set_enabled`), compiled
and loaded on first use (:mod:`torchrl_sc.fast._build`), checked against PyTorch once
(:mod:`torchrl_sc.fast._native_check`), and the checks every wrapper makes before handing
a tensor to a kernel. The public names are re-exported by :mod:`torchrl_sc.fast.native`.
"""

from __future__ import annotations

import ctypes
import os
import threading
import warnings

import torch

from torchrl_sc.fast._build import load
from torchrl_sc.fast._native_check import self_check
from torchrl_sc.fast._native_mlp import ACT_CODES, stacked_mlp_function
from torchrl_sc.fast._warn import FastPathWarning, warn_once

__all__ = ["available", "enabled", "set_enabled"]

_lock = threading.Lock()
_state: dict[str, object] = {}


def set_enabled(flag: bool) -> None:
    """Turn the native kernels on (compiled and loaded on first use) or off (PyTorch ops).

    Examples:
        >>> before = enabled()
        >>> set_enabled(False); available()
        False
        >>> set_enabled(before)
    """
    _state["enabled"] = bool(flag)


def enabled() -> bool:
    """Whether the native kernels are turned on (:func:`set_enabled`)."""
    return bool(_state.get("enabled", False))


def available() -> bool:
    """Whether the native kernels are on and loaded (compiling them on the first call).

    Examples:
        >>> isinstance(available(), bool)
        True
    """
    return library() is not None


def library() -> ctypes.CDLL | None:
    """The loaded library, or ``None`` when the kernels are off or unavailable (the first
    call compiles, loads and checks it; a failure warns once and is remembered)."""
    if not _state.get("enabled", False):
        return None
    if "lib" in _state:
        return _state["lib"]  # type: ignore[return-value]
    with _lock:
        if "lib" not in _state:
            lib = None
            if os.environ.get("TORCHRL_SC_NATIVE", "1") != "0":
                try:
                    lib = load()
                    self_check(lib, stacked_mlp_function, ACT_CODES)
                except Exception as err:  # no compiler, a read-only cache, a wrong result ...
                    warnings.warn(
                        f"torchrl_sc native kernels unavailable, using PyTorch ops instead: {err}",
                        FastPathWarning,
                        stacklevel=3,
                    )
                    lib = None
            _state["lib"] = lib
    return _state["lib"]  # type: ignore[return-value]


def plain(t: torch.Tensor, dtypes: tuple[torch.dtype, ...]) -> bool:
    """Whether a kernel can read ``t`` directly: a contiguous CPU tensor of one of
    ``dtypes`` that autograd does not need to track."""
    return on_cpu(t) and t.dtype in dtypes and t.is_contiguous() and not (t.requires_grad and torch.is_grad_enabled())


def on_cpu(t: torch.Tensor) -> bool:
    """Whether ``t`` is on the CPU; the kernels are CPU only: with them on, a tensor
    elsewhere (CUDA) says so once and takes the PyTorch ops."""
    if t.device.type != "cpu" and enabled():
        warn_once(f"torchrl_sc.fast: the C kernels run on CPU only; {t.device.type} tensors take the PyTorch ops")
    return t.device.type == "cpu"


def zeros(cols: int, dtype: torch.dtype) -> torch.Tensor:
    """A cached zero vector (a kernel's missing bias)."""
    key = f"zeros-{cols}-{dtype}"
    z = _state.get(key)
    if z is None:
        z = _state[key] = torch.zeros(cols, dtype=dtype)
    return z  # type: ignore[return-value]
