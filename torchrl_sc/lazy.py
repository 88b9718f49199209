"""Names of a package that load on first use (PEP 562): its face lists them, importing the
package imports none of their modules, and the first ``package.NAME`` imports the module
that defines it. The package faces of :mod:`torchrl_sc`, :mod:`torchrl_sc.lab`,
:mod:`torchrl_sc.fitness` and :mod:`torchrl_sc.collectors` use it, so that ``import
torchrl_sc`` and the command line's light paths do not load torch or the envs."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any

__all__ = ["lazy_names"]


def lazy_names(
    package: str, origin: Mapping[str, str], public: Iterable[str], *, subpackages: bool = False
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package``, whose public names come from the
    modules ``origin`` names (``{name: module}``, full module names).

    Args:
        package: the package's ``__name__``.
        origin: for each public name, the module that defines it.
        public: the package's ``__all__`` (what ``dir()`` lists besides its globals).
        subpackages: ``package.sub`` also imports the subpackage or module ``sub`` on first use.

    Examples:
        >>> import torchrl_sc.fitness as fitness
        >>> fitness.spearman.__module__
        'torchrl_sc.fitness.rank'
    """
    names = tuple(public)

    def __getattr__(name: str) -> Any:
        module = origin.get(name)
        if module is not None:
            value = getattr(importlib.import_module(module), name)
            setattr(sys.modules[package], name, value)  # later lookups skip this function
            return value
        if subpackages and not name.startswith("_"):
            try:
                return importlib.import_module(f"{package}.{name}")
            except ModuleNotFoundError as err:
                if err.name != f"{package}.{name}":
                    raise
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *names})

    return __getattr__, __dir__
