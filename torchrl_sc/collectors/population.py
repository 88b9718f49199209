"""Real fitness evaluation of a population (and of single actors) on TorchRL envs.

Fitness of an individual is the mean undiscounted return over ``trials`` episodes (ERL,
PDERL; Table 3). :class:`PopulationCollector` runs the episodes of *all* requested
individuals side by side in one batched env, so each env step costs one batched policy call
for every running episode (Population's vmapped forward), not one call per individual.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase

from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.envs.batched import SEED_KEY, BatchedGymEnv
from torchrl_sc.population import Population

__all__ = ["PopulationCollector", "EvaluationResult", "OUNoise", "GaussianNoise"]


class OUNoise:
    """Ornstein-Uhlenbeck exploration noise as in ERL's ``ddpg.OUNoise``.

    ``x <- x + theta * (mu - x) + sigma * N(0, 1)``, returned as ``scale * x``, one process
    per running episode (batched). ERL never resets the process; here it is reset at the
    start of every episode (the usual DDPG convention), see the implementation notes.

    Args:
        action_dim: action size.

    Keyword Args:
        theta, sigma, scale, mu: OU parameters (ERL: 0.15, 0.2, 0.3, 0).
        generator: a :class:`torch.Generator`.

    Examples:
        >>> noise = OUNoise(3)
        >>> noise.reset(2)
        >>> noise.sample(torch.ones(2, dtype=torch.bool)).shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        action_dim: int,
        *,
        theta: float = TABLE2.ou_theta,
        sigma: float = TABLE2.ou_sigma,
        scale: float = TABLE2.ou_scale,
        mu: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> None:
        self.action_dim = action_dim
        self.theta, self.sigma, self.scale, self.mu = theta, sigma, scale, mu
        self.generator = generator
        self.state = torch.full((1, action_dim), mu)

    def reset(self, batch: int, mask: torch.Tensor | None = None) -> None:
        """Reset all ``batch`` processes, or only those where ``mask`` is true."""
        if mask is None or self.state.shape[0] != batch:
            self.state = torch.full((batch, self.action_dim), self.mu)
        else:
            self.state[mask] = self.mu

    def sample(self, active: torch.Tensor) -> torch.Tensor:
        """Advance the processes of the ``active`` episodes and return ``scale * x``."""
        z = torch.randn(self.state.shape, generator=self.generator)
        new = self.state + self.theta * (self.mu - self.state) + self.sigma * z
        self.state = torch.where(active[:, None], new, self.state)
        return self.scale * self.state


class GaussianNoise:
    """Gaussian exploration noise ``N(0, sigma^2)`` per action entry (TD3, CEM-RL's
    ``GaussianNoise``; TD3 paper: ``sigma = 0.1``). Same interface as :class:`OUNoise`.

    Examples:
        >>> noise = GaussianNoise(3, sigma=0.1)
        >>> noise.reset(2)
        >>> noise.sample(torch.ones(2, dtype=torch.bool)).shape
        torch.Size([2, 3])
    """

    def __init__(self, action_dim: int, *, sigma: float = 0.1, generator: torch.Generator | None = None) -> None:
        if not sigma >= 0:
            raise ValueError(f"sigma must be >= 0, got {sigma!r}")
        self.action_dim = action_dim
        self.sigma = sigma
        self.generator = generator
        self.batch = 1

    def reset(self, batch: int, mask: torch.Tensor | None = None) -> None:
        self.batch = batch

    def sample(self, active: torch.Tensor) -> torch.Tensor:
        return self.sigma * torch.randn((active.shape[0], self.action_dim), generator=self.generator)


@dataclass
class EvaluationResult:
    """Outcome of :meth:`PopulationCollector.evaluate` / :meth:`PopulationCollector.rollout`.

    Attributes:
        fitness: ``[m]`` mean undiscounted return per policy.
        returns: ``[m, trials]`` return of each episode.
        lengths: ``[m, trials]`` steps of each episode.
        seeds: ``[m, trials]`` the ``reset(seed=...)`` of each episode.
        transitions: flat TensorDict ``[frames]`` of every step taken (``None`` when not
            stored), TorchRL layout: ``observation``, ``action``, ``("next", ...)``, and
            ``individual``: the index (in this call) of the policy that took the step.
        frames: number of env steps taken.
    """

    fitness: torch.Tensor
    returns: torch.Tensor
    lengths: torch.Tensor
    seeds: torch.Tensor
    transitions: TensorDictBase | None
    frames: int


PolicyFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class PopulationCollector:
    """Evaluate populations (and single actors) by running real episodes, batched.

    Args:
        env: a gymnasium id (``"Hopper-v5"``), or a factory ``num_envs -> EnvBase`` returning
            a TorchRL env with batch size ``[num_envs]`` that honours the ``"_step"`` partial
            step mask, ``"_reset"`` partial resets and the ``"episode_seed"`` reset entry
            (such as :class:`~torchrl_sc.envs.BatchedGymEnv`).

    Keyword Args:
        num_envs: episodes run side by side (default: as many as requested, grown on
            demand). Extra episodes wait for a free sub-env.
        seed: seeds the episode-seed stream; each episode is reset with its own seed,
            reported in :attr:`EvaluationResult.seeds`.
        workers: for a gymnasium id, worker processes of the
            :class:`~torchrl_sc.envs.BatchedGymEnv` (``0``: all sub-envs in this process).
            Same episodes either way.
        spin: with workers, let them poll shared memory during each call
            (:meth:`~torchrl_sc.envs.BatchedGymEnv.spinning`) instead of waking them
            through a pipe at every step; they keep a core busy only while a call runs.

    With a :class:`~torchrl_sc.envs.BatchedGymEnv` (a gymnasium id, or a factory that
    returns one) the loop runs on the env's numpy step buffers
    (:meth:`~torchrl_sc.envs.BatchedGymEnv.step_indices`): no TensorDict per step, the
    transitions are assembled once at the end. Other envs go through TorchRL's
    ``env.step`` / ``env.reset``. Both give the same episodes (tested).

    Examples:
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), n=3)
        >>> collector = PopulationCollector("Hopper-v5", seed=0)
        >>> res = collector.evaluate(pop, trials=2)
        >>> res.fitness.shape, res.returns.shape
        (torch.Size([3]), torch.Size([3, 2]))
        >>> res.frames == int(res.lengths.sum()) == res.transitions.numel()
        True
    """

    def __init__(
        self,
        env: str | Callable[[int], EnvBase],
        *,
        num_envs: int | None = None,
        seed: int | None = None,
        workers: int = 0,
        spin: bool = True,
    ) -> None:
        if num_envs is not None and num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if not isinstance(workers, int) or workers < 0:
            raise ValueError(f"workers must be an integer >= 0, got {workers!r}")
        if isinstance(env, str):
            env_id = env
            env = lambda b: BatchedGymEnv(env_id, b, workers=workers)  # noqa: E731
        self._make_env = env
        self._fixed_num_envs = num_envs
        self._env: EnvBase | None = None
        self._rng = np.random.default_rng(seed)
        self.spin = bool(spin)
        self.frames = 0  # env steps stored for training (store=True calls only)
        self._array_path = True  # BatchedGymEnv: run on its numpy buffers (tests turn it off)

    # ------------------------------------------------------------------ envs
    def _get_env(self, wanted: int) -> EnvBase:
        size = self._fixed_num_envs or wanted
        if self._env is None or (self._fixed_num_envs is None and self._env.batch_size[0] < size):
            if self._env is not None:
                self._env.close()
            self._env = self._make_env(size)
        return self._env

    @property
    def env(self) -> EnvBase | None:
        """The batched env currently in use (created lazily)."""
        return self._env

    def shutdown(self) -> None:
        if self._env is not None and not self._env.is_closed:
            self._env.close()
        self._env = None

    # ------------------------------------------------------------------ public API
    def evaluate(
        self,
        population: Population,
        trials: int = 1,
        *,
        index: Sequence[int] | torch.Tensor | None = None,
        store: bool = True,
    ) -> EvaluationResult:
        """Run ``trials`` episodes of every individual (or of ``index``).

        Args:
            population: the actors.
            trials: episodes per individual, ``>= 1``; fitness is their mean return.

        Keyword Args:
            index: individuals to evaluate (default all); results follow its order.
            store: return the transitions and count them in :attr:`frames` (``False`` for
                test episodes, which are neither stored nor counted).
        """
        idx = torch.arange(len(population)) if index is None else torch.as_tensor(index).reshape(-1)
        if index is not None and idx.numel() and (idx.dtype == torch.bool or idx.is_floating_point() or idx.min() < 0 or idx.max() >= len(population)):
            raise ValueError(f"index must hold integer indices in [0, {len(population) - 1}], got {idx.tolist()}")
        cache: dict[str, object] = {}

        def policy(obs: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
            # Gathering the owners' parameters is only redone when the slot->individual
            # assignment changes (normally once per call).
            if cache.get("owner") is None or not torch.equal(cache["owner"], owner):
                cache["owner"] = owner.clone()
                cache["policy"] = population.batched_policy(idx[owner])
            return cache["policy"](obs)  # type: ignore[operator]

        return self._run(policy, len(idx), trials, store=store, noise=None)

    def rollout(
        self,
        actor: nn.Module | Callable[[torch.Tensor], torch.Tensor],
        episodes: int = 1,
        *,
        noise: OUNoise | None = None,
        store: bool = True,
    ) -> EvaluationResult:
        """Run ``episodes`` episodes of one actor (e.g. the RL actor's exploration episode).

        Args:
            actor: a TorchRL actor (``observation -> action`` TensorDictModule) or any
                callable mapping a batch of observations ``[B, obs]`` to actions ``[B, act]``.
            episodes: number of episodes.

        Keyword Args:
            noise: exploration noise added to the actions (then clamped to the bounds).
            store: as in :meth:`evaluate`.
        """
        if isinstance(actor, TensorDictModule):
            in_key, out_key = actor.in_keys[0], actor.out_keys[0]

            def policy(obs: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
                td = TensorDict({in_key: obs}, batch_size=obs.shape[:1])
                return actor(td).get(out_key)

        else:

            def policy(obs: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
                return actor(obs)

        with torch.no_grad():
            res = self._run(policy, 1, episodes, store=store, noise=noise)
        return res

    # ------------------------------------------------------------------ the loop
    @torch.no_grad()
    def _run(
        self,
        policy: PolicyFn,
        num_policies: int,
        trials: int,
        *,
        store: bool,
        noise: OUNoise | None,
    ) -> EvaluationResult:
        if trials < 1:
            raise ValueError(f"trials must be >= 1, got {trials}")
        if num_policies < 1:
            raise ValueError("nothing to evaluate: no policies given")
        total = num_policies * trials
        env = self._get_env(total)
        B = env.batch_size[0]
        seeds = torch.as_tensor(self._rng.integers(0, 2**31 - 1, size=total), dtype=torch.int64)
        if self._array_path and isinstance(env, BatchedGymEnv):
            with env.spinning() if self.spin else contextlib.nullcontext():
                out = _run_arrays(env, policy, num_policies, trials, seeds, store=store, noise=noise)
            if store:
                self.frames += out.frames
            return out
        returns = torch.zeros(total, dtype=torch.float64)
        lengths = torch.zeros(total, dtype=torch.int64)
        owner_of_episode = torch.arange(total) // trials

        slot_episode = torch.full((B,), -1, dtype=torch.int64)
        slot_owner = torch.zeros(B, dtype=torch.int64)  # finished slots keep theirs (_run_arrays)
        next_episode = 0
        low, high = env.action_spec.space.low, env.action_spec.space.high

        def assign(free: torch.Tensor) -> torch.Tensor:
            """Give waiting episodes to ``free`` slots; return the mask of slots reset."""
            nonlocal next_episode
            mask = torch.zeros(B, dtype=torch.bool)
            for s in free.tolist():
                if next_episode >= total:
                    break
                slot_episode[s] = next_episode
                slot_owner[s] = owner_of_episode[next_episode]
                mask[s] = True
                next_episode += 1
            return mask

        reset_mask = assign(torch.arange(B))
        slot_seeds = torch.zeros(B, dtype=torch.int64)
        slot_seeds[reset_mask] = seeds[slot_episode[reset_mask]]
        td = env.reset(
            TensorDict(
                {"_reset": reset_mask[:, None], SEED_KEY: slot_seeds},
                batch_size=env.batch_size,
            )
        )
        if noise is not None:
            noise.reset(B)
        columns: dict[str, list[torch.Tensor]] = {k: [] for k in _COLUMNS}

        while True:
            active = slot_episode >= 0
            if not active.any():
                break
            obs = td.get("observation")
            owner = slot_owner.clone()
            action = policy(obs, owner)
            if noise is not None:
                action = action + noise.sample(active).to(action.dtype)
            action = torch.maximum(torch.minimum(action, high), low)
            td.set("action", action)
            td.set("_step", active)
            out = env.step(td)
            nxt = out.get("next")
            reward = nxt.get("reward").reshape(B)
            done = nxt.get("done").reshape(B)
            ep = slot_episode[active]
            returns.index_add_(0, ep, reward[active].to(torch.float64))
            lengths.index_add_(0, ep, torch.ones_like(ep))
            if store:
                columns["observation"].append(obs[active])
                columns["action"].append(action[active])
                columns["next_observation"].append(nxt.get("observation")[active])
                columns["reward"].append(nxt.get("reward")[active])
                columns["done"].append(nxt.get("done")[active])
                columns["terminated"].append(nxt.get("terminated")[active])
                columns["truncated"].append(nxt.get("truncated")[active])
                columns["individual"].append(owner[active])
            finished = active & done
            td = nxt.exclude("reward", "done", "terminated", "truncated")
            if finished.any():
                slot_episode[finished] = -1
                reset_mask = assign(finished.nonzero().flatten())
                if reset_mask.any():
                    slot_seeds = torch.zeros(B, dtype=torch.int64)
                    slot_seeds[reset_mask] = seeds[slot_episode[reset_mask]]
                    td.set("_reset", reset_mask[:, None])
                    td.set(SEED_KEY, slot_seeds)
                    td = env.reset(td)
                    if noise is not None:
                        noise.reset(B, reset_mask)

        transitions = _to_transitions(columns) if store else None
        if store:
            self.frames += int(lengths.sum())
        return _result(returns, lengths, seeds, num_policies, trials, transitions)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        return {"rng": self._rng.bit_generator.state, "frames": self.frames}

    def load_state_dict(self, state_dict: dict) -> None:
        self._rng.bit_generator.state = state_dict["rng"]
        self.frames = int(state_dict["frames"])


def _run_arrays(
    env: BatchedGymEnv,
    policy: PolicyFn,
    num_policies: int,
    trials: int,
    seeds: torch.Tensor,
    *,
    store: bool,
    noise: OUNoise | GaussianNoise | None,
) -> EvaluationResult:
    """:meth:`PopulationCollector._run` on a :class:`BatchedGymEnv`'s numpy buffers.

    The same slots, seeds, policy inputs and order of operations as the TorchRL path, so the
    same episodes; per step it costs a few numpy index operations instead of an
    ``EnvBase.step`` and ~10 TensorDict operations (~0.5 ms per batched step here)."""
    total = num_policies * trials
    B = env.num_envs
    buf = env.buffers
    seeds_np = seeds.numpy()
    returns = np.zeros(total, dtype=np.float64)
    lengths = np.zeros(total, dtype=np.int64)
    owner_of_episode = np.arange(total, dtype=np.int64) // trials
    slot_episode = np.full(B, -1, dtype=np.int64)
    # a finished slot keeps its last individual (its action is not used): the policy's
    # slot -> individual map then changes only when a slot starts an episode of another
    # individual, and the policy is not rebuilt every time an episode ends
    slot_owner = np.zeros(B, dtype=np.int64)
    low = env.action_spec.space.low.numpy()
    high = env.action_spec.space.high.numpy()
    next_episode = 0

    def assign(free: np.ndarray) -> np.ndarray:
        """Give waiting episodes to ``free`` slots (in order); return the slots reset."""
        nonlocal next_episode
        take = free[: max(0, min(free.size, total - next_episode))]
        slot_episode[take] = np.arange(next_episode, next_episode + take.size)
        slot_owner[take] = owner_of_episode[slot_episode[take]]
        next_episode += take.size
        return take

    slots = assign(np.arange(B))
    env.reset_indices(slots, seeds_np[slot_episode[slots]])
    if noise is not None:
        noise.reset(B)
    # Whole [B] rows are recorded at every step (plain copies) with the mask of the slots
    # that stepped; the rows of finished slots are dropped once, at the end.
    rows: dict[str, list[np.ndarray]] = {k: [] for k in _COLUMNS if k != "done"} | {"stepped": []}
    obs_buf = torch.from_numpy(buf.obs)
    while True:
        stepped = slot_episode >= 0
        act = np.flatnonzero(stepped)
        if act.size == 0:
            break
        obs = obs_buf.clone()  # the policy and the stored transitions get their own copy
        owner = slot_owner.copy()
        action = policy(obs, torch.from_numpy(owner))
        if noise is not None:
            action = action + noise.sample(torch.from_numpy(stepped)).to(action.dtype)
        np.clip(action.numpy(), low, high, out=buf.action)
        env.step_indices(act)
        ep = slot_episode[act]
        returns[ep] += buf.reward[act]
        lengths[ep] += 1
        done = buf.terminated[act] | buf.truncated[act]
        if store:
            rows["observation"].append(obs.numpy())  # already this step's own copy
            for key, value in (
                ("action", buf.action),
                ("next_observation", buf.obs),
                ("reward", buf.reward),
                ("terminated", buf.terminated),
                ("truncated", buf.truncated),
            ):
                rows[key].append(value.copy())
            rows["individual"].append(owner)
            rows["stepped"].append(stepped)
        if done.any():
            finished = act[done]
            slot_episode[finished] = -1
            slots = assign(finished)
            if slots.size:
                env.reset_indices(slots, seeds_np[slot_episode[slots]])
                if noise is not None:
                    mask = np.zeros(B, dtype=bool)
                    mask[slots] = True
                    noise.reset(B, torch.from_numpy(mask))

    transitions = None
    if store:
        keep = np.concatenate(rows.pop("stepped"))
        cols = {k: np.concatenate(v, 0)[keep] for k, v in rows.items()}
        for key in ("reward", "terminated", "truncated"):
            cols[key] = cols[key][:, None]
        cols["done"] = cols["terminated"] | cols["truncated"]
        transitions = _to_transitions({k: [torch.from_numpy(v)] for k, v in cols.items()})
    return _result(torch.from_numpy(returns), torch.from_numpy(lengths), seeds, num_policies, trials, transitions)


def _result(
    returns: torch.Tensor, lengths: torch.Tensor, seeds: torch.Tensor, num_policies: int, trials: int,
    transitions: TensorDictBase | None,
) -> EvaluationResult:
    """Per-episode ``[num_policies * trials]`` figures as an :class:`EvaluationResult`."""
    shape = (num_policies, trials)
    returns, lengths, seeds = returns.view(shape), lengths.view(shape), seeds.view(shape)
    return EvaluationResult(
        fitness=returns.mean(1), returns=returns, lengths=lengths, seeds=seeds, transitions=transitions,
        frames=int(lengths.sum()),
    )


_COLUMNS = ("observation", "action", "next_observation", "reward", "done", "terminated", "truncated", "individual")


def _to_transitions(columns: dict[str, list[torch.Tensor]]) -> TensorDictBase:
    cat = {k: torch.cat(v, 0) for k, v in columns.items()}
    n = cat["observation"].shape[0]
    return TensorDict(
        {
            "observation": cat["observation"],
            "action": cat["action"],
            "individual": cat["individual"],
            "next": TensorDict(
                {
                    "observation": cat["next_observation"],
                    "reward": cat["reward"],
                    "done": cat["done"],
                    "terminated": cat["terminated"],
                    "truncated": cat["truncated"],
                },
                batch_size=[n],
            ),
        },
        batch_size=[n],
    )
