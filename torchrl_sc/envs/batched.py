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

With ``workers=w`` the sub-envs are split into ``w + 1`` contiguous groups: the first is
stepped in this process, each other group in a forked worker process, all at the same
time (actions, observations, rewards and flags go through shared memory, one pipe message
per worker per step, or none within :meth:`BatchedGymEnv.spinning`, where the workers poll
shared memory). The episodes are identical to ``workers=0``. Whether workers pay depends
on the machine and the episode lengths (``benchmarks/population_eval.py``,
``docs/performance.md``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import platform
from collections.abc import Callable, Iterator
from contextlib import contextmanager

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


class _Shared:
    """The step buffers of a :class:`BatchedGymEnv`, in shared memory when workers run.

    ``control[w]`` is worker ``w``'s command block for the spinning protocol
    (:meth:`BatchedGymEnv.spinning`): ``[seq, cmd, count, done]``; ``args[w]`` holds its
    sub-env indices and ``seeds[w]`` their reset seeds for the current command.
    """

    def __init__(self, num_envs: int, obs_dim: int, action_dim: int, shared: bool, workers: int = 0) -> None:
        def array(shape: tuple[int, ...], dtype) -> np.ndarray:
            size = int(np.prod(shape))
            if not shared:
                return np.zeros(shape, dtype=dtype)
            raw = mp.RawArray("b", max(size, 1) * np.dtype(dtype).itemsize)
            return np.frombuffer(raw, dtype=dtype)[:size].reshape(shape)

        self.obs = array((num_envs, obs_dim), np.float32)
        self.action = array((num_envs, action_dim), np.float32)
        self.reward = array((num_envs,), np.float32)
        self.terminated = array((num_envs,), np.bool_)
        self.truncated = array((num_envs,), np.bool_)
        self.control = array((workers, 4), np.int64)
        self.args = array((workers, num_envs), np.int64)
        self.seeds = array((workers, num_envs), np.int64)


# The spinning protocol's control block fields and commands.
_SEQ, _CMD, _COUNT, _DONE = range(4)
_STEP, _RESET, _END_SPIN = 1, 2, 3
# Spinning relies on stores becoming visible to the other process in program order (x86's
# total store order): a command's arguments are written before its sequence number, the
# results before the done number. Elsewhere the workers keep the pipe protocol.
_SPIN_OK = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


def _run_command(envs: dict[int, gym.Env], buf: _Shared, cmd: int, indices: np.ndarray, seeds: np.ndarray | None) -> None:
    """Step (``cmd == _STEP``, actions from ``buf.action``) or reset (with ``seeds``) the
    sub-envs ``indices`` of ``envs``; results into ``buf``. The one loop over gymnasium envs,
    run by this process and by the workers alike."""
    if cmd == _STEP:
        for i in indices.tolist():
            obs, r, term, trunc, _ = envs[i].step(buf.action[i])
            buf.obs[i] = obs
            buf.reward[i] = r
            buf.terminated[i] = term
            buf.truncated[i] = trunc
    else:
        for i, seed in zip(indices.tolist(), seeds.tolist()):
            buf.obs[i] = envs[i].reset(seed=seed)[0]


def _spin(envs: dict[int, gym.Env], buf: _Shared, w: int) -> None:
    """Worker side of :meth:`BatchedGymEnv.spinning`: poll the shared command block instead
    of blocking on the pipe, so a command costs no process wake-up."""
    ctl, args, seeds = buf.control[w], buf.args[w], buf.seeds[w]
    last = int(ctl[_DONE])  # not _SEQ: the parent may post a command before we get here
    while True:
        seq = int(ctl[_SEQ])
        if seq == last:
            os.sched_yield()
            continue
        last = seq
        cmd, n = int(ctl[_CMD]), int(ctl[_COUNT])
        if cmd in (_STEP, _RESET):
            _run_command(envs, buf, cmd, args[:n], seeds[:n])
        ctl[_DONE] = seq
        if cmd == _END_SPIN:
            return


def _worker(conn, env_fn: Callable[[str], gym.Env], env_id: str, indices: list[int], buf: _Shared, w: int) -> None:
    """Worker process ``w``: owns the sub-envs ``indices``; steps / resets them on command."""
    envs = {i: env_fn(env_id) for i in indices}
    conn.send(("ready", None))
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "run":
                _run_command(envs, buf, *arg)
            elif cmd == "seed_spaces":
                for i, env in envs.items():
                    env.action_space.seed(None if arg is None else arg + i)
            elif cmd == "spin":
                conn.send(("ok", None))
                _spin(envs, buf, w)
                continue
            elif cmd == "close":
                break
            conn.send(("ok", None))
    except (EOFError, KeyboardInterrupt):  # parent gone
        pass
    finally:
        for env in envs.values():
            env.close()


class BatchedGymEnv(EnvBase):
    """``num_envs`` gymnasium environments behind one TorchRL env of batch size ``[num_envs]``.

    Args:
        env_id: gymnasium id (e.g. ``"Hopper-v5"``).
        num_envs: number of sub-environments ``B``.

    Keyword Args:
        env_fn: factory ``env_id -> gymnasium.Env`` (default :func:`make_gym_env`).
        device: device of the produced tensors (default CPU).
        workers: extra processes stepping sub-envs in parallel (``0``: all in this
            process; at most ``num_envs - 1``). Workers are forked (Linux / macOS with the
            ``fork`` start method available), so ``env_fn`` need not be picklable; they
            exit with :meth:`close` or with this process.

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
        workers: int = 0,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if not isinstance(workers, int) or workers < 0:
            raise ValueError(f"workers must be an integer >= 0, got {workers!r}")
        workers = min(workers, num_envs - 1)
        if workers and "fork" not in mp.get_all_start_methods():  # pragma: no cover - Windows
            workers = 0
        super().__init__(device=device or "cpu", batch_size=torch.Size([num_envs]))
        self.env_id = env_id
        groups = np.array_split(np.arange(num_envs), workers + 1)
        self._local = [int(i) for i in groups[0]]
        probe = env_fn(env_id)
        space = probe.action_space
        obs_space = probe.observation_space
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
        self._buf = _Shared(B, self.obs_dim, self.action_dim, shared=workers > 0, workers=workers)
        self._obs = self._buf.obs
        self._rng = np.random.default_rng()
        self.envs: dict[int, gym.Env] = {self._local[0]: probe}
        for i in self._local[1:]:
            self.envs[i] = env_fn(env_id)
        self._workers: list[tuple[mp.Process, object, list[int]]] = []
        if workers:
            ctx = mp.get_context("fork")
            for w, group in enumerate(groups[1:]):
                idx = [int(i) for i in group]
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, env_fn, env_id, idx, self._buf, w), daemon=True)
                proc.start()
                child.close()
                self._workers.append((proc, parent, idx))
            for _, conn, _ in self._workers:
                conn.recv()  # "ready"
        self._owner = np.full(B, -1, dtype=np.int64)  # -1: this process, else worker index
        for w, (_, _, idx) in enumerate(self._workers):
            self._owner[idx] = w
        self._spinning = False
        self.is_closed = False  # EnvBase starts "closed" for non-wrapper envs; we own resources

    @property
    def num_envs(self) -> int:
        return self.batch_size[0]

    @property
    def workers(self) -> int:
        """Number of worker processes."""
        return len(self._workers)

    @property
    def buffers(self) -> _Shared:
        """The step buffers (numpy, shared with the workers): ``obs [B, obs_dim]``,
        ``action [B, action_dim]``, ``reward``, ``terminated``, ``truncated`` ``[B]``.
        The array-level API (:meth:`step_indices`, :meth:`reset_indices`) reads actions from
        and writes results to these arrays."""
        return self._buf

    def step_indices(self, indices: np.ndarray) -> None:
        """Step the sub-envs ``indices`` (int array) with the actions in
        ``buffers.action``; their results land in :attr:`buffers`. The array-level twin of
        a partial :meth:`step`, without TensorDicts (:class:`PopulationCollector` uses it)."""
        self._dispatch(_STEP, self._check_indices(indices))

    def reset_indices(self, indices: np.ndarray, seeds: np.ndarray) -> None:
        """Reset the sub-envs ``indices`` with ``reset(seed=seeds[j])``; their first
        observations land in ``buffers.obs``."""
        indices = self._check_indices(indices)
        seeds = np.asarray(seeds, dtype=np.int64).reshape(-1)
        if seeds.shape != indices.shape:
            raise ValueError(f"seeds must hold one seed per index ({indices.size}), got {seeds.size}")
        self._dispatch(_RESET, indices, seeds)

    def _check_indices(self, indices: np.ndarray) -> np.ndarray:
        indices = np.asarray(indices, dtype=np.int64).reshape(-1)
        if indices.size and (indices.min() < 0 or indices.max() >= self.num_envs):
            raise ValueError(f"indices must lie in [0, {self.num_envs - 1}], got {indices.tolist()}")
        return indices

    @contextmanager
    def spinning(self) -> Iterator[BatchedGymEnv]:
        """Within this context the workers poll shared memory for commands instead of
        blocking on their pipes: a step costs no process wake-up, but every worker keeps
        a core busy for the whole context. Meant around a burst of steps (one population
        evaluation) on a machine with a core per process. No-op without workers or off
        x86 (the protocol relies on x86's store order; the pipes are used there).

        Examples:
            >>> env = BatchedGymEnv("Hopper-v5", 4, workers=1)
            >>> with env.spinning():
            ...     env.reset_indices(np.arange(4), np.arange(4))
            >>> env.close()
        """
        if not self._workers or self._spinning or not _SPIN_OK:
            yield self
            return
        for _, conn, _ in self._workers:
            conn.send(("spin", None))
        for _, conn, _ in self._workers:
            conn.recv()
        self._spinning = True
        try:
            yield self
        finally:
            self._end_spin()

    def _end_spin(self) -> None:
        if not self._spinning:
            return
        self._spinning = False
        for w in range(len(self._workers)):
            self._post(w, _END_SPIN, 0)
        for w in range(len(self._workers)):
            self._wait(w)

    def _post(self, w: int, cmd: int, n: int) -> None:
        ctl = self._buf.control[w]
        ctl[_CMD] = cmd
        ctl[_COUNT] = n
        ctl[_SEQ] += 1  # written last: the worker reads the command once it sees the new seq

    def _wait(self, w: int) -> None:
        ctl = self._buf.control[w]
        spins = 0
        while ctl[_DONE] != ctl[_SEQ]:
            os.sched_yield()
            spins += 1
            if spins % 100_000 == 0 and not self._workers[w][0].is_alive():
                raise RuntimeError(f"BatchedGymEnv worker {w} died (exit code {self._workers[w][0].exitcode})")

    def _dispatch(self, cmd: int, indices: np.ndarray, seeds: np.ndarray | None = None) -> None:
        """Run ``cmd`` (step or reset) for the sub-envs ``indices``: workers' sub-envs are
        handed over first, this process's are done meanwhile, then wait for the workers."""
        if not self._workers:
            _run_command(self.envs, self._buf, cmd, indices, seeds)
            return
        owner = self._owner[indices]
        busy = []
        for w, (_, conn, _) in enumerate(self._workers):
            mine = owner == w
            if not mine.any():
                continue
            idx = indices[mine]
            sub_seeds = None if seeds is None else seeds[mine]
            if self._spinning:
                self._buf.args[w, : idx.size] = idx
                if sub_seeds is not None:
                    self._buf.seeds[w, : idx.size] = sub_seeds
                self._post(w, cmd, idx.size)
            else:
                conn.send(("run", (cmd, idx, sub_seeds)))
            busy.append(w)
        mine = owner < 0
        _run_command(self.envs, self._buf, cmd, indices[mine], None if seeds is None else seeds[mine])
        for w in busy:
            if self._spinning:
                self._wait(w)
            else:
                self._workers[w][1].recv()

    def _set_seed(self, seed: int | None) -> None:
        self._end_spin()  # the workers read their pipes again
        self._rng = np.random.default_rng(seed)
        for i, env in self.envs.items():
            env.action_space.seed(None if seed is None else seed + i)
        for _, conn, _ in self._workers:
            conn.send(("seed_spaces", seed))
            conn.recv()

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.num_envs
        mask = None
        seeds: np.ndarray | None = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset").reshape(B)
            if SEED_KEY in tensordict.keys():
                seeds = tensordict.get(SEED_KEY).reshape(B).cpu().numpy()
        todo = np.arange(B) if mask is None else mask.nonzero().flatten().cpu().numpy()
        if seeds is not None:
            todo_seeds = seeds[todo].astype(np.int64)
        else:  # one draw per sub-env, in order (the stream set_seed fixes)
            todo_seeds = np.array([self._rng.integers(2**31 - 1) for _ in todo], dtype=np.int64)
        self._dispatch(_RESET, todo.astype(np.int64), todo_seeds)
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
        buf = self._buf
        buf.action[:] = tensordict.get("action").detach().cpu().numpy()
        step_mask = tensordict.get("_step", None)
        active = list(range(B)) if step_mask is None else step_mask.reshape(B).nonzero().flatten().tolist()
        self._dispatch(_STEP, np.asarray(active, dtype=np.int64))
        reward = np.zeros((B, 1), dtype=np.float32)
        terminated = np.ones((B, 1), dtype=bool) if step_mask is not None else np.zeros((B, 1), dtype=bool)
        truncated = np.zeros((B, 1), dtype=bool)
        reward[active, 0] = buf.reward[active]
        terminated[active, 0] = buf.terminated[active]
        truncated[active, 0] = buf.truncated[active]
        # sub-envs that were not stepped report done (terminated), no reward, their last obs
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
        if getattr(self, "_spinning", False):
            try:
                self._end_spin()
            except RuntimeError:  # pragma: no cover - a dead worker
                pass
        for proc, conn, _ in getattr(self, "_workers", []):
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
            proc.join(timeout=5)
            if proc.is_alive():  # pragma: no cover - a stuck env
                proc.kill()
        if hasattr(self, "_workers"):
            self._workers = []
        for env in getattr(self, "envs", {}).values():
            env.close()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:
            super().close()
