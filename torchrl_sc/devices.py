"""Which device a run uses, and random draws that work with a generator on any device.

Everything a trainer builds lives on one device (issue 14: population, RL agent, replay
buffer, surrogate, evolution operators); the envs run on the CPU and the population
collector moves each step's observations there and the actions back, once per step.
:func:`resolve_device` turns the ``device`` option (``cpu``, ``cuda``, ``cuda:N``,
``auto``) into a :class:`torch.device` once.

The draw helpers (:func:`rand`, :func:`randn`, :func:`randint`, :func:`randperm`) sample
on the generator's own device (a :class:`torch.Generator` only draws on its device) and
return the result on ``device``: with a CPU generator and ``device="cpu"`` they are the
plain ``torch.rand(..., generator=g)`` calls, so CPU runs keep their numbers.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import torch

__all__ = ["DEVICE_CHOICES", "check_device_name", "rand", "randint", "randn", "randperm", "resolve_device"]

#: what the ``device`` option accepts (``cuda:N``: the N-th GPU)
DEVICE_CHOICES = "cpu, cuda, cuda:N or auto"

_PATTERN = re.compile(r"^(cpu|cuda|auto|cuda:\d+)$")

Size = int | Sequence[int] | torch.Size


def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """The :class:`torch.device` of a ``device`` option.

    Args:
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"auto"`` (``"cuda"`` when
            ``torch.cuda.is_available()``, else ``"cpu"``), ``None`` (``"auto"``) or a
            :class:`torch.device` of those types.

    Raises:
        ValueError: another string, or CUDA asked for where it is not available (or
            ``cuda:N`` beyond the visible GPUs); one line naming ``device``.

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("auto") == (torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))
        True
        >>> resolve_device("tpu")
        Traceback (most recent call last):
        ...
        ValueError: device: must be cpu, cuda, cuda:N or auto, got 'tpu'
    """
    if device is None:
        device = "auto"
    if isinstance(device, torch.device):
        if device.type not in ("cpu", "cuda"):
            raise ValueError(f"device: must be {DEVICE_CHOICES}, got {str(device)!r}")
        device = str(device)
    device = check_device_name(device)
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} asked for, but CUDA is not available here (use cpu or auto)")
    out = torch.device(device)
    if out.index is not None and out.index >= torch.cuda.device_count():
        raise ValueError(
            f"device: must name a visible GPU, cuda:0 to cuda:{torch.cuda.device_count() - 1}, got {device!r}"
        )
    return out


def check_device_name(device: object) -> str:
    """``device`` if it is spelled as a ``device`` option (``cpu``, ``cuda``, ``cuda:N``,
    ``auto``), without asking whether it exists here: for a run placed elsewhere (a sweep's
    Ray task), checked again by :func:`resolve_device` where it runs.

    Raises:
        ValueError: another value; one line naming ``device``.

    Examples:
        >>> check_device_name("cuda:1")
        'cuda:1'
        >>> check_device_name("gpu")
        Traceback (most recent call last):
        ...
        ValueError: device: must be cpu, cuda, cuda:N or auto, got 'gpu'
    """
    if not isinstance(device, str) or not _PATTERN.match(device):
        raise ValueError(f"device: must be {DEVICE_CHOICES}, got {device!r}")
    return device


def _draw_device(generator: torch.Generator | None, device: torch.device | str | None) -> torch.device | None:
    return generator.device if generator is not None else (None if device is None else torch.device(device))


def _size(size: Size) -> tuple[int, ...]:
    return (size,) if isinstance(size, int) else tuple(size)


def rand(
    size: Size,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """``torch.rand(size)`` drawn with ``generator`` on its device, returned on ``device``
    (default: the generator's device, or the CPU without a generator).

    Examples:
        >>> g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
        >>> torch.equal(rand(3, generator=g1), torch.rand(3, generator=g2))
        True
    """
    out = torch.rand(_size(size), generator=generator, device=_draw_device(generator, device), dtype=dtype)
    return out if device is None else out.to(device)


def randn(
    size: Size,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """``torch.randn(size)``, drawn and placed as :func:`rand`.

    Examples:
        >>> randn((2, 3), generator=torch.Generator().manual_seed(0)).shape
        torch.Size([2, 3])
    """
    out = torch.randn(_size(size), generator=generator, device=_draw_device(generator, device), dtype=dtype)
    return out if device is None else out.to(device)


def randint(
    high: int,
    size: Size,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """``torch.randint(high, size)`` (``int64``), drawn and placed as :func:`rand`.

    Examples:
        >>> int(randint(5, (10,), generator=torch.Generator().manual_seed(0)).max()) < 5
        True
    """
    out = torch.randint(high, _size(size), generator=generator, device=_draw_device(generator, device))
    return out if device is None else out.to(device)


def randperm(
    n: int, *, generator: torch.Generator | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """``torch.randperm(n)``, drawn and placed as :func:`rand`.

    Examples:
        >>> sorted(randperm(4, generator=torch.Generator().manual_seed(0)).tolist())
        [0, 1, 2, 3]
    """
    out = torch.randperm(n, generator=generator, device=_draw_device(generator, device))
    return out if device is None else out.to(device)
