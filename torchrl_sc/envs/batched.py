"""A TorchRL environment that steps a batch of gymnasium environments in one process.

Population evaluation runs ``n * trials`` independent episodes of very different lengths
(a falling Hopper ends after 20 steps, a good one after 1,000). TorchRL's ``SerialEnv`` /
``ParallelEnv`` of ``GymEnv`` pay TorchRL's per-env overhead on every step
(``docs/performance.md``). :class:`BatchedGymEnv` is an :class:`~torchrl.envs.EnvBase`
with batch size ``[B]`` that builds *one* TensorDict per step for all ``B`` sub-envs,
steps only the sub-envs named by the ``"_step"`` mask (the partial-step convention of
TorchRL's batched envs), and resets sub-envs individually with an explicit per-episode
seed, so an episode can be reproduced exactly with plain gymnasium. Its array-level API
(:meth:`BatchedGymEnv.step_indices`, :meth:`BatchedGymEnv.reset_indices`) lets
:class:`~torchrl_sc.collectors.PopulationCollector` skip the TensorDicts altogether.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_sc.faults import EnvStepError, one_line

__all__ = ["BatchedGymEnv", "check_env_id", "make_gym_env"]


def make_gym_env(env_id: str, **kwargs) -> gym.Env:
    """``gymnasium.make(env_id)``, the factory used by every env this library builds.

    Examples:
        >>> make_gym_env("Hopper-v5").action_space.shape
        (3,)
    """
    return gym.make(env_id, **kwargs)


def check_env_id(env_id: str, *, known: Sequence[str] = ("Hopper-v5",)) -> tuple[int, int]:
    """Validate that ``env_id`` is a registered gymnasium env with a continuous (Box)
    action space and a flat Box observation; return ``(obs_dim, action_dim)``.

    ``module:EnvId`` (gymnasium's way to name a user's own env) imports ``module`` first,
    which registers ``EnvId``, as ``gymnasium.make`` does.

    Keyword Args:
        known: ids to suggest first for a typo, and as examples when none is close (the
            config passes the envs it has presets for).

    Raises:
        ValueError: one line naming ``env`` and what is accepted (with the closest known
            or registered id for a typo).

    Examples:
        >>> check_env_id("Hopper-v5")
        (11, 3)
        >>> check_env_id("Hoper-v5")
        Traceback (most recent call last):
        ...
        ValueError: env: unknown gymnasium id 'Hoper-v5'; did you mean 'Hopper-v5'? (a registered id, or module:EnvId for your own env)
    """
    if not isinstance(env_id, str) or not env_id.strip():
        raise ValueError(f"env: must be a gymnasium id such as Hopper-v5, got {env_id!r}")
    module, _, name = env_id.rpartition(":")
    if module:
        try:
            importlib.import_module(module)
        except Exception as err:
            raise ValueError(
                f"env: cannot import module {module!r} of {env_id!r} ({type(err).__name__}: {one_line(err, 160)}); "
                f"module:EnvId needs an importable module (on PYTHONPATH) that registers {name!r}"
            ) from None
    if name not in gym.registry:
        where = f" (module {module!r} registered no such id)" if module else ""
        raise ValueError(
            f"env: unknown gymnasium id {name!r}{where}; {_suggest(name, known)}(a registered id, or module:EnvId for your own env)"
        )
    try:
        env = gym.make(env_id)
    except Exception as err:
        raise ValueError(
            f"env: gymnasium.make({env_id!r}) failed: {type(err).__name__}: {one_line(err, 200)}"
        ) from None
    try:
        return _check_spaces(env_id, env)
    finally:
        env.close()


def _suggest(name: str, known: Sequence[str]) -> str:
    """``did you mean 'X'? `` for the closest known (else registered) id, or examples."""
    for pool in (list(known), list(gym.registry)):
        match = difflib.get_close_matches(name, pool, n=1, cutoff=0.75)
        if match:
            return f"did you mean {match[0]!r}? "
    return "expected e.g. " + ", ".join(list(known)[:6]) + " "


def _check_spaces(env_id: str, env: gym.Env) -> tuple[int, int]:
    if not isinstance(env.action_space, gym.spaces.Box):
        raise ValueError(
            f"env: {env_id!r} has a {type(env.action_space).__name__} action space; "
            "only continuous (Box) action spaces are supported"
        )
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise ValueError(f"env: {env_id!r} must have a flat Box observation space, got {env.observation_space}")
    return int(env.observation_space.shape[0]), int(env.action_space.shape[0])


@dataclass
class StepBuffers:
    """The numpy step buffers of a :class:`BatchedGymEnv`: ``obs [B, obs_dim]`` and
    ``action [B, action_dim]`` (float32), ``reward`` (float32), ``terminated`` and
    ``truncated`` (bool) ``[B]``."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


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
    (``[B, 1]``). Seeds, as for TorchRL's ``SerialEnv`` / ``ParallelEnv``:
    ``reset(td, list_of_kwargs=[{"seed": s_0}, ...])`` resets sub-env ``i`` with
    gymnasium's ``reset(seed=s_i)`` (this also passes through a ``TransformedEnv``); a
    sub-env without a seed draws one from a stream that :meth:`set_seed` fixes.

    Examples:
        >>> env = BatchedGymEnv("Hopper-v5", 3)
        >>> td = env.reset(list_of_kwargs=[{"seed": 0}, {"seed": 1}, {"seed": 2}])
        >>> td["observation"].shape
        torch.Size([3, 11])
        >>> td["action"] = env.action_spec.rand()
        >>> env.step(td)["next", "reward"].shape
        torch.Size([3, 1])
        >>> env.close()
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
        probe = env_fn(env_id)
        self.obs_dim, self.action_dim = _check_spaces(env_id, probe)
        space = probe.action_space
        B = num_envs
        self.observation_spec = Composite(
            observation=Unbounded((B, self.obs_dim), dtype=torch.float32, device=self.device),
            shape=(B,),
        )
        low = torch.as_tensor(space.low, dtype=torch.float32).expand(B, -1)
        high = torch.as_tensor(space.high, dtype=torch.float32).expand(B, -1)
        self.action_spec = Bounded(
            low=low, high=high, shape=(B, self.action_dim), dtype=torch.float32, device=self.device
        )
        self.reward_spec = Unbounded((B, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, (B, 1), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, (B, 1), dtype=torch.bool, device=self.device),
            shape=(B,),
        )
        self._buf = StepBuffers(
            obs=np.zeros((B, self.obs_dim), np.float32),
            action=np.zeros((B, self.action_dim), np.float32),
            reward=np.zeros(B, np.float32),
            terminated=np.zeros(B, np.bool_),
            truncated=np.zeros(B, np.bool_),
        )
        self._rng = np.random.default_rng()
        self.envs: list[gym.Env] = [probe] + [env_fn(env_id) for _ in range(B - 1)]
        self.is_closed = False  # EnvBase starts "closed" for non-wrapper envs; we own resources

    @property
    def num_envs(self) -> int:
        """Number of sub-environments ``B``."""
        return self.batch_size[0]

    @property
    def buffers(self) -> StepBuffers:
        """The numpy step buffers that :meth:`step_indices` reads actions from and that
        :meth:`step_indices` / :meth:`reset_indices` write results to."""
        return self._buf

    def step_indices(self, indices: np.ndarray) -> None:
        """Step the sub-envs ``indices`` (int array) with the actions in
        ``buffers.action``; their results land in :attr:`buffers`. The array-level twin of
        a partial :meth:`step`, without TensorDicts (:class:`PopulationCollector` uses it).
        An exception inside a sub-env's step is re-raised as one-line
        :class:`~torchrl_sc.faults.EnvStepError` naming the env and the sub-env, chained
        to the original.

        Examples:
            >>> env = BatchedGymEnv("Hopper-v5", 2)
            >>> env.reset_indices(np.arange(2), np.array([3, 4]))
            >>> env.step_indices(np.array([1]))
            >>> bool(env.buffers.reward[1] != 0)
            True
        """
        buf = self._buf
        for i in self._check_indices(indices).tolist():
            try:
                obs, reward, terminated, truncated, _ = self.envs[i].step(buf.action[i])
            except Exception as err:  # one line naming the env and sub-env; the collector adds who and when
                raise EnvStepError(
                    f"env {self.env_id!r}: sub-env {i} raised {type(err).__name__}: {one_line(err)}",
                    env_id=self.env_id,
                    sub_env=i,
                ) from err
            buf.obs[i] = obs
            buf.reward[i] = reward
            buf.terminated[i] = terminated
            buf.truncated[i] = truncated

    def reset_indices(self, indices: np.ndarray, seeds: np.ndarray) -> None:
        """Reset the sub-envs ``indices`` with ``reset(seed=seeds[j])``; their first
        observations land in ``buffers.obs``."""
        indices = self._check_indices(indices)
        seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
        if seeds.shape != indices.shape:
            raise ValueError(f"seeds must hold one seed per index ({indices.size}), got {seeds.size}")
        for i, seed in zip(indices.tolist(), seeds.tolist()):
            self._buf.obs[i] = self.envs[i].reset(seed=seed)[0]

    def _check_indices(self, indices: np.ndarray) -> np.ndarray:
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.size and (indices.min() < 0 or indices.max() >= self.num_envs):
            raise ValueError(f"indices must lie in [0, {self.num_envs - 1}], got {indices.tolist()}")
        return indices

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        for i, env in enumerate(self.envs):
            env.action_space.seed(None if seed is None else seed + i)

    def _reset(
        self, tensordict: TensorDictBase | None = None, list_of_kwargs: Sequence[dict] | None = None, **kwargs
    ) -> TensorDictBase:
        B = self.num_envs
        todo = np.arange(B)
        if tensordict is not None and "_reset" in tensordict:
            todo = tensordict.get("_reset").reshape(B).nonzero().flatten().cpu().numpy()
        if list_of_kwargs is not None and len(list_of_kwargs) != B:
            raise ValueError(f"list_of_kwargs must hold one dict per sub-env ({B}), got {len(list_of_kwargs)}")
        given = [None] * B if list_of_kwargs is None else [kw.get("seed") for kw in list_of_kwargs]
        # unseeded sub-envs draw in order from the stream set_seed fixes
        seeds = [given[i] if given[i] is not None else int(self._rng.integers(2**31 - 1)) for i in todo.tolist()]
        self.reset_indices(todo, np.asarray(seeds, dtype=np.int64))
        false = torch.zeros((B, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=torch.from_numpy(self._buf.obs.copy()).to(self.device),
            done=false,
            terminated=false.clone(),
            truncated=false.clone(),
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.num_envs
        buf = self._buf
        buf.action[:] = tensordict.get("action").detach().cpu().numpy()
        step_mask = tensordict.get("_step", None)
        active = np.arange(B) if step_mask is None else step_mask.reshape(B).nonzero().flatten().cpu().numpy()
        self.step_indices(active)
        reward = np.zeros((B, 1), dtype=np.float32)
        # sub-envs that were not stepped report done (terminated), no reward, their last obs
        terminated = np.full((B, 1), step_mask is not None, dtype=bool)
        truncated = np.zeros((B, 1), dtype=bool)
        reward[active, 0] = buf.reward[active]
        terminated[active, 0] = buf.terminated[active]
        truncated[active, 0] = buf.truncated[active]
        return TensorDict(
            observation=torch.from_numpy(buf.obs.copy()).to(self.device),
            reward=torch.from_numpy(reward).to(self.device),
            done=torch.from_numpy(terminated | truncated).to(self.device),
            terminated=torch.from_numpy(terminated).to(self.device),
            truncated=torch.from_numpy(truncated).to(self.device),
            batch_size=self.batch_size,
            device=self.device,
        )

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in getattr(self, "envs", []):
            env.close()
        self.envs = []
        super().close(raise_if_closed=raise_if_closed)
