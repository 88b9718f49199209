"""How :class:`~torchrl_sc.collectors.PopulationCollector` reaches a batched env.

The collector's one episode loop reads and writes numpy step buffers (observations,
actions, rewards, termination flags, ``[B]`` rows) and asks an :class:`EnvDriver` to step
or reset some of its ``B`` sub-envs, each reset with its own seed. Two drivers:

* :class:`BatchedGymEnv` (the fast default): the buffers *are* the env's own step buffers
  and a step is :meth:`~torchrl_sc.envs.BatchedGymEnv.step_indices`: no TensorDict per step.
* any other batched TorchRL env (``SerialEnv`` / ``ParallelEnv`` of single envs,
  ``GymEnv(id, num_envs=n)``, a ``TransformedEnv`` of either or of a ``BatchedGymEnv``):
  TorchRL's ``env.step`` with a ``"_step"`` mask and ``env.reset`` with a ``"_reset"``
  mask. Seeds go the way the base env takes them: ``list_of_kwargs=[{"seed": s}, ...]``
  for ``SerialEnv`` / ``ParallelEnv`` / ``BatchedGymEnv``, ``seed=[...]`` with gymnasium's
  ``options={"reset_mask": ...}`` for a gymnasium vector env. Observations are cast to
  float32 (MuJoCo's are float64).

Either way an episode is ``gymnasium.make(id).reset(seed=s)`` followed by the actions
taken, so its seed reproduces it with plain gymnasium (tested per backend).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded
from torchrl.envs import EnvBase, TransformedEnv, VecGymEnvTransform
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.libs.gym import GymWrapper

from torchrl_sc.envs.batched import BatchedGymEnv

__all__ = ["EnvDriver", "env_driver", "env_name"]

NEEDS = (
    "PopulationCollector needs a batched TorchRL env (batch size [num_envs]) with a flat float "
    "'observation', one bounded continuous 'action' and per-sub-env seeded resets: BatchedGymEnv, "
    "SerialEnv / ParallelEnv of single envs, GymEnv(id, num_envs=n), or a TransformedEnv of one"
)


def _reject(problem: str) -> ValueError:
    return ValueError(f"env: {problem}; {NEEDS}")


class EnvDriver:
    """Step / reset access to the ``B`` sub-envs of a batched env through numpy buffers.

    Attributes:
        env: the TorchRL env driven.
        obs: ``[B, obs_dim]`` float32, each sub-env's current observation.
        action: ``[B, action_dim]`` float32, what the next :meth:`step` sends (env units).
        reward: ``[B]`` float32; ``terminated`` / ``truncated``: ``[B]`` bool; the last
            step's results (valid for the sub-envs that stepped).
        center, half: the action bounds as ``center + half * a`` for ``a`` in ``[-1, 1]``
            (``[action_dim]`` float32), or ``None`` when the bounds are ``[-1, 1]``.
    """

    env: EnvBase
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    center: np.ndarray | None
    half: np.ndarray | None

    @property
    def num_envs(self) -> int:
        """Number of sub-envs ``B``."""
        return self.obs.shape[0]

    def reset(self, slots: np.ndarray, seeds: np.ndarray) -> None:
        """Reset the sub-envs ``slots`` with ``reset(seed=seeds[j])``; their first
        observations land in :attr:`obs`."""
        raise NotImplementedError

    def step(self, slots: np.ndarray) -> None:
        """Step the sub-envs ``slots`` with their rows of :attr:`action`."""
        raise NotImplementedError

    def _set_bounds(self, spec: Bounded) -> None:
        low = spec.space.low.reshape(-1, spec.shape[-1])[0].cpu().numpy().astype(np.float32)
        high = spec.space.high.reshape(-1, spec.shape[-1])[0].cpu().numpy().astype(np.float32)
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (high > low).all()):
            raise _reject(f"the action bounds must be finite with high > low, got low={low}, high={high}")
        if (low == -1).all() and (high == 1).all():
            self.center = self.half = None  # the actor's own range: actions pass unchanged
        else:
            self.center, self.half = (high + low) / 2, (high - low) / 2


class _ArrayDriver(EnvDriver):
    """A bare :class:`BatchedGymEnv`: its own numpy step buffers, no TensorDicts."""

    def __init__(self, env: BatchedGymEnv) -> None:
        self.env = env
        buf = env.buffers
        self.obs, self.action, self.reward = buf.obs, buf.action, buf.reward
        self.terminated, self.truncated = buf.terminated, buf.truncated
        self._set_bounds(env.action_spec)

    def reset(self, slots: np.ndarray, seeds: np.ndarray) -> None:
        self.env.reset_indices(slots, seeds)

    def step(self, slots: np.ndarray) -> None:
        self.env.step_indices(slots)


def _base_env(env: EnvBase) -> EnvBase:
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env


def _transforms(env: EnvBase) -> Iterator:
    while isinstance(env, TransformedEnv):
        t = env.transform
        yield from (t if hasattr(t, "__iter__") else [t])
        env = env.base_env


class _TorchRLDriver(EnvDriver):
    """Any other batched TorchRL env, through ``env.step`` / ``env.reset``."""

    def __init__(self, env: EnvBase) -> None:
        self.env = env
        B = env.batch_size[0]
        obs_spec = env.observation_spec.get("observation", None)
        flat = obs_spec is not None and len(obs_spec.shape) == 2 and obs_spec.shape[0] == B
        if not flat or not obs_spec.dtype.is_floating_point:
            raise _reject(f"its observation spec has no flat float 'observation' of shape [{B}, obs_dim]")
        if env.action_keys != ["action"] or env.reward_keys != ["reward"] or "done" not in env.done_keys:
            raise _reject(f"its keys are action {env.action_keys}, reward {env.reward_keys}, done {env.done_keys}")
        spec = env.action_spec
        if not isinstance(spec, Bounded) or spec.domain != "continuous" or len(spec.shape) != 2:
            kind = f"{type(spec).__name__} of shape {list(spec.shape)}"
            raise _reject(f"its action spec is a {kind}, not a bounded continuous [{B}, action_dim] one")
        self._set_bounds(spec)
        base = _base_env(env)
        # VecGymEnvTransform (TorchRL's wrapper of a gymnasium vector env that resets its own
        # sub-envs) zeroes a finished sub-env's last observation and overwrites a seeded
        # partial reset with it; with its native_autoreset switch on it passes both through.
        self._vec_transforms = [t for t in _transforms(env) if isinstance(t, VecGymEnvTransform)]
        self._vector = self._reset_idle = False
        if isinstance(base, (BatchedGymEnv, BatchedEnvBase)):
            pass
        elif isinstance(base, GymWrapper) and base.batch_size == env.batch_size:
            mode = getattr(getattr(base, "_env", None), "autoreset_mode", None)
            if mode is None or mode.name not in ("NEXT_STEP", "DISABLED"):
                raise _reject(f"its gymnasium vector env has autoreset_mode={mode}, not NEXT_STEP or DISABLED")
            self._vector = True
            # without auto-reset a finished sub-env must be reset before the vector env
            # steps it again, also when no episode is waiting for it
            self._reset_idle = mode.name == "DISABLED"
        else:
            raise _reject(f"cannot seed the sub-envs of a {type(base).__name__} one by one")
        self._action_dtype, self._action_device = spec.dtype, spec.device or torch.device("cpu")
        # idle sub-envs of a vector env are stepped too: give them the middle of the bounds
        self._rest = np.zeros(spec.shape[-1], np.float32) if self.center is None else self.center
        self.obs = np.zeros((B, obs_spec.shape[-1]), np.float32)
        self.action = np.zeros((B, spec.shape[-1]), np.float32)
        self.reward = np.zeros(B, np.float32)
        self.terminated = np.zeros(B, np.bool_)
        self.truncated = np.zeros(B, np.bool_)
        self._td: TensorDictBase | None = None  # the root TensorDict of the next step
        self._finished = np.zeros(B, np.bool_)  # sub-envs done and not reset since

    @contextmanager
    def _native_autoreset(self) -> Iterator[None]:
        old = [t.native_autoreset for t in self._vec_transforms]
        for t in self._vec_transforms:
            t.native_autoreset = True
        try:
            yield
        finally:
            for t, value in zip(self._vec_transforms, old):
                t.native_autoreset = value

    def reset(self, slots: np.ndarray, seeds: np.ndarray) -> None:
        B = self.num_envs
        mask = np.zeros(B, dtype=bool)
        mask[slots] = True
        per_env: list[int | None] = [None] * B
        for s, seed in zip(slots.tolist(), seeds.tolist()):
            per_env[s] = int(seed)
        if self._vector:
            kwargs: dict = {"seed": per_env}
            if self._td is not None:
                kwargs["options"] = {"reset_mask": mask}
        else:
            kwargs = {"list_of_kwargs": [{} if s is None else {"seed": s} for s in per_env]}
        with self._native_autoreset():
            if self._td is None:  # the first reset is a full one (idle sub-envs unseeded)
                td = self.env.reset(**kwargs)
            else:
                td = self._td.clone(False)
                td.set("_reset", torch.from_numpy(mask).view(B, 1))
                td = self.env.reset(td, **kwargs)
        self._td = td
        self._finished[slots] = False
        self.obs[slots] = td.get("observation")[torch.from_numpy(slots)].cpu().numpy()

    def step(self, slots: np.ndarray) -> None:
        B = self.num_envs
        mask = np.zeros(B, dtype=bool)
        mask[slots] = True
        if self._reset_idle and (self._finished & ~mask).any():
            idle = np.flatnonzero(self._finished & ~mask)
            self.reset(idle, np.zeros(idle.size, np.int64))  # their results are never read
        action = self.action.copy()
        action[~mask] = self._rest
        td = self._td
        td.set("action", torch.from_numpy(action).to(self._action_device, self._action_dtype))
        td.set("_step", torch.from_numpy(mask))
        with self._native_autoreset():
            nxt = self.env.step(td).get("next")
        done = nxt.get("done").reshape(B).cpu().numpy()
        terminated = nxt.get("terminated", None)
        terminated = done if terminated is None else terminated.reshape(B).cpu().numpy()
        truncated = nxt.get("truncated", None)
        truncated = done & ~terminated if truncated is None else truncated.reshape(B).cpu().numpy()
        self.obs[slots] = nxt.get("observation").cpu().numpy()[slots]
        self.reward[slots] = nxt.get("reward").reshape(B).cpu().numpy()[slots]
        self.terminated[slots] = terminated[slots]
        self.truncated[slots] = truncated[slots]
        self._finished[slots] = done[slots]
        self._td = nxt.exclude("reward")


def env_name(env: EnvBase) -> str:
    """The gymnasium id behind a (transformed, batched) TorchRL env, for error messages;
    its type name where none is known.

    Examples:
        >>> env_name(BatchedGymEnv("Hopper-v5", 1))
        'Hopper-v5'
    """
    base = _base_env(env)
    for attr in ("env_id", "env_name"):
        value = getattr(base, attr, None)
        if isinstance(value, str) and value:
            return value
    return type(base).__name__


def env_driver(env: EnvBase) -> EnvDriver:
    """The :class:`EnvDriver` of ``env``, or one ``ValueError`` saying what is needed.

    Examples:
        >>> driver = env_driver(BatchedGymEnv("Hopper-v5", 2))
        >>> driver.reset(np.arange(2), np.array([0, 1]))
        >>> driver.obs.shape, driver.half is None     # Hopper's actions are in [-1, 1]
        ((2, 11), True)
        >>> env_driver(BatchedGymEnv("Pendulum-v1", 1)).half
        array([2.], dtype=float32)
    """
    if not isinstance(env, EnvBase):
        raise TypeError(f"env: got a {type(env).__name__}, not a TorchRL EnvBase; {NEEDS}")
    if len(env.batch_size) != 1:
        hint = "wrap a single env in SerialEnv / ParallelEnv or use GymEnv(id, num_envs=n)"
        raise _reject(f"its batch size is {list(env.batch_size)}; {hint}")
    if type(env) is BatchedGymEnv:
        return _ArrayDriver(env)
    return _TorchRLDriver(env)
