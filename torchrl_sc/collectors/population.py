"""Real fitness evaluation of a population (and of single actors) on batched TorchRL envs.

Fitness of an individual is the mean undiscounted return over ``trials`` episodes (ERL,
PDERL; Table 3). :class:`PopulationCollector` runs the episodes of *all* requested
individuals side by side in one batched env, so each env step costs one batched policy call
for every running episode (Population's batched forward), not one call per individual.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import EnvBase

from torchrl_sc.collectors.drivers import EnvDriver, env_driver
from torchrl_sc.collectors.loop import EpisodeBook, PolicyFn, run_episodes
from torchrl_sc.collectors.noise import GaussianNoise, OUNoise
from torchrl_sc.configs import checks
from torchrl_sc.envs.batched import BatchedGymEnv
from torchrl_sc.population import Population

__all__ = ["EvaluationResult", "GaussianNoise", "OUNoise", "PopulationCollector"]


@dataclass
class EvaluationResult:
    """Outcome of :meth:`PopulationCollector.evaluate` / :meth:`PopulationCollector.rollout`.

    Attributes:
        fitness: ``[m]`` mean undiscounted return per policy.
        returns: ``[m, trials]`` return of each episode.
        lengths: ``[m, trials]`` steps of each episode.
        seeds: ``[m, trials]`` the ``reset(seed=...)`` of each episode.
        transitions: flat TensorDict ``[frames]`` of every step taken (``None`` when not
            stored), TorchRL layout: ``observation`` (float32), ``action`` (the policy's,
            in ``[-1, 1]``: the env received it mapped onto its bounds), ``("next", ...)``,
            and ``individual``: the index (in this call) of the policy that took the step.
        frames: number of env steps taken.

    All of it lives on the CPU, where the envs run.

    Examples:
        >>> from torchrl_sc import Population, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), 3)
        >>> res = PopulationCollector("Hopper-v5", seed=0).evaluate(pop, trials=2)
        >>> res.fitness.shape, res.returns.shape, res.frames == int(res.lengths.sum())
        (torch.Size([3]), torch.Size([3, 2]), True)
    """

    fitness: torch.Tensor
    returns: torch.Tensor
    lengths: torch.Tensor
    seeds: torch.Tensor
    transitions: TensorDictBase | None
    frames: int


EnvFactory = Callable[[int], EnvBase]


class PopulationCollector:
    """Evaluate populations (and single actors) by running real episodes, batched.

    An individual's fitness is its mean undiscounted return over ``trials`` episodes (ERL,
    PDERL; the paper's Table 3 gives the trials per env).

    Args:
        env: a gymnasium id (``"Hopper-v5"``: an in-process
            :class:`~torchrl_sc.envs.BatchedGymEnv`, the fast default), a batched TorchRL
            env (``SerialEnv`` / ``ParallelEnv`` of ``GymEnv``, ``GymEnv(id, num_envs=n)``,
            a ``TransformedEnv`` of one, a ``BatchedGymEnv``), or a factory
            ``num_envs -> env`` of those. The collector closes only the envs it builds
            (:meth:`shutdown`, or the end of a ``with`` block): close an env you hand in
            yourself (``env.close()``).

    Keyword Args:
        num_envs: episodes run side by side (default: an env instance's batch size, else
            as many as requested, grown on demand). Extra episodes wait for a free sub-env.
        seed: seeds the episode-seed stream; each episode is reset with its own seed,
            reported in :attr:`EvaluationResult.seeds`: ``gymnasium.make(id)
            .reset(seed=s)`` and the stored actions replay it.
        device: where the policy (population, RL actor) lives; the envs stay on the CPU,
            and each step moves the observation batch there and the actions back.

    The actors output ``tanh`` actions in ``[-1, 1]``; they are mapped affinely onto the
    env's action bounds (``[-2, 2]`` on Pendulum, unchanged on MuJoCo's ``[-1, 1]``).
    An env the collector cannot use raises one ``ValueError`` here (a ``TypeError`` for an
    object that is no env), saying what it needs.

    Examples:
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), n=3)
        >>> collector = PopulationCollector("Hopper-v5", seed=0)
        >>> res = collector.evaluate(pop, trials=2)
        >>> res.fitness.shape, res.returns.shape
        (torch.Size([3]), torch.Size([3, 2]))
        >>> res.frames == int(res.lengths.sum()) == res.transitions.numel()
        True
        >>> from torchrl.envs import GymEnv, SerialEnv
        >>> serial = PopulationCollector(SerialEnv(3, lambda: GymEnv("Hopper-v5")), seed=0)
        >>> torch.equal(serial.evaluate(pop, trials=2).lengths, res.lengths)
        True
    """

    def __init__(
        self,
        env: str | EnvBase | EnvFactory,
        *,
        num_envs: int | None = None,
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if num_envs is not None and (not isinstance(num_envs, int) or num_envs < 1):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.device = torch.device(device)
        self._owned = not isinstance(env, EnvBase)
        if isinstance(env, str):
            env_id = env
            env = lambda b: BatchedGymEnv(env_id, b)
        if isinstance(env, EnvBase):
            size = env.batch_size[0] if len(env.batch_size) == 1 else None
            if num_envs is not None and size is not None and num_envs != size:
                raise ValueError(f"num_envs must match the env's batch size {size}, got {num_envs}")
            self._make_env: EnvFactory | None = None
            self._fixed_num_envs = size
        elif callable(env):
            self._make_env, self._fixed_num_envs = env, num_envs
            env = env(num_envs or 1)  # built now so that an unusable env fails here
        else:
            accepted = "a gymnasium id, a TorchRL EnvBase or a factory num_envs -> EnvBase"
            raise TypeError(f"env must be {accepted}, got {type(env).__name__}")
        self._driver: EnvDriver = env_driver(env)
        self._rng = np.random.default_rng(seed)
        self.frames = 0  # env steps stored for training (store=True calls only)

    # ------------------------------------------------------------------ envs
    def _get_env(self, wanted: int) -> EnvBase:
        """The env, rebuilt with ``wanted`` sub-envs if it is smaller and may grow."""
        if self._fixed_num_envs is None and self._driver.num_envs < wanted:
            old = self._driver.env
            self._driver = env_driver(self._make_env(wanted))  # type: ignore[misc]
            if not old.is_closed:  # a ParallelEnv that never started counts as closed
                old.close()
        return self._driver.env

    @property
    def env(self) -> EnvBase | None:
        """The batched env in use (``None`` after :meth:`shutdown`)."""
        return None if self._driver is None else self._driver.env

    def shutdown(self, close_env: bool | None = None) -> None:
        """Close the env if this collector built it; a later call builds a new one.

        An env handed in is the caller's to close (``env.close()``: a ``ParallelEnv``'s
        worker processes otherwise keep the script from exiting), unless ``close_env=True``.

        Args:
            close_env: ``None`` (default): close only an env this collector built (from a
                gymnasium id or a factory); ``True``: close a given env instance too
                (after which this collector cannot run); ``False``: close nothing.
        """
        close = self._owned if close_env is None else bool(close_env)
        if self._driver is not None and close and not self._driver.env.is_closed:
            self._driver.env.close()
        if self._owned and close:
            self._driver = None  # type: ignore[assignment]

    def __enter__(self) -> PopulationCollector:
        """``with PopulationCollector(...) as collector:`` calls :meth:`shutdown` at exit
        (closing the env it built; a given env stays open for its creator to close).

        Examples:
            >>> from torchrl_sc.population import make_actor
            >>> with PopulationCollector("Hopper-v5", seed=0) as collector:
            ...     frames = collector.evaluate(Population.from_factory(lambda: make_actor(11, 3), 2)).frames
            >>> collector.env is None
            True
        """
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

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
            population: the actors, on the collector's ``device``.
            trials: episodes per individual, ``>= 1``; fitness is their mean return.

        Keyword Args:
            index: individuals to evaluate (default all); results follow its order.
            store: return the transitions and count them in :attr:`frames` (``False`` for
                test episodes, which are neither stored nor counted).
        """
        idx = torch.arange(len(population)) if index is None else torch.as_tensor(index).reshape(-1)
        if (
            index is not None
            and idx.numel()
            and (idx.dtype == torch.bool or idx.is_floating_point() or idx.min() < 0 or idx.max() >= len(population))
        ):
            raise ValueError(f"index must hold integer indices in [0, {len(population) - 1}], got {idx.tolist()}")
        self._check_device("population", next(iter(population.params.values(True, True))).device)
        cache: dict[str, object] = {}

        def policy(obs: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
            # Gathering the owners' parameters is only redone when the slot->individual
            # assignment changes (normally once per call: finished slots keep theirs).
            if cache.get("owner") is None or not torch.equal(cache["owner"], owner):
                cache["owner"] = owner.clone()
                cache["policy"] = population.batched_policy(idx[owner])
            return cache["policy"](obs)  # type: ignore[operator]

        return self._run(policy, len(idx), trials, store=store, noise=None, who=lambda i: int(idx[i]))

    def rollout(
        self,
        actor: nn.Module | Callable[[torch.Tensor], torch.Tensor],
        episodes: int = 1,
        *,
        noise: OUNoise | GaussianNoise | None = None,
        store: bool = True,
    ) -> EvaluationResult:
        """Run ``episodes`` episodes of one actor (e.g. the RL actor's exploration episode).

        Args:
            actor: a TorchRL actor (``observation -> action`` TensorDictModule) or any
                callable mapping a batch of observations ``[B, obs]`` to actions
                ``[B, act]`` in ``[-1, 1]``, on the collector's ``device``.
            episodes: number of episodes.

        Keyword Args:
            noise: exploration noise added to the actions (then clipped to ``[-1, 1]``).
            store: as in :meth:`evaluate`.
        """
        if isinstance(actor, nn.Module):
            first = next(iter(actor.parameters()), None)
            if first is not None:
                self._check_device("actor", first.device)
        if isinstance(actor, TensorDictModule):
            in_key, out_key = actor.in_keys[0], actor.out_keys[0]

            def policy(obs: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
                return actor(TensorDict({in_key: obs}, batch_size=obs.shape[:1])).get(out_key)

        else:

            def policy(obs: torch.Tensor, owner: torch.Tensor) -> torch.Tensor:
                return actor(obs)

        return self._run(policy, 1, episodes, store=store, noise=noise)

    def _check_device(self, name: str, device: torch.device) -> None:
        same_index = device.index is None or self.device.index is None or device.index == self.device.index
        if device.type != self.device.type or not same_index:
            raise ValueError(f"{name} must live on the collector's device {self.device}, got {device}")

    # ------------------------------------------------------------------ the loop
    @torch.no_grad()
    def _run(
        self,
        policy: PolicyFn,
        num_policies: int,
        trials: int,
        *,
        store: bool,
        noise: OUNoise | GaussianNoise | None,
        who: Callable[[int], int] | None = None,
    ) -> EvaluationResult:
        """All ``num_policies * trials`` episodes, each with its own seed drawn here, on
        the driver's numpy step buffers (:func:`~torchrl_sc.collectors.loop.run_episodes`).

        ``who``: policy index -> population index (``None``: one actor), for the one-line
        errors of a failed step (:mod:`torchrl_sc.faults`).
        """
        checks.check("trials", trials)
        if num_policies < 1:
            raise ValueError("nothing to evaluate: no policies given")
        if self._driver is None:  # after shutdown()
            self._driver = env_driver(self._make_env(self._fixed_num_envs or 1))  # type: ignore[misc]
        total = num_policies * trials
        self._get_env(total)
        seeds = self._rng.integers(0, 2**31 - 1, size=total).astype(np.int64)
        book = EpisodeBook(num_policies, trials, seeds, self._driver.num_envs, who)
        transitions = run_episodes(self._driver, policy, book, store=store, noise=noise, device=self.device)
        frames = int(book.lengths.sum())
        if store:
            self.frames += frames
        shape = (num_policies, trials)
        returns = torch.from_numpy(book.returns).view(shape)
        return EvaluationResult(
            fitness=returns.mean(1),
            returns=returns,
            lengths=torch.from_numpy(book.lengths).view(shape),
            seeds=torch.from_numpy(seeds).view(shape),
            transitions=transitions,
            frames=frames,
        )

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """The episode-seed stream, the frame count and the number of sub-envs.

        The sub-env count is state, not a detail: the exploration noise runs one process per
        slot of the batched env (:meth:`rollout`), so the RL actor's noise depends on how many
        slots the env has grown to. A collector that evaluated a population of ``n x trials``
        episodes draws ``n x trials`` noise rows per step in the rollout that follows, also in
        a generation whose population the surrogate ranked; a resumed collector must do the same.
        """
        num_envs = None if self._driver is None else self._driver.num_envs
        return {"rng": self._rng.bit_generator.state, "frames": self.frames, "num_envs": num_envs}

    def load_state_dict(self, state_dict: dict) -> None:
        """Restore :meth:`state_dict`: the next episodes get the seeds and the noise draws
        they would have got (the env is rebuilt with the saved number of sub-envs)."""
        self._rng.bit_generator.state = state_dict["rng"]
        self.frames = int(state_dict["frames"])
        num_envs = state_dict.get("num_envs")
        rebuildable = num_envs is not None and self._fixed_num_envs is None and self._make_env is not None
        if rebuildable and (self._driver is None or self._driver.num_envs != int(num_envs)):
            old = None if self._driver is None else self._driver.env
            self._driver = env_driver(self._make_env(int(num_envs)))
            if old is not None and not old.is_closed:
                old.close()
