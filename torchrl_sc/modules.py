"""Bases of the library's TensorDict modules: renamable keys, as TorchRL's objectives have
them, and the population TensorDict they read.

A module lists its keys in a nested ``_AcceptedKeys`` dataclass; :class:`KeyedModule` gives
it ``tensor_keys`` (an instance of that dataclass), ``set_keys`` and ``in_keys`` /
``out_keys`` kept in sync through ``_update_keys``. :class:`PopulationModule` adds the
actors' architecture that turns a population TensorDict's ``"params"`` into a
:class:`~torchrl_sc.population.Population`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Any

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_sc.population import Population

__all__ = ["KeyedModule", "PopulationModule", "registered_module", "registered_modules"]


class KeyedModule(TensorDictModuleBase):
    """A :class:`~tensordict.nn.TensorDictModuleBase` whose keys are renamable.

    Subclasses define ``_AcceptedKeys`` (a dataclass of key names with defaults) and
    ``_update_keys`` (sets ``in_keys`` / ``out_keys`` from ``self.tensor_keys``).

    Examples:
        >>> from dataclasses import dataclass
        >>> class Double(KeyedModule):
        ...     @dataclass
        ...     class _AcceptedKeys:
        ...         x: str = "x"
        ...         y: str = "y"
        ...     def _update_keys(self):
        ...         self.in_keys, self.out_keys = [self.tensor_keys.x], [self.tensor_keys.y]
        ...     def forward(self, td):
        ...         return td.set(self.tensor_keys.y, 2 * td.get(self.tensor_keys.x))
        >>> Double().set_keys(y="z").out_keys
        ['z']
    """

    _AcceptedKeys: Any

    def __init__(self) -> None:
        super().__init__()
        self.tensor_keys = self._AcceptedKeys()
        self._update_keys()

    def set_keys(self, **kwargs: NestedKey) -> KeyedModule:
        """Rename keys (one-line ``ValueError`` for a name that is not an accepted key)."""
        accepted = [f.name for f in fields(self._AcceptedKeys)]
        for key, value in kwargs.items():
            if key not in accepted:
                raise ValueError(f"{key} is not an accepted key; accepted: {', '.join(accepted)}")
            setattr(self.tensor_keys, key, value)
        self._update_keys()
        return self

    def _update_keys(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


class PopulationModule(KeyedModule):
    """A :class:`KeyedModule` over a population TensorDict ``[n]`` whose ``_AcceptedKeys``
    has ``params``: the stacked actor parameters, run with the architecture given by
    :meth:`set_actor`.

    Keyword Args:
        actor: the actors' architecture (an actor module, or a :class:`Population` whose
            architecture is used); may be set later with :meth:`set_actor`.
    """

    def __init__(self, *, actor: nn.Module | Population | None = None) -> None:
        super().__init__()
        self.template: Population | None = None
        if actor is not None:
            self.set_actor(actor)

    def set_actor(self, actor: nn.Module | Population) -> PopulationModule:
        """The actors' architecture, used to run a population TensorDict's ``"params"``."""
        self.template = actor[[0]] if isinstance(actor, Population) else Population.from_modules(actor)
        return self

    def population(self, tensordict: TensorDictBase) -> Population:
        """The population held by ``tensordict``'s ``"params"`` (and ``"memory"``, the
        genetic memories, where the architecture's population keeps them)."""
        if self.template is None:
            raise RuntimeError(f"{type(self).__name__}: no actor architecture; pass actor= or call set_actor()")
        population = self.template.with_params(tensordict.get(self.tensor_keys.params))
        if self.template.memory is not None and "memory" in tensordict.keys():  # PDERL's genetic memories
            memory = tensordict.get("memory")
            population.memory = self.template.memory.with_rows(memory.get("states"), memory.get("count"))
        return population


def registered_modules(trainer: Any, predicate: Callable[[Any], bool]) -> list[Any]:
    """The modules ``trainer`` registered (TorchRL's ``Trainer.register_module``) for which
    ``predicate`` holds, in registration order: the hooks find each other this way, in the
    one table TorchRL keeps of a trainer's modules (it has no public accessor:
    ``Trainer._modules``).

    Examples:
        >>> from types import SimpleNamespace
        >>> trainer = SimpleNamespace(_modules={"a": 1, "b": "x", "c": 2})
        >>> registered_modules(trainer, lambda m: isinstance(m, int))
        [1, 2]
    """
    return [m for m in getattr(trainer, "_modules", {}).values() if predicate(m)]


def registered_module(trainer: Any, predicate: Callable[[Any], bool]) -> Any | None:
    """The one module ``trainer`` registered for which ``predicate`` holds, or ``None``
    (:func:`registered_modules`).

    Raises:
        RuntimeError: more than one registered module matches.

    Examples:
        >>> from types import SimpleNamespace
        >>> trainer = SimpleNamespace(_modules={"a": 1, "b": "x"})
        >>> registered_module(trainer, lambda m: isinstance(m, str))
        'x'
    """
    found = registered_modules(trainer, predicate)
    if len(found) > 1:
        raise RuntimeError(f"this trainer has {len(found)} modules of one kind registered; expected one")
    return found[0] if found else None
