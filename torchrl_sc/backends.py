"""Which implementation of the core's hot paths runs: the backend, ``"fast"`` or ``"core"``.

The core (population, surrogate fitness, agents) is complete on its own: TorchRL losses
and optimisation steppers, ``torch.optim.Adam``, ``torch.vmap`` and plain tensor ops. The
optional fast backend (:mod:`torchrl_sc.fast`) replaces some of them with faster
implementations of the same math by *registering* them here; the core looks them up and
never imports the backend at module level, so deleting ``torchrl_sc/fast/`` leaves a working
library.

Which backend runs is one choice per process, made by :func:`select` (``TrainConfig``'s
``backend=`` option calls it for each run). Until something is selected, the process
default applies on first use: the ``TORCHRL_SC_BACKEND`` environment variable (``fast`` or
``core``) if set, else ``fast`` when it is installed and ``core`` otherwise. So a
:class:`~torchrl_sc.agents.DDPGAgent`, :class:`~torchrl_sc.agents.TD3Agent`,
:class:`~torchrl_sc.fitness.CriticFitness` or :class:`~torchrl_sc.population.Population`
built by hand runs what the CLI's default runs, and each says which it runs in its
read-only ``backend`` attribute (``"fast"`` or ``"core"``; shown in its ``repr``). Where the
fast backend does not cover a part (another architecture, a CUDA tensor) the core runs for
it and one INFO line says so, once per reason and process (logger ``torchrl_sc.fast``).

Slots (what is registered in each):

* ``"ddpg_stepper"`` / ``"td3_stepper"``: a subclass of
  :class:`~torchrl_sc.agents.ddpg.DDPGOptimizationStepper` /
  :class:`~torchrl_sc.agents.td3.TD3Stepper` that the agents build;
* ``"critic_fitness"``: ``evaluate(fitness, population, states) -> Tensor | None``, tried
  by :meth:`~torchrl_sc.fitness.critic.CriticFitness.evaluate` before its own chunked
  module path (``None``: not covered); it may have ``covers(fitness) -> bool``;
* ``"population"``: an object with ``forward(template, params, obs, *, per_individual)``
  and ``policy(template, params)`` (each ``None`` where not covered) and
  ``covers(template) -> bool``, tried by :class:`~torchrl_sc.population.Population` before
  ``torch.vmap``.

Components with a ``backend=`` argument resolve it with :func:`resolve`: ``None``
(default) the process's backend, ``"core"`` the core, ``"fast"`` the fast backend's
implementation (an error if it is not installed).

Examples:
    >>> before = snapshot()
    >>> select("core")
    'core'
    >>> selected(), registered("ddpg_stepper") is None
    ('core', True)
    >>> restore(before)
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from typing import Any, TypeVar

__all__ = [
    "BACKENDS",
    "ENV_VAR",
    "SLOTS",
    "check_name",
    "default",
    "installed",
    "register",
    "registered",
    "resolve",
    "restore",
    "select",
    "selected",
    "snapshot",
    "unregister",
]

#: the backends, the default first
BACKENDS: tuple[str, ...] = ("fast", "core")
#: the environment variable that sets the process default (inherited by child processes)
ENV_VAR = "TORCHRL_SC_BACKEND"
SLOTS: tuple[str, ...] = ("ddpg_stepper", "td3_stepper", "critic_fitness", "population")
_FAST = "torchrl_sc.fast"

_T = TypeVar("_T")
_REGISTRY: dict[str, Any] = {}
_STATE = {"decided": False}  # whether select / register / ... has run (else: the default on first use)


def _check(slot: str) -> None:
    if slot not in SLOTS:
        raise ValueError(f"slot must be one of {SLOTS}, got {slot!r}")


def check_name(backend: Any, *, what: str = "backend") -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else a one-line ``ValueError``."""
    if backend not in BACKENDS:
        raise ValueError(f"{what}: must be {' or '.join(BACKENDS)}, got {backend!r}")
    return backend


