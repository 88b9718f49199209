"""Which device a run uses, its random streams, and draws that work with a generator on any device.

Everything a trainer builds lives on one device (population, RL agent, replay buffer,
surrogate, evolution operators); the envs run on the CPU and the population
collector moves each step's observations there and the actions back, once per step.
:func:`resolve_device` turns the ``device`` option (``cpu``, ``cuda``, ``cuda:N``,
``auto``) into a :class:`torch.device` once.

The draw helpers (:func:`rand`, :func:`randn`, :func:`randint`, :func:`randperm`) sample
on the generator's own device (a :class:`torch.Generator` only draws on its device) and
return the result on ``device``: with a CPU generator and ``device="cpu"`` they are the
plain ``torch.rand(..., generator=g)`` calls, so CPU runs keep their numbers.

A run draws from generators it owns, never from torch's global RNG: :class:`TorchRNG` is
the stream of the parts that have no generator of their own (initial weights, replay
sampling, TD3's target noise), and :func:`drawing_from` runs code that can only draw from
the global RNG (``nn.Linear``'s initialisation, TorchRL's ``TD3Loss``) on a generator
instead, leaving the global RNG as it was.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import torch

__all__ = [
    "DEVICE_CHOICES",
    "TorchRNG",
    "check_device_name",
    "check_init_generator",
    "drawing_from",
    "rand",
    "randint",
    "randn",
    "randperm",
    "resolve_device",
]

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


def _global_state(device: torch.device) -> torch.Tensor:
    if device.type == "cpu":
        return torch.get_rng_state()
    return torch.get_device_module(device).get_rng_state(device)


def _set_global_state(device: torch.device, state: torch.Tensor) -> None:
    if device.type == "cpu":
        torch.set_rng_state(state)
    else:
        torch.get_device_module(device).set_rng_state(state, device)


def check_init_generator(generator: torch.Generator | None) -> None:
    """A generator of initial weights must draw on the CPU, where the networks are built
    (``torch.nn`` layers draw from the CPU's global RNG, which :func:`drawing_from` swaps).

    Examples:
        >>> check_init_generator(torch.Generator())
    """
    if generator is not None and (not isinstance(generator, torch.Generator) or generator.device.type != "cpu"):
        where = generator.device if isinstance(generator, torch.Generator) else type(generator).__name__
        raise ValueError(f"generator: must be a CPU torch.Generator (the networks are built on the CPU), got {where}")


@contextmanager
def drawing_from(generator: torch.Generator | None) -> Iterator[None]:
    """Run the block's draws from torch's global RNG of ``generator``'s device from
    ``generator`` instead: the generator advances by what the block drew, and the global
    RNG is left as it was. For code that takes no generator (``nn.Linear``'s
    initialisation, TorchRL's ``TD3Loss`` target noise). ``None``: the block draws from the
    global RNG as usual. The block must not draw from ``generator`` itself (its state on the
    way out is the global RNG's), nor nest another block on the same generator.

    Args:
        generator: the stream to draw from, or ``None``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> before = torch.get_rng_state()
        >>> with drawing_from(g):
        ...     w = torch.nn.Linear(3, 2).weight
        >>> torch.equal(torch.get_rng_state(), before)
        True
        >>> _ = torch.manual_seed(0)
        >>> torch.equal(w, torch.nn.Linear(3, 2).weight)
        True
    """
    if generator is None:
        yield
        return
    device = generator.device
    saved = _global_state(device)
    _set_global_state(device, generator.get_state())
    try:
        yield
    finally:
        generator.set_state(_global_state(device))
        _set_global_state(device, saved)


class TorchRNG:
    """The torch random stream of one run's parts that have no generator of their own:
    the networks' initial weights (drawn on the CPU), the replay buffer's sampling and TD3's
    target-policy noise (drawn on the run's device). On a CPU run both are one generator,
    the stream ``torch.manual_seed(seed)`` gives the global RNG, drawn from in the same order,
    so a run seeded this way has the numbers of one seeded through the global RNG; elsewhere
    the device's own generator is seeded with ``seed`` too. Checkpointed as one component
    (``state_dict`` / ``load_state_dict`` set the generators' states in place, so every
    part holding them follows).

    Args:
        seed: the seed of both generators.
        device: the run's device (default: the CPU).

    Examples:
        >>> rng = TorchRNG(0)
        >>> rng.cpu is rng.device_generator
        True
        >>> state = rng.state_dict(); a = torch.rand(2, generator=rng.cpu)
        >>> rng.load_state_dict(state); torch.equal(a, torch.rand(2, generator=rng.cpu))
        True
    """

    def __init__(self, seed: int, device: torch.device | str | None = None) -> None:
        self.device = torch.device(device if device is not None else "cpu")
        self.cpu = torch.Generator().manual_seed(seed)
        self.device_generator = (
            self.cpu if self.device.type == "cpu" else torch.Generator(device=self.device).manual_seed(seed)
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(device={self.device})"

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"cpu": self.cpu.get_state()}
        if self.device_generator is not self.cpu:
            out["device"] = self.device_generator.get_state()
        return out

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if "cpu" not in state_dict:
            raise ValueError(
                f"TorchRNG.load_state_dict: not a run's own streams (keys {', '.join(sorted(state_dict))}): "
                "a state of torch's global RNG, written before runs drew from their own"
            )
        if ("device" in state_dict) != (self.device_generator is not self.cpu):
            raise ValueError(
                f"TorchRNG.load_state_dict: the state is of a run on another kind of device than {self.device}"
            )
        self.cpu.set_state(state_dict["cpu"])
        if "device" in state_dict:
            self.device_generator.set_state(state_dict["device"])
