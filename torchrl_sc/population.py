"""A population of actors stored as one stacked-parameter TensorDict.

The genetic population of ERL / PDERL / CEM-RL is ``n`` actors of identical architecture.
Instead of ``n`` modules, :class:`Population` keeps

* ``params``: one :class:`~tensordict.TensorDict` with batch size ``[n]`` whose leaves are
  the stacked parameters (and buffers) of all individuals, and
* ``template``: a stateless copy of the architecture on the ``meta`` device,

and evaluates every individual in one :func:`torch.vmap` call over the stacked parameters
(the tensordict "model ensembling" pattern, also used by TorchRL's ``_vmap_func``), for any
actor architecture. An optional backend may register a faster forward for the
architectures it covers (:mod:`torchrl_sc.backends`, slot ``"population"``; the library's
is :mod:`torchrl_sc.fast`). Evolution operators work on ``params`` (or on its flat-vector
view) as batched tensors.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_sc import backends
from torchrl_sc.actors import make_actor, make_actor_net
from torchrl_sc.architecture import actor_keys, as_net
from torchrl_sc.devices import check_init_generator, drawing_from
from torchrl_sc.memory import GeneticMemory

__all__ = ["GeneticMemory", "Population", "make_actor", "make_actor_net"]


class Population:
    """``n`` actors of one architecture as stacked parameters and a stateless template.

    Args:
        template: the architecture, an :class:`~torch.nn.Module` mapping observations to
            actions (or a :class:`~tensordict.nn.TensorDictModule` wrapping one; its keys
            are reused by :meth:`individual`). Its own weights are not used.
        params: stacked parameters, a TensorDict of batch size ``[n]`` whose structure is
            ``TensorDict.from_module(template)``.

    Use :meth:`from_factory` to build a freshly initialised population.

    Examples:
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), n=4)
        >>> pop(torch.zeros(11)).shape              # shared observation
        torch.Size([4, 3])
        >>> pop(torch.zeros(4, 7, 11)).shape        # one batch of observations per individual
        torch.Size([4, 7, 3])
        >>> pop.flat().shape[0], pop.to("cpu").device
        (4, device(type='cpu'))
    """

    def __init__(self, template: nn.Module, params: TensorDictBase) -> None:
        if params.batch_dims != 1:
            raise ValueError(f"params must have batch size [n], got {tuple(params.batch_size)}")
        if params.batch_size[0] < 1:
            raise ValueError("params must hold at least one individual (n >= 1)")
        self._wrapper = template if isinstance(template, TensorDictModule) else None
        net = copy.deepcopy(as_net(template))
        reference = TensorDict.from_module(net)
        expected = set(reference.keys(True, True))
        got = set(params.keys(True, True))
        if expected != got:
            raise ValueError(
                f"params keys {sorted(map(str, got))} do not match the template's {sorted(map(str, expected))}"
            )
        for key in expected:
            if params.get(key).shape[1:] != reference.get(key).shape:
                raise ValueError(
                    f"params[{key!r}] has per-individual shape {tuple(params.get(key).shape[1:])}, "
                    f"the template's is {tuple(reference.get(key).shape)} (they do not match)"
                )
        TensorDict.from_module(net).data.to("meta").to_module(net)
        self.template = net
        self.params = params.detach()
        self.memory: GeneticMemory | None = None
        self._vmapped_shared = torch.vmap(self._call, (0, None))
        self._vmapped_each = torch.vmap(self._call, (0, 0))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_factory(
        cls,
        factory: Callable[[], nn.Module],
        n: int,
        *,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> Population:
        """Build ``n`` independently initialised individuals from ``factory()``.

        Args:
            factory: returns a freshly initialised actor module each call.
            n: population size, ``n >= 1``.

        Keyword Args:
            device: where the stacked parameters live (default: where ``factory`` puts
                them); initialised there, then moved: a seed gives the same weights anywhere.
            generator: a CPU :class:`torch.Generator` the initial weights are drawn from
                (:func:`~torchrl_sc.devices.drawing_from`; default: torch's global RNG).

        Examples:
            >>> g = torch.Generator().manual_seed(0)
            >>> pop = Population.from_factory(lambda: make_actor(4, 2), 3, generator=g)
            >>> again = Population.from_factory(lambda: make_actor(4, 2), 3, generator=torch.Generator().manual_seed(0))
            >>> (pop.flat() == again.flat()).all().item(), len(pop)
            (True, 3)
        """
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        check_init_generator(generator)
        with drawing_from(generator):
            population = cls.from_modules(*[factory() for _ in range(n)])
        return population.to(device) if device is not None else population

    @classmethod
    def from_modules(cls, *modules: nn.Module) -> Population:
        """Stack the parameters of existing modules (all of one architecture)."""
        if not modules:
            raise ValueError("from_modules needs at least one module")
        params = TensorDict.from_modules(*[as_net(m) for m in modules]).data.clone()
        return cls(modules[0], params)

    # ------------------------------------------------------------------ basic protocol
    def __len__(self) -> int:
        return self.params.batch_size[0]

    @property
    def io_keys(self) -> tuple[str, str]:
        """``(observation_key, action_key)`` that :meth:`individual` reads and writes (a bare
        network template: ``"observation"``, ``"action"``).

        Examples:
            >>> Population.from_factory(lambda: make_actor(4, 2), 2).io_keys
            ('observation', 'action')
        """
        return actor_keys(self._wrapper)

    def __repr__(self) -> str:
        return f"Population(n={len(self)}, template={type(self.template).__name__}, device={self.device}, backend={self.backend!r})"

    @property
    def device(self) -> torch.device:
        """Where the stacked parameters live (that of the first leaf)."""
        return next(iter(self.params.values(True, True))).device

    def to(self, device: torch.device | str) -> Population:
        """Move the parameters and genetic memory to ``device`` (in place); returns ``self``."""
        self.params = self.params.to(device)
        if self.memory is not None:
            self.memory.to(device)
        return self

    def clone(self) -> Population:
        """A deep copy (parameters and genetic memory copied, template shared)."""
        return self._new(self.params.clone(), None if self.memory is None else self.memory.clone())

    def _new(self, params: TensorDictBase, memory: GeneticMemory | None = None) -> Population:
        out = Population.__new__(Population)
        out._wrapper = self._wrapper
        out.template = self.template
        out.params = params
        out.memory = memory
        out._vmapped_shared = torch.vmap(out._call, (0, None))
        out._vmapped_each = torch.vmap(out._call, (0, 0))
        return out

    def with_params(self, params: TensorDictBase) -> Population:
        """A population of this architecture holding ``params`` (a TensorDict ``[m]`` with
        the structure of :attr:`params`; not copied; no genetic memory).

        Examples:
            >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=4)
            >>> len(pop.with_params(pop.params[:2]))
            2
        """
        if params.batch_dims != 1 or set(params.keys(True, True)) != set(self.params.keys(True, True)):
            raise ValueError("params: must be a TensorDict [m] with the keys of this population's params")
        return self._new(params)

    def __getitem__(self, index: int | slice | Sequence[int] | torch.Tensor) -> Population:
        """Index selection: a new population holding a copy of the selected rows."""
        if isinstance(index, int):
            index = [index]
        memory = None if self.memory is None else self.memory[index]
        return self._new(self.params[index].clone(), memory)

    def replace(
        self,
        index: int | Sequence[int] | torch.Tensor,
        source: Population | nn.Module | TensorDictBase,
    ) -> None:
        """Overwrite individuals in place.

        Args:
            index: slot(s) to overwrite.
            source: a :class:`Population` with as many individuals as ``index`` (or one,
                broadcast), a module of the template's architecture (e.g. the RL actor), or
                a parameter TensorDict (batched like ``index`` or unbatched).
        """
        idx = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        source_memory = None
        if isinstance(source, Population):
            new = source.params
            source_memory = source.memory
        elif isinstance(source, nn.Module):
            new = TensorDict.from_module(as_net(source)).data
            if self.memory is not None:
                source_memory = self.memory.source_of(source)
        else:
            new = source
        if new.batch_dims == 0 or (new.batch_size[0] == 1 and len(idx) > 1):
            new = new.expand(len(idx))
        self.params[idx] = new.detach().to(self.device)
        if self.memory is not None:
            self.memory.assign(idx, source_memory)

    def assign(self, other: Population) -> None:
        """Make this population (in place) a copy of ``other`` (same size): parameters and,
        when both have one, genetic memory."""
        if len(other) != len(self):
            raise ValueError(f"assign needs a population of {len(self)} individuals, got {len(other)}")
        self.params.update_(other.params)
        if self.memory is not None:
            self.memory.assign(torch.arange(len(self)), other.memory)

    def cat(self, other: Population) -> Population:
        """A new population: ``self`` followed by ``other``."""
        memory = None
        if self.memory is not None:
            memory = self.memory.cat(other.memory if other.memory is not None else self.memory.empty(len(other)))
        return self._new(torch.cat([self.params, other.params], 0), memory)

    # ------------------------------------------------------------------ flat views
    def flat(self) -> torch.Tensor:
        """Each individual's parameters as one flat vector: a ``[n, num_params]`` tensor.

        The order is that of ``params.keys(True, True)`` (sorted, deterministic). This is a
        copy; write it back with :meth:`set_flat`.
        """
        leaves = [v.reshape(len(self), -1) for v in self._leaves()]
        return torch.cat(leaves, -1)

    def set_flat(self, flat: torch.Tensor, index: Sequence[int] | torch.Tensor | None = None) -> None:
        """Write flat vectors (``[n, num_params]`` or ``[len(index), num_params]``) back."""
        rows = torch.arange(len(self)) if index is None else torch.as_tensor(index).reshape(-1)
        if flat.shape != (len(rows), self.num_params):
            raise ValueError(f"flat must have shape ({len(rows)}, {self.num_params}), got {tuple(flat.shape)}")
        offset = 0
        for key in self._leaf_keys():
            leaf = self.params.get(key)
            size = leaf[0].numel()
            leaf[rows] = flat[:, offset : offset + size].reshape(len(rows), *leaf.shape[1:]).to(leaf.device, leaf.dtype)
            offset += size

    @property
    def num_params(self) -> int:
        """Number of parameters (and buffers) of one individual."""
        return sum(v[0].numel() for v in self._leaves())

    def parameter_keys(self, *module_types: type[nn.Module]) -> list[tuple[str, ...]]:
        """Keys (in :attr:`params`) of the parameters that belong to modules of the given
        types (all parameters when no type is given), sorted like :meth:`flat`.

        Examples:
            >>> pop = Population.from_factory(lambda: make_actor(3, 1, layer_norm=True), n=2)
            >>> len(pop.parameter_keys()), len(pop.parameter_keys(torch.nn.Linear))
            (10, 6)
        """
        if not module_types:
            return [k if isinstance(k, tuple) else (k,) for k in self._leaf_keys()]
        keys = set()
        for name, module in self.template.named_modules():
            if isinstance(module, module_types):
                prefix = tuple(name.split(".")) if name else ()
                keys.update((*prefix, leaf) for leaf, _ in module.named_parameters(recurse=False))
        return sorted(keys, key=str)

    def _leaf_keys(self) -> list:
        return sorted(self.params.keys(True, True), key=str)

    def _leaves(self) -> list[torch.Tensor]:
        return [self.params.get(k) for k in self._leaf_keys()]

    @property
    def backend(self) -> str:
        """``"fast"`` when the forward runs the fast backend's batched matmuls for this
        architecture, else ``"core"`` (``torch.vmap``); it follows the process's backend
        (:mod:`torchrl_sc.backends`)."""
        fast = backends.registered("population")
        covers = getattr(fast, "covers", None)
        return "fast" if fast is not None and (covers is None or covers(self.template)) else "core"

    # ------------------------------------------------------------------ forward
    def _call(self, params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
        with params.to_module(self.template):
            return self.template(obs)

    def apply(self, params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
        """Differentiable forward of stacked ``params`` ``[m]`` (not necessarily this
        population's) on per-individual observations ``[m, ..., obs_dim]``: the batched
        operators (distillation, CEM-RL actor steps) train through it."""
        fast = backends.registered("population")
        out = fast.forward(self.template, params, obs, per_individual=True) if fast is not None else None
        return out if out is not None else self._vmapped_each(params, obs)

    @torch.no_grad()
    def forward(
        self,
        obs: torch.Tensor,
        index: Sequence[int] | torch.Tensor | None = None,
        *,
        per_individual: bool | None = None,
    ) -> torch.Tensor:
        """Actions of every individual (or of ``index``) in one vmapped call (or the
        registered backend's forward).

        Args:
            obs: ``[m, ..., obs_dim]`` with one leading entry per (selected) individual
                (recognised when ``obs.ndim >= 2`` and ``obs.shape[0] == m``), otherwise
                ``[..., obs_dim]`` observations shared by all individuals.
            index: individuals to run (default all); their parameters are gathered first.

        Keyword Args:
            per_individual: force (``True``) or forbid (``False``) reading the leading dim of
                ``obs`` as one entry per individual; ``None`` infers it from the shape.

        Returns:
            ``[m, ..., action_dim]`` actions, ``m = len(index)`` or ``n``.
        """
        params = self.params if index is None else self.params[torch.as_tensor(index)]
        m = params.batch_size[0]
        if per_individual is None:
            per_individual = obs.ndim >= 2 and obs.shape[0] == m
        if per_individual and obs.shape[0] != m:
            raise ValueError(f"obs has leading dim {obs.shape[0]}, expected one entry per individual ({m})")
        fast = backends.registered("population")
        out = fast.forward(self.template, params, obs, per_individual=per_individual) if fast is not None else None
        if out is not None:
            return out
        if per_individual:
            return self._vmapped_each(params, obs)
        return self._vmapped_shared(params, obs)

    __call__ = forward

    def batched_policy(
        self, index: Sequence[int] | torch.Tensor | None = None
    ) -> Callable[[torch.Tensor], torch.Tensor]:
        """A no-grad function ``obs [m, ..., obs_dim] -> actions [m, ..., action_dim]``
        (one entry of ``obs`` per individual) with the parameters looked up once, for a
        loop that calls the same population at every env step (population evaluation).
        Same operations, so the same results, as ``self(obs, index,
        per_individual=True)``.

        Args:
            index: individuals, one per row of ``obs`` (repeats allowed; default all,
                ``m = n``). Their parameters are gathered (copied) here, so later changes
                to this population are not seen. Without ``index`` the policy reads the
                population's parameter tensors themselves. Either way, build a new policy
                after the population changes.

        Examples:
            >>> pop = Population.from_factory(lambda: make_actor(11, 3), n=4)
            >>> policy = pop.batched_policy()
            >>> obs = torch.randn(4, 11)
            >>> torch.equal(policy(obs), pop(obs, per_individual=True))
            True
        """
        params = self.params if index is None else self.params[torch.as_tensor(index)]
        fast = backends.registered("population")
        forward = fast.policy(self.template, params) if fast is not None else None
        if forward is None:
            vmapped = self._vmapped_each

            def forward(obs: torch.Tensor) -> torch.Tensor:
                return vmapped(params, obs)

        def policy(obs: torch.Tensor) -> torch.Tensor:
            with torch.no_grad():
                return forward(obs)

        return policy

    # ------------------------------------------------------------------ export
    def individual(self, i: int) -> nn.Module:
        """Individual ``i`` as an ordinary module (a TorchRL actor if the template was one).

        The module owns a copy of the parameters: changing it does not change the
        population.
        """
        if not 0 <= i < len(self):
            raise IndexError(f"individual index must be in [0, {len(self)}), got {i}")
        net = _rebuild_parameters(copy.deepcopy(self.template), self.params[i])
        if self._wrapper is not None:
            return TensorDictModule(net, in_keys=self._wrapper.in_keys, out_keys=self._wrapper.out_keys)
        return net

    def state_dict(self) -> dict:
        return {"params": self.params.clone()}

    def load_state_dict(self, state_dict: dict) -> None:
        params = state_dict["params"]
        if not isinstance(params, TensorDictBase):  # a checkpoint's plain nested dict
            params = TensorDict(params, batch_size=self.params.batch_size[:1])
        if params.batch_size != self.params.batch_size:
            raise ValueError(f"state_dict population size {params.batch_size[0]} != {len(self)}")
        self.params.update_(params)


def _rebuild_parameters(net: nn.Module, params: TensorDictBase) -> nn.Module:
    """Copy ``params`` into ``net`` as real :class:`~torch.nn.Parameter` objects."""
    for key, value in params.items(True, True):
        key = key if isinstance(key, tuple) else (key,)
        owner = net
        for part in key[:-1]:
            owner = getattr(owner, part)
        name = key[-1]
        if name in owner._buffers:
            owner._buffers[name] = value.detach().clone()
        else:
            owner._parameters[name] = nn.Parameter(value.detach().clone())
    return net
