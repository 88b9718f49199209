"""The one rule of every checked value: its name, accepted range and one-line message.

:meth:`~torchrl_sc.configs.train.TrainConfig.validate` and the public constructors (the
GAs, sep-CEM, the controls, the surrogate, the agents, the hooks) check a value with the
same :class:`Rule` of :data:`RULES`, so a bad value gives the same one line
(``NAME: must be ACCEPTED, got VALUE``, a :class:`ConfigError`) whether it comes from the
CLI or from code that composes the parts by hand, and no range is written twice. Rules
whose range depends on another value (``cem.parents`` on the population size ...) are the
``check_*`` functions below. The config walks once: the parts the library builds from a
validated config are built inside :func:`validated_by_config`, where the constructors'
checks pass their values through. This module imports nothing from the library but
:mod:`torchrl_sc.backends` (which imports nothing), so every layer may use it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any, TypeVar

from torchrl_sc.backends import BACKENDS

__all__ = [
    "CANDIDATES",
    "CRITIC_ARCHS",
    "RULES",
    "ConfigError",
    "Rule",
    "check",
    "check_buffer_size",
    "check_candidate_count",
    "check_candidates",
    "check_critic",
    "check_grad_actors",
    "check_k_within_buffer",
    "check_min_real_buffer_within_buffer",
    "check_parents",
    "parse_int",
    "split_command",
    "validated_by_config",
]

_BY_CONFIG: ContextVar[bool] = ContextVar("torchrl_sc_validated_by_config", default=False)
_F = TypeVar("_F", bound=Callable[..., Any])


@contextmanager
def validated_by_config() -> Iterator[None]:
    """Build parts from values that :meth:`~torchrl_sc.configs.train.TrainConfig.validate`
    has checked: inside, :func:`check` and the ``check_*`` relations return their value
    unchecked, so the config walks once and the constructors on the library's own path do
    not check it again. Outside (a part a user builds by hand) every constructor checks.

    Examples:
        >>> with validated_by_config():
        ...     check("pop_size", 1)  # trusted: the config checked it
        1
        >>> check("pop_size", 1)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: pop_size: must be an integer >= 2, got 1
    """
    token = _BY_CONFIG.set(True)
    try:
        yield
    finally:
        _BY_CONFIG.reset(token)


def _relation(fn: _F) -> _F:
    """A ``check_*`` relation: its first argument back, unchecked inside :func:`validated_by_config`."""

    @functools.wraps(fn)
    def checked(value: Any, *args: Any, **kwargs: Any) -> Any:
        return value if _BY_CONFIG.get() else fn(value, *args, **kwargs)

    return checked  # type: ignore[return-value]


class ConfigError(ValueError):
    """A configuration value is invalid (the message is one line naming the option and
    the accepted range).

    Examples:
        >>> try:
        ...     __import__("torchrl_sc").TrainConfig(frames=0).validate()
        ... except ConfigError as err:
        ...     print(err)
        frames: must be an integer > 0, got 0
    """


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class Rule:
    """What one value accepts.

    Args:
        name: the option's name as the config spells it (``"pop_size"``, ``"sc.k"``).
        accepted: the accepted range in words (``"an integer >= 2"``).
        test: ``value -> bool``, true when ``value`` is accepted.

    Examples:
        >>> RULES["sc.k"].check(64)
        64
        >>> RULES["sc.k"].check(0)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: sc.k: must be an integer >= 1, got 0
    """

    name: str
    accepted: str
    test: Callable[[Any], bool]

    def message(self, value: Any) -> str:
        """The one-line error for ``value``."""
        return f"{self.name}: must be {self.accepted}, got {value!r}"

    def check(self, value: Any) -> Any:
        """``value`` if accepted, else raise :class:`ConfigError` with :meth:`message`."""
        if not self.test(value):
            raise ConfigError(self.message(value))
        return value


def _int(name: str, low: int, *, strict: bool = False) -> Rule:
    """An integer ``>= low`` (``> low`` when ``strict``)."""
    if strict:
        return Rule(name, f"an integer > {low}", lambda v: _is_int(v) and v > low)
    return Rule(name, f"an integer >= {low}", lambda v: _is_int(v) and v >= low)


def _num(name: str, low: float, high: float | None = None, *, closed: str = "") -> Rule:
    """A finite number: ``> low`` (``>= low`` with ``"["`` in ``closed``), and, with ``high``,
    ``< high`` (``<= high`` with ``"]"`` in ``closed``)."""
    lo_ok = (lambda v: v >= low) if "[" in closed else (lambda v: v > low)
    if high is None:
        return Rule(name, f"a number {'>=' if '[' in closed else '>'} {low:g}", lambda v: _is_num(v) and lo_ok(v))
    hi_ok = (lambda v: v <= high) if "]" in closed else (lambda v: v < high)
    span = f"{'[' if '[' in closed else '('}{low:g}, {high:g}{']' if ']' in closed else ')'}"
    return Rule(name, f"a number in {span}", lambda v: _is_num(v) and lo_ok(v) and hi_ok(v))


def _flag(name: str) -> Rule:
    return Rule(name, "true or false", lambda v: isinstance(v, bool))


def _choice(name: str, options: tuple[Any, ...], accepted: str) -> Rule:
    return Rule(name, accepted, lambda v: v in options)


#: The critic architectures (:func:`~torchrl_sc.agents.ddpg.make_critic`'s ``arch``).
CRITIC_ARCHS: tuple[str, ...] = ("authors", "text")
#: Where IC's candidates come from, per family (the constructor accepts any of them).
CANDIDATES: dict[str, tuple[str, ...]] = {"erl": ("rl", "best"), "pderl": ("rl", "best"), "cem": ("rl", "distribution")}

_RULES = [
    _int("frames", 0, strict=True),
    _int("seed", 0),
    _int("pop_size", 2),
    _num("elite_fraction", 0, 1),
    _int("trials", 1),
    _int("sync_period", 1),
    _num("mutation_prob", 0, 1, closed="[]"),
    _flag("layer_norm"),
    _choice("critic", CRITIC_ARCHS, "authors or text"),
    _int("batch_size", 1),
    _num("actor_lr", 0),
    _num("critic_lr", 0),
    _num("gamma", 0, 1, closed="]"),
    _num("tau", 0, 1, closed="]"),
    _num("updates_per_frame", 0, closed="["),
    _int("learning_starts", 0),
    _int("test_episodes", 1),
    _int("eval_every", 1),
    _choice("logger", ("csv", "tensorboard", "wandb", "none"), "one of csv, tensorboard, wandb, none"),
    Rule("log_dir", "a non-empty path", lambda v: isinstance(v, str) and bool(v)),
    _flag("progress_bar"),
    _int("threads", 1),
    _flag("compile"),
    _choice("backend", BACKENDS, " or ".join(BACKENDS)),
    _flag("native_kernels"),
    Rule("env", "a gymnasium id", lambda v: isinstance(v, str) and bool(v)),
    _num("sc.x", 0, 1, closed="["),
    _num("sc.alpha", 0),
    _num("sc.sigma", 0),
    _int("sc.k", 1),
    _flag("sc.elite_protection"),
    _int("sc.min_real_buffer", 0),
    _choice("sc.perturb", ("linear", "all"), "linear or all"),
    _flag("sc.track_accuracy"),
    _int("pderl.memory", 2),
    _int("pderl.distill_epochs", 1),
    _int("pderl.distill_batch", 1),
    _num("pderl.distill_lr", 0),
    _int("pderl.mutation_batch", 1),
    _num("pderl.mutation_mag", 0),
    _choice("pderl.pairing", ("actor", "reference"), "actor or reference"),
    _num("cem.sigma_init", 0),
    _num("cem.damp", 0),
    _num("cem.damp_limit", 0),
    _flag("cem.elitism"),
    _num("td3.policy_noise", 0, closed="["),
    _num("td3.noise_clip", 0, closed="["),
    _int("td3.policy_delay", 1),
    _num("td3.explore_sigma", 0, closed="["),
    # constructor-only values (not config options)
    _int("tournament_size", 1),
    _num("crossover_prob", 0, 1, closed="[]"),
]
#: Every rule without a dependency on another value, by the config's name of the value.
RULES: dict[str, Rule] = {rule.name: rule for rule in _RULES}


def check(name: str, value: Any) -> Any:
    """``RULES[name].check(value)``: ``value``, or a :class:`ConfigError`.

    Examples:
        >>> check("pop_size", 1)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: pop_size: must be an integer >= 2, got 1
    """
    return value if _BY_CONFIG.get() else RULES[name].check(value)


def _fail(name: str, accepted: str, value: Any) -> ConfigError:
    return ConfigError(f"{name}: must be {accepted}, got {value!r}")


@_relation
def check_buffer_size(buffer_size: Any, batch_size: int) -> Any:
    """``buffer_size`` holds at least one batch.

    Examples:
        >>> check_buffer_size(1000, 128)
        1000
    """
    if not (_is_int(buffer_size) and buffer_size >= batch_size):
        raise _fail("buffer_size", f"an integer >= batch_size ({batch_size})", buffer_size)
    return buffer_size


@_relation
def check_k_within_buffer(k: Any, buffer_size: int) -> Any:
    """The evaluation memory (the newest ``k`` states of the buffer) fits in the buffer.

    Examples:
        >>> check_k_within_buffer(50_000, 1_000_000)
        50000
    """
    if not (_is_int(k) and k <= buffer_size):
        raise _fail("sc.k", f"an integer <= buffer_size ({buffer_size})", k)
    return k


@_relation
def check_min_real_buffer_within_buffer(min_real_buffer: Any, buffer_size: int) -> Any:
    """SC warms up once the buffer holds *more* than ``min_real_buffer`` transitions, and it
    never holds more than ``buffer_size``: a threshold at or above the capacity would keep
    every generation real without a word.

    Examples:
        >>> check_min_real_buffer_within_buffer(1000, 1_000_000)
        1000
        >>> check_min_real_buffer_within_buffer(60_000, 60_000)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: sc.min_real_buffer: must be an integer < buffer_size (60000), got 60000
    """
    if not (_is_int(min_real_buffer) and min_real_buffer < buffer_size):
        raise _fail("sc.min_real_buffer", f"an integer < buffer_size ({buffer_size})", min_real_buffer)
    return min_real_buffer


@_relation
def check_candidate_count(alpha: Any, pop_size: int) -> Any:
    """IC makes ``int(alpha * pop_size)`` candidates: at least one (``alpha`` itself is
    ``check("sc.alpha", alpha)``'s).

    Examples:
        >>> check_candidate_count(0.05, 10)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: sc.alpha: must be a number with int(alpha * pop_size) >= 1 (pop_size=10), got 0.05
    """
    if int(alpha * pop_size) < 1:
        raise _fail("sc.alpha", f"a number with int(alpha * pop_size) >= 1 (pop_size={pop_size})", alpha)
    return alpha


@_relation
def check_candidates(candidates: Any, family: str | None = None) -> Any:
    """Where IC's candidates come from: ``family``'s choices (:data:`CANDIDATES`), or any
    family's when ``family`` is ``None`` (a control built by hand).

    Examples:
        >>> check_candidates("distribution")
        'distribution'
    """
    if family is None:
        if candidates not in ("rl", "best", "distribution"):
            raise _fail("sc.candidates", "rl, best or distribution", candidates)
        return candidates
    if candidates not in CANDIDATES[family]:
        raise _fail(
            "sc.candidates", " or ".join(CANDIDATES[family]) + (" (CEM-RL)" if family == "cem" else ""), candidates
        )
    return candidates


@_relation
def check_critic(critic: Any, family: str | None = None) -> Any:
    """A critic architecture of :data:`CRITIC_ARCHS`; the CEM-RL family takes ``"text"``
    only (TD3's twin critics).

    Examples:
        >>> check_critic("authors")
        'authors'
    """
    if family == "cem":
        if critic != "text":
            raise _fail("critic", "text for the CEM-RL family (TD3's twin critics)", critic)
        return critic
    return check("critic", critic)


@_relation
def check_parents(parents: Any, pop_size: int) -> Any:
    """sep-CEM's parents: between 1 and the population size.

    Examples:
        >>> check_parents(5, 10)
        5
    """
    if not (_is_int(parents) and 1 <= parents <= pop_size):
        raise _fail("cem.parents", f"an integer in [1, pop_size={pop_size}]", parents)
    return parents


@_relation
def check_grad_actors(grad_actors: Any, pop_size: int) -> Any:
    """CEM-RL's gradient actors: at least one individual is left without gradients.

    Examples:
        >>> check_grad_actors(10, 10)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: cem.grad_actors: must be an integer in [0, pop_size=10), got 10
    """
    if not (_is_int(grad_actors) and 0 <= grad_actors < pop_size):
        raise _fail("cem.grad_actors", f"an integer in [0, pop_size={pop_size})", grad_actors)
    return grad_actors


def parse_int(key: str, text: str, low: int, error: type[ValueError] = ConfigError) -> int:
    """A command line's ``key=text`` as an integer ``>= low``, or one line naming ``key``
    (raised as ``error``: each command's own error type).

    Examples:
        >>> parse_int("episodes", "10", 1)
        10
        >>> parse_int("episodes", "0", 1)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: episodes: must be an integer >= 1, got 0
    """
    try:
        value = int(text)
    except ValueError:
        raise error(f"{key}: must be an integer >= {low}, got {text!r}") from None
    if value < low:
        raise error(f"{key}: must be an integer >= {low}, got {value}")
    return value


def split_command(
    args: list[str], first: str, usage: str, options: Any, error: type[ValueError] = ConfigError
) -> tuple[str, list[tuple[str, str]]]:
    """A command line ``FOLDER key=value ...`` as ``(FOLDER, [(key, text), ...])``; a
    missing folder, a word without ``=`` or a key not in ``options`` is one line (raised
    as ``error``). ``first``: the folder's name in messages; ``usage``: the command's usage.

    Examples:
        >>> split_command(["runs/x", "episodes=3"], "run_dir", "eval RUN_DIR", ["episodes"])
        ('runs/x', [('episodes', '3')])
    """
    if not args or "=" in args[0]:
        raise error(f"{first}: give the {first.replace('_dir', '')} folder first: torchrl-sc {usage} [key=value ...]")
    pairs = []
    for arg in args[1:]:
        key, sep, text = arg.partition("=")
        if not sep:
            raise error(f"expected key=value, got {arg!r} (options: {', '.join(options)})")
        if key not in options:
            raise error(f"unknown option {key!r} (options: {', '.join(options)})")
        pairs.append((key, text))
    return args[0], pairs