def installed() -> bool:
    """Whether the fast backend (``torchrl_sc/fast/``) is installed (importable)."""
    if _FAST in sys.modules:
        return True
    try:
        return importlib.util.find_spec(_FAST) is not None
    except (ImportError, ValueError):
        return False


def default() -> str:
    """The process default: ``$TORCHRL_SC_BACKEND`` if set, else ``"fast"`` when it is
    installed and ``"core"`` otherwise.

    Raises:
        ValueError: ``TORCHRL_SC_BACKEND`` is set to something else than ``fast`` / ``core``.
    """
    env = os.environ.get(ENV_VAR)
    if env is not None:
        return check_name(env.strip().lower(), what=ENV_VAR)
    return "fast" if installed() else "core"


def _fast_module() -> Any:
    try:
        return importlib.import_module(_FAST)
    except ModuleNotFoundError as err:
        if err.name is not None and (err.name == _FAST or err.name.startswith(_FAST + ".")):
            raise ValueError(
                f"backend: must be {' or '.join(BACKENDS)}, and fast needs {_FAST}, which is not installed here: "
                "use backend=core"
            ) from None
        raise


def select(backend: str | None = None, *, kernels: bool = False) -> str:
    """Run ``backend`` (``"fast"`` or ``"core"``; ``None``: :func:`default`) for everything
    built or run from now on in this process. Returns the backend selected.

    Keyword Args:
        kernels: with ``"fast"``: its C kernels too (:mod:`torchrl_sc.fast.native`).

    Raises:
        ValueError: an unknown name, ``"fast"`` where it is not installed, or ``kernels``
            with ``"core"``.
    """
    name = default() if backend is None else check_name(backend)
    if name == "fast":
        _fast_module().enable(kernels=kernels)
    else:
        if kernels:
            raise ValueError("native_kernels: the C kernels are part of the fast backend; use backend=fast")
        if _FAST in sys.modules:
            sys.modules[_FAST].disable()  # its C kernels off too
        _REGISTRY.clear()
    _STATE["decided"] = True
    return name


def _ensure() -> None:
    if not _STATE["decided"]:
        select(None)


def selected() -> str:
    """The backend in effect (``"fast"`` when a fast implementation is registered)."""
    _ensure()
    return "fast" if _REGISTRY else "core"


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
    _STATE["decided"] = True


def unregister(slot: str) -> None:
    """Go back to the core's implementation for ``slot``."""
    _check(slot)
    _REGISTRY.pop(slot, None)
    _STATE["decided"] = True


def registered(slot: str) -> Any | None:
    """What is registered for ``slot`` (after the process default is applied), or ``None``."""
    _check(slot)
    _ensure()
    return _REGISTRY.get(slot)


def resolve(slot: str, backend: str | None, default: _T) -> _T:
    """The implementation a component with ``backend=`` uses for ``slot``.

    Args:
        slot: one of :data:`SLOTS`.
        backend: ``None``: the process's (what is registered, else ``default``);
            ``"core"``: ``default``; ``"fast"``: the fast backend's implementation.
        default: the core's implementation.

    Raises:
        ValueError: ``backend`` is not ``None``, ``"fast"`` or ``"core"``, or ``"fast"``
            where it is not installed.

    Examples:
        >>> resolve("ddpg_stepper", "core", "core's")
        "core's"
    """
    _check(slot)
    if backend is None:
        found = registered(slot)
        return default if found is None else found
    if check_name(backend) == "core":
        return default
    found = _REGISTRY.get(slot)
    return found if found is not None else _fast_module().IMPLEMENTATIONS[slot]


def snapshot() -> dict[str, Any]:
    """What is registered now (to :func:`restore` later, e.g. around a test)."""
    return dict(_REGISTRY)


def restore(state: dict[str, Any]) -> None:
    """Register exactly ``state`` (a :func:`snapshot`)."""
    _REGISTRY.clear()
    _REGISTRY.update(state)
    _STATE["decided"] = True
