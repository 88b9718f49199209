"""The version stamp: which ``torchrl_sc``, torch, TorchRL and tensordict are running.

The core writes it into what it saves (an exported actor's spec, :mod:`torchrl_sc.export`);
the experiment layer adds it to every session of a run (:mod:`torchrl_sc.lab.provenance`).
It lives here, in the core, because the core never imports :mod:`torchrl_sc.lab`.

Examples:
    >>> from torchrl_sc.versions import versions
    >>> sorted(versions())
    ['tensordict', 'torch', 'torchrl', 'torchrl_sc']
"""

from __future__ import annotations

import platform
from pathlib import Path

__all__ = ["cpu", "versions"]


def versions() -> dict[str, str]:
    """The versions of ``torchrl_sc``, torch, TorchRL and tensordict that are running."""
    import tensordict
    import torch
    import torchrl

    import torchrl_sc

    return {
        "torchrl_sc": torchrl_sc.__version__,
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
    }


def cpu() -> str:
    """The CPU, as far as it decides speed and float rounding: ``/proc/cpuinfo``'s model
    name, family and model numbers, and its vector extensions (two machines that both say
    "AMD EPYC" may be different generations with different GEMM kernels);
    :func:`platform.processor` where there is no ``/proc/cpuinfo``.

    Examples:
        >>> isinstance(cpu(), str) and len(cpu()) > 0
        True
    """
    try:
        info: dict[str, str] = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        return platform.processor() or platform.machine()
    simd = sorted(f for f in info.get("flags", "").split() if f.startswith(("avx", "amx", "fma")))
    model = f"{info.get('model name', '?')} (family {info.get('cpu family', '?')} model {info.get('model', '?')}"
    return f"{model}; {' '.join(simd)})"
