"""The optional fast backend: hand-written update steppers, the surrogate's hand path, the
population's batched-matmul forward and (opt-in) C kernels.

The core (:mod:`torchrl_sc.agents`, :mod:`torchrl_sc.fitness`,
:mod:`torchrl_sc.population`) never imports this package: :func:`enable` registers its
implementations in the core's extension points (:mod:`torchrl_sc.backends`), and
:func:`disable` takes them out. Everything here computes what the core computes (tested
equal in ``tests/test_fast_paths.py`` / ``tests/test_critic_arch.py`` /
``tests/test_native.py``); where a fast path does not cover a network, a loss or a batch it
says so once (an INFO line of the ``torchrl_sc.fast`` logger; the opt-in C kernels: a
:class:`FastPathWarning`) and the core's implementation runs.

* ``"ddpg_stepper"`` / ``"td3_stepper"``: :class:`~torchrl_sc.fast.steppers.LeanDDPGStepper`
  / :class:`~torchrl_sc.fast.steppers.LeanTD3Stepper`, subclasses of the core's steppers
  running the lean update (:mod:`torchrl_sc.fast.lean`: flat buffers, hand-written passes,
  :class:`~torchrl_sc.fast.steppers.LeanSoftUpdate`);
* ``"critic_fitness"``: :func:`~torchrl_sc.fast.surrogate.kernel_fitness`;
* ``"population"``: :class:`~torchrl_sc.fast.population.BatchedMatmulPopulation`;
* ``kernels=True`` also turns on :mod:`torchrl_sc.fast.native` (compiled with the system C
  compiler on first use; off by default).

Examples:
    >>> import torchrl_sc.fast
    >>> from torchrl_sc import DDPGAgent
    >>> was = torchrl_sc.fast.enabled()
    >>> torchrl_sc.fast.enable()
    >>> DDPGAgent(3, 1).backend, DDPGAgent(3, 1, backend="core").backend
    ('fast', 'core')
    >>> torchrl_sc.fast.disable()
    >>> DDPGAgent(3, 1).backend
    'core'
    >>> if was: torchrl_sc.fast.enable()
"""

from __future__ import annotations

import torchrl_sc.fast.native as native
from torchrl_sc import backends
from torchrl_sc.fast._warn import FastPathWarning
from torchrl_sc.fast.population import BatchedMatmulPopulation
from torchrl_sc.fast.steppers import LeanDDPGStepper, LeanTD3Stepper
from torchrl_sc.fast.surrogate import kernel_fitness

__all__ = ["IMPLEMENTATIONS", "FastPathWarning", "disable", "enable", "enabled", "kernels_enabled"]

#: what this backend puts in each slot of :mod:`torchrl_sc.backends`
IMPLEMENTATIONS = {
    "ddpg_stepper": LeanDDPGStepper,
    "td3_stepper": LeanTD3Stepper,
    "critic_fitness": kernel_fitness,
    "population": BatchedMatmulPopulation(),
}


def enable(*, kernels: bool = False) -> None:
    """Register the fast implementations in the core's extension points (for everything
    built or run from now on); :func:`torchrl_sc.backends.select` ``("fast")`` calls it.

    Keyword Args:
        kernels: also use the C kernels (:mod:`torchrl_sc.fast.native`); off by default.
    """
    for slot, implementation in IMPLEMENTATIONS.items():
        backends.register(slot, implementation)
    native.set_enabled(kernels)


def disable() -> None:
    """Take the fast implementations out again (the C kernels too); agents and surrogates
    built earlier keep what they were built with."""
    for slot in IMPLEMENTATIONS:
        backends.unregister(slot)
    native.set_enabled(False)


def enabled() -> bool:
    """Whether :func:`enable` is in effect."""
    return backends.registered("ddpg_stepper") is LeanDDPGStepper


def kernels_enabled() -> bool:
    """Whether the C kernels are turned on (they may still be unavailable: no compiler)."""
    return native.enabled()
