"""Extension points of the core that an optional backend fills.

The core (population, surrogate fitness, agents) is complete on its own: TorchRL losses
and optimisation steppers, ``torch.optim.Adam``, ``torch.vmap`` and plain tensor ops. An
optional backend (the library's is :mod:`torchrl_sc.fast`) replaces some of them with
faster implementations of the same math by *registering* them here; the core looks them up
and never imports the backend, so deleting the backend leaves a working library.

Slots (what is registered in each):

* ``"ddpg_stepper"`` / ``"td3_stepper"``: a subclass of
  :class:`~torchrl_sc.agents.ddpg.DDPGOptimizationStepper` /
  :class:`~torchrl_sc.agents.td3.TD3Stepper` that the agents build;
* ``"critic_fitness"``: ``evaluate(fitness, population, states) -> Tensor | None``, tried
  by :meth:`~torchrl_sc.fitness.critic.CriticFitness.evaluate` before its own chunked
  module path (``None``: not covered);
* ``"population"``: an object with ``forward(template, params, obs, *, per_individual)``
  and ``policy(template, params)`` (each ``None`` where not covered) tried by
  :class:`~torchrl_sc.population.Population` before ``torch.vmap``.

Components with a ``fast=`` argument resolve it with :func:`resolve`: ``None`` (default)
uses what is registered, ``False`` the core, ``True`` requires a registered backend.
"""

from __future__ import annotations

from typing import Any, TypeVar

__all__ = ["SLOTS", "register", "registered", "resolve", "restore", "snapshot", "unregister"]

SLOTS: tuple[str, ...] = ("ddpg_stepper", "td3_stepper", "critic_fitness", "population")

_T = TypeVar("_T")
_REGISTRY: dict[str, Any] = {}


def _check(slot: str) -> None:
    if slot not in SLOTS:
        raise ValueError(f"slot must be one of {SLOTS}, got {slot!r}")


def register(slot: str, implementation: Any) -> None:
    """Use ``implementation`` for ``slot`` from now on (replacing any earlier one).

    Examples:
        >>> before = snapshot()
        >>> register("population", "mine")
        >>> registered("population")
        'mine'
        >>> restore(before)
    """
    _check(slot)
    _REGISTRY[slot] = implementation


def unregister(slot: str) -> None:
    """Go back to the core's implementation for ``slot``."""
    _check(slot)
    _REGISTRY.pop(slot, None)


def registered(slot: str) -> Any | None:
    """What is registered for ``slot``, or ``None``."""
    _check(slot)
    return _REGISTRY.get(slot)


def resolve(slot: str, fast: bool | None, default: _T) -> _T:
    """The implementation a component with ``fast=`` uses for ``slot``.

    Args:
        slot: one of :data:`SLOTS`.
        fast: ``None``: the registered one if any, else ``default``; ``False``:
            ``default``; ``True``: the registered one (an error if none is).
        default: the core's implementation.

    Raises:
        ValueError: ``fast=True`` and nothing is registered, or ``fast`` is not a bool / None.

    Examples:
        >>> resolve("ddpg_stepper", False, "core")
        'core'
    """
    _check(slot)
    if fast is not None and not isinstance(fast, bool):
        raise ValueError(f"fast must be None, True or False, got {fast!r}")
    found = _REGISTRY.get(slot)
    if fast is True and found is None:
        raise ValueError(f"fast=True needs a fast backend for {slot!r}: call torchrl_sc.fast.enable() first")
    return default if fast is False or found is None else found


def snapshot() -> dict[str, Any]:
    """What is registered now (to :func:`restore` later, e.g. around a test)."""
    return dict(_REGISTRY)


def restore(state: dict[str, Any]) -> None:
    """Register exactly ``state`` (a :func:`snapshot`)."""
    _REGISTRY.clear()
    _REGISTRY.update(state)
