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

__all__ = ["versions"]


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
