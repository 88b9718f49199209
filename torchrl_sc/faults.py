"""What can go wrong mid-run, as exception classes a caller can catch, and the cheap check
that turns a diverged RL update into one of them.

* :class:`EnvStepError`: an environment raised inside a step (or returned a non-finite
  reward: :class:`NonFiniteRewardError`); the message is one line naming the env, the
  individual (or the RL actor) and the step of its episode, chained to the original
  exception.
* :class:`TrainingDivergedError`: an RL loss (DDPG / TD3 critic or actor loss) became NaN or
  infinite; raised by :class:`~torchrl_sc.trainers.hooks.LossCheckHook` once per generation,
  before the diverged RL actor is synchronised into the population.

Both derive from :class:`TrainingFault`, whose :attr:`~TrainingFault.status` is what the
command line writes into ``summary.json`` (``"failed"`` / ``"diverged"``).
"""

from __future__ import annotations

__all__ = [
    "EnvStepError",
    "NonFiniteRewardError",
    "TrainingDivergedError",
    "TrainingFault",
    "one_line",
]


def one_line(text: object, limit: int = 300) -> str:
    """``text`` as one line: its first non-empty line, cut at ``limit`` characters.

    Examples:
        >>> one_line("first\\nsecond")
        'first'
    """
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    line = lines[0] if lines else ""
    return line if len(line) <= limit else line[: limit - 3] + "..."


class TrainingFault(RuntimeError):
    """A fault that stops a run; :attr:`status` is the run's ``summary.json`` status.

    Examples:
        >>> issubclass(EnvStepError, TrainingFault), TrainingDivergedError.status
        (True, 'diverged')
    """

    status = "failed"


class EnvStepError(TrainingFault):
    """An environment failed inside a step: one line naming the env, who stepped it and at
    which step of its episode; chained (``__cause__``) to the original exception.

    Args:
        message: the one-line message.

    Keyword Args:
        env_id: the env's gymnasium id (or its type name).
        individual: the population index in the evaluation (``None``: the RL actor, or
            unknown).
        step: 1-based step of that episode.
        sub_env: index of the sub-env that failed, where known.

    Examples:
        >>> err = EnvStepError("env 'X': boom", env_id="X", individual=3, step=7)
        >>> err.env_id, err.individual, err.step, err.status
        ('X', 3, 7, 'failed')
    """

    def __init__(
        self,
        message: str,
        *,
        env_id: str | None = None,
        individual: int | None = None,
        step: int | None = None,
        sub_env: int | None = None,
    ) -> None:
        super().__init__(one_line(message, limit=400))
        self.env_id = env_id
        self.individual = individual
        self.step = step
        self.sub_env = sub_env


class NonFiniteRewardError(EnvStepError):
    """An environment returned a NaN or infinite reward (see :class:`EnvStepError`).

    Examples:
        >>> issubclass(NonFiniteRewardError, EnvStepError)
        True
    """


class TrainingDivergedError(TrainingFault):
    """An RL loss became NaN or infinite (``RL loss is NaN at update N: ...``).

    Args:
        message: the one-line message.

    Keyword Args:
        update: the update count at which it was detected (the generation's last).
        losses: the names of the non-finite losses.

    Examples:
        >>> err = TrainingDivergedError("RL loss is NaN at update 5: loss_value", update=5, losses=["loss_value"])
        >>> err.update, err.status
        (5, 'diverged')
    """

    status = "diverged"

    def __init__(self, message: str, *, update: int | None = None, losses: list[str] | None = None) -> None:
        super().__init__(one_line(message, limit=400))
        self.update = update
        self.losses = list(losses or [])
