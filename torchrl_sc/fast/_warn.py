"""One warning per reason when a fast path falls back to the core's."""

from __future__ import annotations

import warnings

__all__ = ["FastPathWarning", "warn_once"]

_SEEN: set[str] = set()


class FastPathWarning(RuntimeWarning):
    """A :mod:`torchrl_sc.fast` path does not apply and the core's implementation runs."""


def warn_once(message: str, *, stacklevel: int = 3) -> None:
    """``warnings.warn(message, FastPathWarning)`` the first time ``message`` is seen.

    Examples:
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as seen:
        ...     warnings.simplefilter("always")
        ...     warn_once("doctest: not covered"); warn_once("doctest: not covered")
        >>> len(seen)
        1
    """
    if message not in _SEEN:
        _SEEN.add(message)
        warnings.warn(message, FastPathWarning, stacklevel=stacklevel)
