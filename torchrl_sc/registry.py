"""Which torchrl_sc components are attached to which trainer.

Hooks find each other through this weak registry instead of attributes set on a user's
TorchRL :class:`~torchrl.trainers.Trainer`: :class:`~torchrl_sc.trainers.hooks.EvolutionHook`
attaches itself (and, when it evaluates the population, its population evaluation) at
``register``, and the SC controls and the RL sync hook look them up there. Entries go away
with the trainer.
"""

from __future__ import annotations

import weakref
from typing import Any

__all__ = ["attach", "attached", "population_evaluation"]

_ATTACHED: weakref.WeakKeyDictionary[Any, dict[str, Any]] = weakref.WeakKeyDictionary()


def attach(trainer: Any, role: str, component: Any) -> None:
    """Record ``component`` as ``trainer``'s ``role`` (e.g. ``"evolution"``).

    Raises:
        RuntimeError: ``trainer`` already has a component in that role.
    """
    roles = _ATTACHED.setdefault(trainer, {})
    if role in roles and roles[role] is not component:
        raise RuntimeError(f"this trainer already has a {role} attached")
    roles[role] = component


def attached(trainer: Any, role: str) -> Any | None:
    """``trainer``'s component in ``role``, or ``None``.

    Examples:
        >>> class T: ...
        >>> t = T()
        >>> attach(t, "evolution", "ga")
        >>> attached(t, "evolution"), attached(t, "control")
        ('ga', None)
    """
    return _ATTACHED.get(trainer, {}).get(role)


def population_evaluation(trainer: Any) -> Any | None:
    """What ranks ``trainer``'s population each generation: the library's
    ``GenerationCollector``'s evaluation, or one an evolution hook attached; ``None`` if
    nothing on this trainer evaluates a population."""
    own = getattr(getattr(trainer, "collector", None), "evaluation", None)
    return own if own is not None else attached(trainer, "population_evaluation")
