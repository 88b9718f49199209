"""What can go wrong mid-run, as exception classes a caller can catch, and the cheap check
that turns a diverged RL update into one of them.

* :class:`EnvStepError`: an environment raised inside a step (or returned a non-finite
  reward: :class:`NonFiniteRewardError`); the message is one line naming the env, the
  individual (or the RL actor) and the step of its episode, chained to the original
  exception.
* :class:`TrainingDivergedError`: an RL loss (DDPG / TD3 critic or actor loss) became NaN or
  infinite; raised by :class:`LossCheckHook` once per generation, before the diverged RL
  actor is synchronised into the population.

Both derive from :class:`TrainingFault`, whose :attr:`~TrainingFault.status` is what the
command line writes into ``summary.json`` (``"failed"`` / ``"diverged"``).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import TrainerHookBase

__all__ = [
    "EnvStepError",
    "LossCheckHook",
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


class LossCheckHook(TrainerHookBase):
    """``post_optim_complete_log``: raise :class:`TrainingDivergedError` when this
    generation's RL losses are not finite.

    TorchRL's ``Trainer.optim_steps`` already keeps the running mean of every loss the
    stepper returns over the generation's updates (``average_losses``); a NaN or ``inf``
    in any update stays in that mean. The hook reads it once per generation, after the
    last update and before the ``post_steps`` hooks (the RL sync), with one
    ``torch.isfinite`` over all losses: a single device-to-host read per generation, none
    per update.

    Examples:
        >>> from tensordict import TensorDict
        >>> hook = LossCheckHook()
        >>> hook(10, TensorDict(loss_value=torch.tensor(0.5), batch_size=[])) is None
        True
        >>> hook(20, TensorDict(loss_value=torch.tensor(float("nan")), batch_size=[]))
        Traceback (most recent call last):
        ...
        torchrl_sc.faults.TrainingDivergedError: RL loss is NaN at update 20: loss_value is not finite in updates 11-20 (the mean over the generation's updates); the RL agent diverged (try a lower actor_lr / critic_lr, or check the env's rewards and observations)
    """

    def __init__(self) -> None:
        self.last_update = 0  # optim count at the previous check
        self.checks = 0

    def __call__(self, optim_steps: int, average_losses: TensorDictBase | None) -> None:
        first, self.last_update = self.last_update + 1, int(optim_steps)
        if average_losses is None:
            return None
        values = [v for v in average_losses.values(True, True) if v.is_floating_point()]
        self.checks += 1
        if not values:
            return None
        if bool(torch.isfinite(torch.stack([v.detach().float().sum() for v in values])).all()):
            return None
        bad = [
            k
            for k, v in average_losses.items(True, True)
            if v.is_floating_point() and not bool(torch.isfinite(v).all())
        ]
        kind = "NaN" if any(bool(torch.isnan(average_losses.get(k)).any()) for k in bad) else "infinite"
        bad = [".".join(k) if isinstance(k, tuple) else k for k in bad]
        names = ", ".join(bad)
        raise TrainingDivergedError(
            f"RL loss is {kind} at update {optim_steps}: {names} {'is' if len(bad) == 1 else 'are'} not finite in "
            f"updates {first}-{optim_steps} (the mean over the generation's updates); the RL agent diverged "
            "(try a lower actor_lr / critic_lr, or check the env's rewards and observations)",
            update=int(optim_steps),
            losses=bad,
        )

    def register(self, trainer: Any, name: str = "loss_check") -> None:
        trainer.register_op("post_optim_complete_log", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"last_update": self.last_update, "checks": self.checks}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.last_update = int(state_dict["last_update"])
        self.checks = int(state_dict["checks"])
