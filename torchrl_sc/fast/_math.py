"""Element-wise functions of the fast backend that need nothing else of it (imported by
its kernels, its population forward and the native fallbacks alike)."""

from __future__ import annotations

import torch

__all__ = ["TANH_VIA_SIGMOID_MIN", "tanh"]

# tanh through the sigmoid pays from about this many elements (docs/performance.md); below,
# torch.tanh's single call costs less than the three passes
TANH_VIA_SIGMOID_MIN = 8192


def tanh(z: torch.Tensor) -> torch.Tensor:
    """``tanh(z)`` as ``2 sigmoid(2 z) - 1`` for tensors of at least
    :data:`TANH_VIA_SIGMOID_MIN` elements, :func:`torch.tanh` otherwise.

    The same function, equal to :func:`torch.tanh` up to ~2e-7 absolute, without
    torch's CPU tanh kernel, which costs about twice the three passes of this form on the
    actors' ``[128, 400]`` hidden layers (``docs/performance.md``). When ``z`` needs a
    gradient, :func:`torch.tanh` runs instead (the kernels' own backward uses the output,
    ``tanh'(z) = 1 - tanh(z)^2``).

    Examples:
        >>> z = torch.linspace(-4, 4, 9 * 1024).reshape(9, 1024)
        >>> torch.allclose(tanh(z), torch.tanh(z), atol=1e-6)
        True
    """
    if z.numel() < TANH_VIA_SIGMOID_MIN or (z.requires_grad and torch.is_grad_enabled()):
        return torch.tanh(z)
    y = torch.mul(z, 2.0).sigmoid_()
    return y.mul_(2.0).sub_(1.0)
