"""The collector's one episode loop, on an :class:`~torchrl_sc.collectors.drivers.EnvDriver`'s
numpy step buffers.

``num_policies * trials`` episodes share the driver's ``B`` slots: each slot runs one episode
at a time, and a finished slot takes the next waiting episode (:class:`EpisodeBook` keeps
that schedule, the returns and the lengths). Per step: one policy call on the observations
of all ``B`` slots, actions clipped to ``[-1, 1]`` and mapped onto the bounds straight into
the env's action buffer, the running slots stepped, returns and lengths added in numpy;
whole ``[B]`` rows are recorded with the mask of the slots that stepped and compacted once
at the end (:func:`run_episodes`). A failed step raises one line naming the env, the
individual and the step (:mod:`torchrl_sc.faults`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from torchrl_sc.collectors.drivers import EnvDriver, env_name
from torchrl_sc.collectors.noise import GaussianNoise, OUNoise
from torchrl_sc.faults import EnvStepError, NonFiniteRewardError, TrainingDivergedError, one_line

__all__ = ["EpisodeBook", "PolicyFn", "run_episodes"]

#: ``(observations [B, obs], owner [B]) -> actions [B, act]``: ``owner[b]`` is the policy
#: index (in the call) of the episode slot ``b`` runs
PolicyFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class EpisodeBook:
    """The episodes of one collector call and which slot runs which.

    Episode ``e`` belongs to policy ``e // trials`` and is reset with ``seeds[e]``.

    Args:
        num_policies, trials: ``num_policies * trials`` episodes.
        seeds: ``[num_policies * trials]`` reset seeds.
        num_slots: the driver's sub-envs ``B``.
        who: policy index -> population index (``None``: one actor), for the errors.

    Attributes:
        returns, lengths: ``[num_policies * trials]`` undiscounted return and steps so far.
        slot_episode: ``[B]`` the episode each slot runs (``-1``: none).
        slot_owner: ``[B]`` the policy of each slot's episode. A finished slot keeps its
            last one (its action is not used): the policy's slot -> individual map then
            changes only when a slot starts an episode of another individual, and the
            population's policy is not rebuilt every time an episode ends.

    Examples:
        >>> book = EpisodeBook(2, 2, np.arange(4), num_slots=3)
        >>> book.assign(np.arange(3)).tolist(), book.slot_owner.tolist()
        ([0, 1, 2], [0, 0, 1])
    """

    def __init__(
        self,
        num_policies: int,
        trials: int,
        seeds: np.ndarray,
        num_slots: int,
        who: Callable[[int], int] | None = None,
    ) -> None:
        total = num_policies * trials
        self.total, self.trials, self.seeds, self.who = total, trials, seeds, who
        self.returns = np.zeros(total, dtype=np.float64)
        self.lengths = np.zeros(total, dtype=np.int64)
        self.owner_of_episode = np.arange(total, dtype=np.int64) // trials
        self.slot_episode = np.full(num_slots, -1, dtype=np.int64)
        self.slot_owner = np.zeros(num_slots, dtype=np.int64)
        self.next_episode = 0

    def assign(self, free: np.ndarray) -> np.ndarray:
        """Give waiting episodes to ``free`` slots (in order); return the slots given one."""
        take = free[: max(0, min(free.size, self.total - self.next_episode))]
        self.slot_episode[take] = np.arange(self.next_episode, self.next_episode + take.size)
        self.slot_owner[take] = self.owner_of_episode[self.slot_episode[take]]
        self.next_episode += take.size
        return take

    def step_error(self, problem: BaseException | str, env: EnvBase, slot: int | None) -> EnvStepError:
        """The one-line error of a failed step: the env, who stepped it, which step."""
        name = env_name(env)
        if isinstance(problem, BaseException):
            inner = problem.__cause__ if isinstance(problem, EnvStepError) and problem.__cause__ else problem
            what = f"raised {type(inner).__name__}: {one_line(inner, 200)}"
        else:
            what = problem
        if slot is None:
            return EnvStepError(f"env {name!r} {what} (in a step of the batched env; sub-env unknown)", env_id=name)
        episode = int(self.slot_episode[slot])
        individual = self.who(episode // self.trials) if self.who is not None else None
        step = int(self.lengths[episode]) + 1
        actor = "the actor" if self.who is None else f"individual {individual}"
        if isinstance(problem, str) and "action" in problem:
            return TrainingDivergedError(f"{actor} {problem} at step {step} of its episode on env {name!r}")
        cls = NonFiniteRewardError if isinstance(problem, str) else EnvStepError
        return cls(
            f"env {name!r} {what} for {actor} at step {step} of its episode (reset seed {int(self.seeds[episode])})",
            env_id=name,
            individual=individual,
            step=step,
            sub_env=slot,
        )


@torch.no_grad()
def run_episodes(
    driver: EnvDriver,
    policy: PolicyFn,
    book: EpisodeBook,
    *,
    store: bool,
    noise: OUNoise | GaussianNoise | None,
    device: torch.device,
) -> TensorDictBase | None:
    """Run every episode of ``book`` on ``driver`` (``book``'s returns and lengths filled
    in); the transitions as one flat TorchRL TensorDict when ``store`` (else ``None``).

    ``policy`` runs on ``device``: each step moves the observations there and the actions
    back; ``noise`` (one process per slot, reset with its slot's episode) is added to the
    actions before they are clipped.
    """
    B = driver.num_envs
    _start(driver, book, book.assign(np.arange(B)), noise, first=True)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in _COLUMNS if k != "done"} | {"stepped": []}
    obs_buf = torch.from_numpy(driver.obs)
    on_cpu = device.type == "cpu"
    slot_episode = book.slot_episode
    while True:
        stepped = slot_episode >= 0
        act = np.flatnonzero(stepped)
        if act.size == 0:
            break
        obs = obs_buf.clone()  # the policy and the stored transitions get their own copy
        owner = book.slot_owner.copy()
        action = policy(obs if on_cpu else obs.to(device), torch.from_numpy(owner))
        if not on_cpu:
            action = action.cpu()
        if noise is not None:
            action = action + noise.sample(torch.from_numpy(stepped)).to(action.dtype)
        taken = _to_env(action, driver)
        _step(driver, act, book)
        ep = slot_episode[act]
        book.returns[ep] += driver.reward[act]
        book.lengths[ep] += 1
        done = driver.terminated[act] | driver.truncated[act]
        if store:
            _record(rows, driver, obs, taken, owner, stepped)
        if done.any():
            finished = act[done]
            slot_episode[finished] = -1
            _start(driver, book, book.assign(finished), noise)
    return _to_transitions(rows) if store else None


def _start(
    driver: EnvDriver, book: EpisodeBook, slots: np.ndarray, noise: OUNoise | GaussianNoise | None, first: bool = False
) -> None:
    """Reset ``slots`` for the episodes just assigned to them (and their noise processes;
    at the ``first`` reset every slot's)."""
    if first:
        driver.reset(slots, book.seeds[book.slot_episode[slots]])
        if noise is not None:
            noise.reset(driver.num_envs)
        return
    if slots.size:
        driver.reset(slots, book.seeds[book.slot_episode[slots]])
        if noise is not None:
            mask = np.zeros(driver.num_envs, dtype=bool)
            mask[slots] = True
            noise.reset(driver.num_envs, torch.from_numpy(mask))


def _to_env(action: torch.Tensor, driver: EnvDriver) -> np.ndarray:
    """The policy's actions clipped to ``[-1, 1]`` (the actions stored), mapped onto the
    env's bounds into the driver's action buffer."""
    if driver.half is None:  # bounds [-1, 1]: the clipped action goes straight to the env
        return np.clip(action.numpy(), -1.0, 1.0, out=driver.action)
    taken = np.clip(action.numpy(), -1.0, 1.0).astype(np.float32, copy=False)
    np.multiply(taken, driver.half, out=driver.action)
    driver.action += driver.center
    return taken


def _step(driver: EnvDriver, act: np.ndarray, book: EpisodeBook) -> None:
    """Step the running slots ``act``; a non-finite action, a failed step or a
    non-finite reward raises :meth:`EpisodeBook.step_error`."""
    action_buf = driver.action
    # a diverged actor, not the env's fault (MuJoCo would go on with NaN); cheap check first
    finite = np.isfinite(action_buf).all(-1) if not np.isfinite(action_buf.sum()) else None
    if finite is not None and not finite[act].all():
        slot = int(act[~finite[act]][0])
        problem = "got a non-finite action (the actor's parameters or its observation hold NaN / inf)"
        raise book.step_error(problem, driver.env, slot)
    try:
        driver.step(act)
    except Exception as err:
        slot = err.sub_env if isinstance(err, EnvStepError) and err.sub_env is not None else None
        if slot is None and act.size == 1:
            slot = int(act[0])
        raise book.step_error(err, driver.env, slot) from err
    reward = driver.reward[act]
    if not np.isfinite(reward.sum()) and not np.isfinite(reward).all():
        slot = int(act[~np.isfinite(reward)][0])
        problem = f"returned a non-finite reward ({float(driver.reward[slot])})"
        raise book.step_error(problem, driver.env, slot)


_COLUMNS = ("observation", "action", "next_observation", "reward", "done", "terminated", "truncated", "individual")


def _record(
    rows: dict[str, list[np.ndarray]],
    driver: EnvDriver,
    obs: torch.Tensor,
    taken: np.ndarray,
    owner: np.ndarray,
    stepped: np.ndarray,
) -> None:
    """Append this step's ``[B]`` rows (with the mask of the slots that stepped)."""
    rows["observation"].append(obs.numpy())  # already this step's own copy
    rows["action"].append(taken.copy() if taken is driver.action else taken)
    for key, value in (
        ("next_observation", driver.obs),
        ("reward", driver.reward),
        ("terminated", driver.terminated),
        ("truncated", driver.truncated),
    ):
        rows[key].append(value.copy())
    rows["individual"].append(owner)
    rows["stepped"].append(stepped)


def _to_transitions(rows: dict[str, list[np.ndarray]]) -> TensorDictBase:
    """The recorded ``[B]`` rows of the slots that stepped, as one flat TorchRL TensorDict."""
    keep = np.concatenate(rows.pop("stepped"))
    cols = {k: torch.from_numpy(np.concatenate(v, 0)[keep]) for k, v in rows.items()}
    for key in ("reward", "terminated", "truncated"):
        cols[key] = cols[key][:, None]
    n = cols["observation"].shape[0]
    nxt = TensorDict(
        {
            "observation": cols["next_observation"],
            "reward": cols["reward"],
            "done": cols["terminated"] | cols["truncated"],
            "terminated": cols["terminated"],
            "truncated": cols["truncated"],
        },
        batch_size=[n],
    )
    return TensorDict(
        {"observation": cols["observation"], "action": cols["action"], "individual": cols["individual"], "next": nxt},
        batch_size=[n],
    )
