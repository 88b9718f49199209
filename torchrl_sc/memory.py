"""PDERL's genetic memory: the newest states each individual of a population visited.

Bodnar, Day & Lio, "Proximal Distilled Evolutionary Reinforcement Learning" (AAAI 2020).
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_sc import devices

__all__ = ["GeneticMemory"]


class GeneticMemory:
    """PDERL's per-individual genetic memory: the newest ``capacity`` states each individual
    visited, for all ``n`` individuals as one ``[n, capacity, obs_dim]`` tensor.

    Rows are right-aligned (oldest valid state first, newest last): individual ``i`` holds
    ``states[i, capacity - count[i]:]``. Only states are kept: PDERL's operators (Q-filtered
    distillation, proximal mutation) read states alone, and the actions they need are
    recomputed by the actors. A :class:`~torchrl_sc.population.Population` with ``memory`` set carries it through
    indexing, :meth:`~torchrl_sc.population.Population.cat`, :meth:`~torchrl_sc.population.Population.replace` and
    :meth:`~torchrl_sc.population.Population.assign`, so every way an individual is copied copies its memory.

    Args:
        n: number of individuals.
        capacity: states per individual (Table 2: 8,000).
        obs_dim: observation size.

    Keyword Args:
        dtype: the states' dtype.
        device: where the states live (default CPU); states pushed from elsewhere are
            moved here, and draws (:meth:`sample`) land here whatever the generator's device.

    Examples:
        >>> mem = GeneticMemory(2, capacity=4, obs_dim=1)
        >>> mem.push(torch.tensor([0, 1, 0]), torch.tensor([[1.0], [2.0], [3.0]]))
        >>> mem.count.tolist(), mem.valid(0).flatten().tolist()
        ([2, 1], [1.0, 3.0])
    """

    def __init__(
        self,
        n: int,
        capacity: int,
        obs_dim: int,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> None:
        if not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be an integer >= 1, got {capacity!r}")
        self.states = torch.zeros(n, capacity, obs_dim, dtype=dtype, device=device)
        self.count = torch.zeros(n, dtype=torch.long, device=device)
        self._sources: dict[int, GeneticMemory] = {}

    @property
    def device(self) -> torch.device:
        """Where the states live."""
        return self.states.device

    def to(self, device: torch.device | str) -> GeneticMemory:
        """Move the states (in place) to ``device``; returns ``self``."""
        self.states, self.count = self.states.to(device), self.count.to(device)
        return self

    @classmethod
    def _wrap(cls, states: torch.Tensor, count: torch.Tensor, sources: dict) -> GeneticMemory:
        out = cls.__new__(cls)
        out.states, out.count, out._sources = states, count, sources
        return out

    def with_rows(self, states: torch.Tensor, count: torch.Tensor) -> GeneticMemory:
        """A memory holding ``states`` ``[m, capacity, obs]`` and ``count`` ``[m]`` (not
        copied) with this memory's registered sources: the memories of a population
        TensorDict's ``"memory"`` entry (:func:`~torchrl_sc.control.base.population_td`)."""
        return self._wrap(states, count, self._sources)

    def __len__(self) -> int:
        return self.states.shape[0]

    @property
    def capacity(self) -> int:
        return self.states.shape[1]

    def clone(self) -> GeneticMemory:
        return self._wrap(self.states.clone(), self.count.clone(), self._sources)

    def empty(self, n: int) -> GeneticMemory:
        """``n`` empty rows of the same shape."""
        return self._wrap(self.states.new_zeros(n, *self.states.shape[1:]), self.count.new_zeros(n), self._sources)

    def __getitem__(self, index) -> GeneticMemory:
        idx = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        return self._wrap(self.states[idx].clone(), self.count[idx].clone(), self._sources)

    def cat(self, other: GeneticMemory) -> GeneticMemory:
        return self._wrap(torch.cat([self.states, other.states]), torch.cat([self.count, other.count]), self._sources)

    def assign(self, index: torch.Tensor, source: GeneticMemory | None) -> None:
        """Rows ``index`` become copies of ``source`` (one row broadcast, or one per index);
        ``None`` empties them."""
        idx = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        if source is None:
            self.count[idx] = 0
            return
        if len(source) not in (1, len(idx)):
            raise ValueError(f"source memory has {len(source)} rows, expected 1 or {len(idx)}")
        states, count = source.states, source.count
        if len(source) == 1:
            states, count = states.expand(len(idx), *states.shape[1:]), count.expand(len(idx))
        self.states[idx] = states.to(self.device, copy=True)
        self.count[idx] = count.to(self.device, copy=True)

    def register_source(self, module: nn.Module, memory: GeneticMemory) -> None:
        """Copying ``module`` into the population (:meth:`~torchrl_sc.population.Population.replace`) copies
        ``memory`` (one row) with it: PDERL's RL actor brings its own recent states."""
        self._sources[id(module)] = memory

    def source_of(self, module: nn.Module) -> GeneticMemory | None:
        return self._sources.get(id(module))

    @torch.no_grad()
    def push(self, owner: torch.Tensor, states: torch.Tensor) -> None:
        """Append ``states`` ``[T, obs_dim]`` (time order) to the rows named by ``owner``
        ``[T]``; each row keeps its newest ``capacity`` states."""
        owner = torch.as_tensor(owner, dtype=torch.long).reshape(-1)
        if owner.numel() != states.shape[0]:
            raise ValueError(f"owner has {owner.numel()} entries for {states.shape[0]} states")
        owner = owner.to(states.device)
        # one slice per individual present (at most n, bookkeeping only)
        for i in torch.unique(owner).tolist():
            new = states[owner == i][-self.capacity :].to(self.device, self.states.dtype)
            m = new.shape[0]
            row = self.states[i]
            row[: self.capacity - m] = row[m:].clone()
            row[self.capacity - m :] = new
            self.count[i] = min(self.capacity, int(self.count[i]) + m)

    def valid(self, i: int) -> torch.Tensor:
        """Row ``i``'s states, oldest first."""
        return self.states[i, self.capacity - int(self.count[i]) :]

    def latest(self, rows: torch.Tensor, k: int) -> GeneticMemory:
        """The newest ``min(k, count)`` states of each of ``rows``, as a new memory whose
        capacity is ``k``."""
        rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1)
        return self._wrap(self.states[rows, -k:].clone(), self.count[rows].clamp_max(k), self._sources)

    def random_order(self, rows: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[len(rows), capacity]`` slot indices per row: its valid slots in a random
        order first, then the empty slots."""
        rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1).to(self.device)
        cap = self.capacity
        keys = devices.rand((len(rows), cap), generator=generator, device=self.device)
        keys[torch.arange(cap, device=self.device) < (cap - self.count[rows])[:, None]] = 2.0  # empty slots sort last
        return keys.argsort(1)

    def sample(self, rows: torch.Tensor, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``[len(rows), batch, obs_dim]`` states drawn without replacement from each row's
        valid states (with replacement where a row holds fewer than ``batch``). Rows must
        not be empty."""
        rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1).to(self.device)
        count = self.count[rows]
        if (count == 0).any():
            raise ValueError("cannot sample from an empty genetic memory row")
        cap = self.capacity
        pick = self.random_order(rows, generator)[:, :batch]
        short = pick < (cap - count)[:, None]
        if short.any():
            draws = devices.randint(2**31 - 1, pick.shape, generator=generator, device=self.device)
            fill = cap - 1 - (draws % count[:, None])
            pick = torch.where(short, fill, pick)
        return self.states[rows[:, None], pick]
