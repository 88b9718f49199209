"""A TorchRL environment that steps a batch of gymnasium environments in one process.

Population evaluation runs ``n * trials`` independent episodes of very different lengths
(a falling Hopper ends after 20 steps, a good one after 1,000). TorchRL's ``SerialEnv`` /
``ParallelEnv`` of ``GymEnv`` pay TorchRL's per-env overhead on every step (on this
project's 2-core reference machine: raw gymnasium Hopper ~9k steps/s, ``GymEnv`` ~2.6k,
``ParallelEnv(2)`` ~1.3k). :class:`BatchedGymEnv` is an :class:`~torchrl.envs.EnvBase`
with batch size ``[B]`` that builds *one* TensorDict per step for all ``B`` sub-envs,
steps only the sub-envs named by the ``"_step"`` mask (the partial-step convention of
TorchRL's batched envs), and resets sub-envs individually with an explicit per-episode
seed, so an episode can be reproduced exactly with plain gymnasium.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["BatchedGymEnv", "make_gym_env", "check_env_id"]

SEED_KEY = "episode_seed"


def make_gym_env(env_id: str, **kwargs) -> gym.Env:
    """``gymnasium.make(env_id)``, the factory used by every env this library builds."""
    return gym.make(env_id, **kwargs)


def check_env_id(env_id: str) -> tuple[int, int]:
    """Validate that ``env_id`` is a registered gymnasium env with a continuous (Box)
    action space and a flat Box observation; return ``(obs_dim, action_dim)``.

    Raises:
        ValueError: one line naming ``env`` and what is accepted.
    """
    if env_id not in gym.registry:
        raise ValueError(
            f"env: unknown gymnasium id {env_id!r}; expected a registered id such as "
            "Hopper-v5, HalfCheetah-v5, Ant-v5, Walker2d-v5, Swimmer-v5, Reacher-v5"
        )
    env = gym.make(env_id)
    try:
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(
                f"env: {env_id!r} has a {type(env.action_space).__name__} action space; "
                "only continuous (Box) action spaces are supported"
            )
        if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
            raise ValueError(
                f"env: {env_id!r} must have a flat Box observation space, got {env.observation_space}"
            )
        return int(env.observation_space.shape[0]), int(env.action_space.shape[0])
    finally:
        env.close()


class BatchedGymEnv(EnvBase):
    """``num_envs`` gymnasium environments behind one TorchRL env of batch size ``[num_envs]``.

    Args:
        env_id: gymnasium id (e.g. ``"Hopper-v5"``).
        num_envs: number of sub-environments ``B``.

    Keyword Args:
        env_fn: factory ``env_id -> gymnasium.Env`` (default :func:`make_gym_env`).
        device: device of the produced tensors (default CPU).

    Partial steps: if the input TensorDict holds a boolean ``"_step"`` entry of shape
    ``[B]``, only those sub-envs are stepped; the others return their last observation,
    zero reward and ``done=True``. Partial resets: the usual ``"_reset"`` mask
    (``[B, 1]``). Seeds: an ``"episode_seed"`` int64 entry ``[B]`` in the reset input
    seeds each reset sub-env's ``reset(seed=...)``; without it sub-envs are reset unseeded
    (after :meth:`set_seed`, from a seeded stream).

    Examples:
        >>> env = BatchedGymEnv("Hopper-v5", 3)
        >>> td = env.reset()
        >>> td["observation"].shape
        torch.Size([3, 11])
        >>> td["action"] = env.action_spec.rand()
        >>> env.step(td)["next", "reward"].shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        *,
        env_fn: Callable[[str], gym.Env] = make_gym_env,
        device: torch.device | str | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(device=device or "cpu", batch_size=torch.Size([num_envs]))
        self.env_id = env_id
        self.envs = [env_fn(env_id) for _ in range(num_envs)]
        space = self.envs[0].action_space
        obs_space = self.envs[0].observation_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"env: {env_id!r} must have a Box action space, got {space}")
        self.obs_dim = int(obs_space.shape[0])
        self.action_dim = int(space.shape[0])
        B = num_envs
        self.observation_spec = Composite(
            observation=Unbounded((B, self.obs_dim), dtype=torch.float32, device=self.device),
            shape=(B,),
        )
        low = torch.as_tensor(space.low, dtype=torch.float32).expand(B, -1)
        high = torch.as_tensor(space.high, dtype=torch.float32).expand(B, -1)
        self.action_spec = Bounded(low=low, high=high, shape=(B, self.action_dim), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded((B, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, (B, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, (B, 1), dtype=torch.bool, device=self.device),
            shape=(B,),
        )
        self._obs = np.zeros((B, self.obs_dim), dtype=np.float32)
        self._rng = np.random.default_rng()

    @property
    def num_envs(self) -> int:
        return self.batch_size[0]

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        for i, env in enumerate(self.envs):
            env.action_space.seed(None if seed is None else seed + i)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.num_envs
        mask = None
        seeds: Sequence[int] | None = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset").reshape(B)
            if SEED_KEY in tensordict.keys():
                seeds = tensordict.get(SEED_KEY).reshape(B).tolist()
        todo = range(B) if mask is None else mask.nonzero().flatten().tolist()
        for i in todo:
            seed = int(seeds[i]) if seeds is not None else int(self._rng.integers(2**31 - 1))
            obs, _ = self.envs[i].reset(seed=seed)
            self._obs[i] = obs
        false = torch.zeros((B, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=torch.from_numpy(self._obs.copy()).to(self.device),
            done=false,
            terminated=false.clone(),
            truncated=false.clone(),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.num_envs
        actions = tensordict.get("action").detach().cpu().numpy()
        step_mask = tensordict.get("_step", None)
        active = range(B) if step_mask is None else step_mask.reshape(B).nonzero().flatten().tolist()
        reward = np.zeros((B, 1), dtype=np.float32)
        terminated = np.ones((B, 1), dtype=bool) if step_mask is not None else np.zeros((B, 1), dtype=bool)
        truncated = np.zeros((B, 1), dtype=bool)
        for i in active:
            obs, r, term, trunc, _ = self.envs[i].step(actions[i])
            self._obs[i] = obs
            reward[i, 0] = r
            terminated[i, 0] = term
            truncated[i, 0] = trunc
        if step_mask is not None:
            # sub-envs that were not stepped report done (terminated) and no reward
            inactive = ~step_mask.reshape(B).cpu().numpy()
            truncated[inactive] = False
        done = terminated | truncated
        return TensorDict(
            observation=torch.from_numpy(self._obs.copy()).to(self.device),
            reward=torch.from_numpy(reward).to(self.device),
            done=torch.from_numpy(done).to(self.device),
            terminated=torch.from_numpy(terminated).to(self.device),
            truncated=torch.from_numpy(truncated).to(self.device),
            batch_size=self.batch_size,
            device=self.device,
        )

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in getattr(self, "envs", []):
            env.close()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:
            super().close()
