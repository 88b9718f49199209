"""Critic-based surrogate fitness (Wang et al., 2022, Eq. 5 and Algorithm 1).

``f_i = 1/k * sum_j Q(s_j, mu_i(s_j))`` over the ``k`` *latest* states of the replay buffer
(the evaluation memory, Section 4.3), with the critic's current weights.

:class:`CriticFitness` is a TensorDict module over a population TensorDict (``"params"`` ->
``"fitness"``), with :meth:`CriticFitness.evaluate` as its tensor API. Its one
implementation is chunked tensor ops over the critic module; an optional backend may
register a faster evaluator (:mod:`torchrl_sc.backends`, slot ``"critic_fitness"``; the
library's is :mod:`torchrl_sc.fast.surrogate`).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_sc import backends
from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.modules import PopulationModule
from torchrl_sc.population import Population

__all__ = ["CriticFitness", "latest_indices", "storage_column"]


def latest_indices(write_count: int, size: int, capacity: int, k: int) -> tuple[torch.Tensor | slice, int]:
    """Storage positions of the ``min(k, size)`` newest items of a circular buffer.

    Items are written round-robin, so the newest is at ``(write_count - 1) % capacity``.
    Returns a ``slice`` when those positions are contiguous (a view, no copy), else an index
    tensor, and the number of items. The order is oldest to newest.

    Examples:
        >>> latest_indices(write_count=12, size=10, capacity=10, k=4)
        (tensor([8, 9, 0, 1]), 4)
        >>> latest_indices(write_count=6, size=6, capacity=10, k=4)
        (slice(2, 6, None), 4)
    """
    m = min(k, size)
    if m <= 0:
        return slice(0, 0), 0
    end = write_count % capacity if size == capacity else size  # one past the newest
    if end == 0:
        end = capacity
    start = end - m
    if start >= 0:
        return slice(start, end), m
    idx = torch.arange(start, end) % capacity
    return idx, m


class CriticFitness(PopulationModule):
    """Surrogate fitness of a population from the RL critic (Eq. 5, Alg. 1).

    Each individual acts on the same ``k`` latest replay states; its fitness is the mean of
    the critic's value of those state-action pairs. Computed without gradients, with the
    critic's current weights, in chunks of ``chunk_size`` states so that memory stays
    bounded for any ``k``; all individuals are evaluated together in each chunk (one
    batched actor call, one call of each critic on a ``[n, chunk]`` TensorDict).

    As a TensorDict module it reads a population TensorDict's stacked ``"params"`` (the
    actors' architecture comes from ``actor=`` or :meth:`set_actor`) and writes
    ``"fitness"``; :meth:`evaluate` is the same computation on a
    :class:`~torchrl_sc.population.Population`.

    Devices: the computation runs where the population and the critics live (the
    evaluation memory is read on the replay buffer's device and moved there if it is
    elsewhere); the fitness ``[n]`` is returned on the CPU, like the real evaluation's:
    it is ranked by the host-side evolution step and logged.

    Args:
        critic: a TensorDict module reading ``observation`` and ``action`` and writing
            ``state_action_value`` (e.g. the DDPG critic), or a sequence of such critics
            (TD3's twins).
        replay_buffer: a TorchRL replay buffer whose storage holds ``observation`` entries
            (written round-robin); may be given later per call.

    Keyword Args:
        actor: the actors' architecture (an actor module, or a
            :class:`~torchrl_sc.population.Population`), needed by :meth:`forward`.
        k: evaluation-memory size (Section 5.2: 50,000); fewer when the buffer holds fewer.
        chunk_size: states per chunk (each chunk runs ``n * chunk_size`` critic rows).
            Default (``None``): 128 in float32, 512 in bfloat16 (``docs/performance.md``).
        twin_reduce: how several critics are combined per state: ``"min"`` (TD3's
            pessimistic target, the default) or ``"mean"``.
        dtype: compute dtype of the critic (``torch.bfloat16``: the critic calls run under
            ``torch.autocast``); ``None`` keeps the critic's.
        backend: ``"fast"`` (the fast backend's kernel path, for the critics it covers) or
            ``"core"`` (the chunked module path); ``None`` (default): the process's
            (:mod:`torchrl_sc.backends`: fast when installed). :attr:`backend` says which runs.

    Examples:
        >>> from tensordict.nn import TensorDictSequential
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from torchrl_sc.control import population_td
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(4, 2), 3)
        >>> surrogate = CriticFitness(make_critic(4, 2), k=100, actor=pop)
        >>> surrogate.evaluate(pop, states=torch.randn(50, 4)).shape
        torch.Size([3])
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        >>> _ = rb.extend(TensorDict(observation=torch.randn(60, 4), batch_size=[60]))
        >>> surrogate.replay_buffer = rb
        >>> surrogate(population_td(pop))["fitness"].shape
        torch.Size([3])
        >>> seq = TensorDictSequential(surrogate.set_keys(fitness="q"))
        >>> seq(population_td(pop))["q"].shape
        torch.Size([3])
    """

    @dataclass
    class _AcceptedKeys:
        """Renamable keys (see :meth:`set_keys`).

        Attributes:
            observation, action, state_action_value: the critic's keys (and
                ``observation``: the replay buffer's).
            params: the population TensorDict's stacked actor parameters (read).
            fitness: the surrogate fitness ``[n]`` (written).
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        state_action_value: NestedKey = "state_action_value"
        params: NestedKey = "params"
        fitness: NestedKey = "fitness"

    def __init__(
        self,
        critic: nn.Module | Sequence[nn.Module],
        replay_buffer=None,
        *,
        actor: nn.Module | Population | None = None,
        k: int = TABLE2.eval_memory_k,
        chunk_size: int | None = None,
        twin_reduce: Literal["min", "mean"] = "min",
        dtype: torch.dtype | None = None,
        backend: str | None = None,
    ) -> None:
        super().__init__(actor=actor)
        checks.check("sc.k", k)  # the config's rule of k
        if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
            raise ValueError(f"chunk_size must be None or an integer >= 1, got {chunk_size!r}")
        if twin_reduce not in ("min", "mean"):
            raise ValueError(f"twin_reduce must be 'min' or 'mean', got {twin_reduce!r}")
        critics = list(critic) if isinstance(critic, (list, tuple)) else [critic]
        if not critics:
            raise ValueError("critic: at least one critic is needed")
        self.critics = critics  # not registered as submodules: we never own their weights
        self.replay_buffer = replay_buffer
        self.k = k
        self.chunk_size = chunk_size if chunk_size is not None else (512 if dtype == torch.bfloat16 else 128)
        self.twin_reduce = twin_reduce
        self.dtype = dtype
        self._fast = backends.resolve("critic_fitness", backend, None)

    @property
    def backend(self) -> str:
        """``"fast"`` when :meth:`evaluate` runs the fast backend's kernel path for these
        critics (on the CPU), else ``"core"``."""
        covers = getattr(self._fast, "covers", None)
        return "fast" if self._fast is not None and (covers is None or covers(self)) else "core"

    def extra_repr(self) -> str:
        return f"k={self.k}, chunk_size={self.chunk_size}, critics={len(self.critics)}, backend={self.backend!r}"

    # ------------------------------------------------------------------ keys / actor
    def _update_keys(self) -> None:
        self.in_keys = [self.tensor_keys.params]
        self.out_keys = [self.tensor_keys.fitness]

    # ------------------------------------------------------------------ evaluation memory
    def evaluation_memory(self, replay_buffer=None) -> torch.Tensor:
        """The ``min(k, len(buffer))`` newest states, oldest first (a view when they are
        contiguous in the storage, else a gather of just those ``k`` rows)."""
        rb = replay_buffer if replay_buffer is not None else self.replay_buffer
        if rb is None:
            raise ValueError("replay_buffer: none given to CriticFitness")
        size = len(rb)
        if size == 0:
            raise ValueError("replay_buffer: is empty, no states to evaluate on")
        storage = rb.storage
        index, _ = latest_indices(int(rb.write_count), size, int(storage.max_size), self.k)
        column = storage_column(storage, self.tensor_keys.observation)
        return column[index]

    # ------------------------------------------------------------------ surrogate fitness
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the surrogate fitness ``[n]`` of ``tensordict``'s ``"params"`` (Eq. 5) on
        the replay buffer's evaluation memory into its ``"fitness"``."""
        tensordict.set(self.tensor_keys.fitness, self.evaluate(self.population(tensordict)))
        return tensordict

    @torch.no_grad()
    def evaluate(self, population: Population, states: torch.Tensor | None = None, replay_buffer=None) -> torch.Tensor:
        """Surrogate fitness ``[n]`` of ``population`` (Eq. 5).

        Args:
            population: the actors.
            states: evaluation states ``[k, obs]`` (default: :meth:`evaluation_memory`),
                on any device (moved to the population's).
            replay_buffer: overrides the buffer given at construction.

        Returns:
            float32 ``[n]`` on the CPU.
        """
        if states is None:
            states = self.evaluation_memory(replay_buffer)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"states must be a non-empty [k, obs] tensor, got {tuple(states.shape)}")
        states = states.to(population.device)
        if self._fast is not None:
            fitness = self._fast(self, population, states)
            if fitness is not None:
                return fitness.cpu()
        n = len(population)
        keys = self.tensor_keys
        total = torch.zeros(n, dtype=torch.float64, device=states.device)
        ctx = (
            torch.autocast(states.device.type, dtype=self.dtype) if self.dtype is not None else contextlib.nullcontext()
        )
        policy = population.batched_policy()  # the actors' parameters looked up once per call
        with ctx:
            for start in range(0, states.shape[0], self.chunk_size):
                obs = states[start : start + self.chunk_size]
                actions = policy(obs.expand(n, *obs.shape))  # [n, c, act]
                td = TensorDict(
                    {keys.observation: obs.expand(n, *obs.shape), keys.action: actions},
                    batch_size=[n, obs.shape[0]],
                )
                values = torch.stack(
                    [critic(td.clone(False)).get(keys.state_action_value) for critic in self.critics], 0
                )
                values = values.amin(0) if self.twin_reduce == "min" else values.mean(0)
                total += values.reshape(n, -1).sum(1, dtype=torch.float64)
        return (total / states.shape[0]).to("cpu", torch.float32)


def storage_column(storage, key: str) -> torch.Tensor:
    """One column (``key``) of a TorchRL replay buffer's storage, all of its rows up to
    the capacity, without materialising the other keys: a view of a tensor storage's
    TensorDict (the rows past ``len(storage)`` are not data yet), else the filled rows of
    another storage, indexed whole.

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
        >>> _ = rb.extend(TensorDict(observation=torch.ones(4, 3), action=torch.zeros(4, 1), batch_size=[4]))
        >>> storage_column(rb.storage, "observation").shape
        torch.Size([10, 3])
    """
    data = getattr(storage, "_storage", None)
    if isinstance(data, TensorDictBase):
        return data.get(key)
    # Generic fallback (other storages): index the whole storage.
    return storage[: len(storage)].get(key)
