"""One notice per reason when a fast path falls back to the core's: an INFO line of the
``torchrl_sc.fast`` logger where a default path does not cover a part (:func:`info_once`),
a :class:`FastPathWarning` where an opt-in one cannot run (:func:`warn_once`: the C kernels)."""

from __future__ import annotations

import logging
import warnings

__all__ = ["FastPathWarning", "info_once", "logger", "warn_once"]

_SEEN: set[str] = set()
#: where the fallbacks of the fast backend are logged (INFO)
logger = logging.getLogger("torchrl_sc.fast")


class FastPathWarning(RuntimeWarning):
    """An opt-in :mod:`torchrl_sc.fast` path (its C kernels) cannot run and PyTorch's ops run."""


def info_once(message: str) -> None:
    """Log ``message`` at INFO the first time it is seen in this process.

    Examples:
        >>> import logging
        >>> logging.getLogger("torchrl_sc.fast").isEnabledFor(logging.DEBUG)
        False
        >>> info_once("doctest: logged once"); info_once("doctest: logged once")
    """
    if message not in _SEEN:
        _SEEN.add(message)
        logger.info(message)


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
