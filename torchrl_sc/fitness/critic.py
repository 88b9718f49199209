"""Critic-based surrogate fitness (Wang et al., 2022, Eq. 5 and Algorithm 1).

``f_i = 1/k * sum_j Q(s_j, mu_i(s_j))`` over the ``k`` *latest* states of the replay buffer
(the evaluation memory, Section 4.3), with the critic's current weights.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.kernels import _ACT_NAMES, MLPKernel
from torchrl_sc.native import bias_elu_, bias_elu_linear, first_layer
from torchrl_sc.population import Population

__all__ = ["CriticFitness", "latest_indices", "shared_prefix_forward"]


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


class CriticFitness(nn.Module):
    """Surrogate fitness of a population from the RL critic (Eq. 5, Alg. 1).

    Each individual acts on the same ``k`` latest replay states; its fitness is the mean of
    the critic's value of those state-action pairs. Computed without gradients, with the
    critic's current weights, in chunks of ``chunk_size`` states so that memory stays
    bounded for any ``k``; all individuals are evaluated together in each chunk (one
    batched actor call, one critic call). Critics on ``(observation, action)`` that
    :class:`~torchrl_sc.kernels.MLPKernel` runs (both critics of
    :func:`~torchrl_sc.agents.ddpg.make_critic`) go through :func:`shared_prefix_forward`:
    what depends on the states alone is computed once per chunk for all individuals (the
    first layer's state part; for the authors' two-stream critic the state stream and its
    part of the hidden layer's product), the actions' part of the first layer is folded
    into its activation pass, the last hidden layer (with its LayerNorm) and the
    one-output layer are one pass, and the actors run as one native call
    (:mod:`torchrl_sc.native`, with PyTorch fallbacks); other critics run as modules.

    Args:
        critic: a TensorDict module reading ``observation`` and ``action`` and writing
            ``state_action_value`` (e.g. the DDPG critic), or a sequence of such critics
            (TD3's twins).
        replay_buffer: a TorchRL replay buffer whose storage holds ``observation`` entries
            (written round-robin); may be given later per call.

    Keyword Args:
        k: evaluation-memory size (Section 5.2: 50,000); fewer when the buffer holds fewer.
        chunk_size: states per chunk (each chunk runs ``n * chunk_size`` critic rows).
            Default (``None``): 128 in float32, which keeps the activations (``n * 128 x
            400`` floats) in the 2 MB per-core L2 of the reference machine (with 4,096 the
            element-wise layers ran from DRAM and the call was 25-30% slower); 512 in
            bfloat16, where the matmuls are 4-8x faster and the per-chunk work around them
            (the actors, small products) is amortised over more states: 1.3-1.5x faster
            than 128 there (``docs/performance.md``).
        twin_reduce: how several critics are combined per state: ``"min"`` (TD3's
            pessimistic target, the default) or ``"mean"``.
        dtype: compute dtype of the critic's wide layers (e.g. ``torch.bfloat16``: the
            weights after the first layer cast once per call, those matmuls and the hidden
            activations in that dtype; the actors and the critic's first layer, whose
            input is only ``obs + act`` wide, stay float32 and write their activations in
            ``dtype``; LayerNorm, ELU and the output layer accumulate in float32; autocast
            for critics that run as modules); ``None`` keeps the critic's.

    Examples:
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(4, 2), 3)
        >>> surrogate = CriticFitness(make_critic(4, 2), k=100)
        >>> surrogate(pop, states=torch.randn(50, 4)).shape
        torch.Size([3])
    """

    @dataclass
    class _AcceptedKeys:
        """Renamable keys (see :meth:`set_keys`)."""

        observation: str = "observation"
        action: str = "action"
        state_action_value: str = "state_action_value"

    def __init__(
        self,
        critic: nn.Module | Sequence[nn.Module],
        replay_buffer=None,
        *,
        k: int = TABLE2.eval_memory_k,
        chunk_size: int | None = None,
        twin_reduce: Literal["min", "mean"] = "min",
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"k must be an integer >= 1, got {k!r}")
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
        self.tensor_keys = self._AcceptedKeys()

    def set_keys(self, **kwargs: str) -> CriticFitness:
        """Rename the keys read from the buffer and the critic (TorchRL convention)."""
        for key, value in kwargs.items():
            if not hasattr(self.tensor_keys, key):
                raise ValueError(f"{key} is not an accepted key; accepted: observation, action, state_action_value")
            setattr(self.tensor_keys, key, value)
        return self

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
        column = _storage_column(storage, self.tensor_keys.observation)
        return column[index]

    # ------------------------------------------------------------------ surrogate fitness
    @torch.no_grad()
    def forward(
        self,
        population: Population,
        states: torch.Tensor | None = None,
        replay_buffer=None,
    ) -> torch.Tensor:
        """Surrogate fitness ``[n]`` of ``population`` (Eq. 5).

        Args:
            population: the actors.
            states: evaluation states ``[k, obs]`` (default: :meth:`evaluation_memory`).
            replay_buffer: overrides the buffer given at construction.
        """
        if states is None:
            states = self.evaluation_memory(replay_buffer)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"states must be a non-empty [k, obs] tensor, got {tuple(states.shape)}")
        kernels = self._kernels()
        if kernels is not None:
            return self._forward_kernels(population, states, kernels)
        return self._forward_modules(population, states)

    def _kernels(self) -> list[tuple[MLPKernel, list[torch.Tensor]]] | None:
        """Each critic's :class:`~torchrl_sc.kernels.MLPKernel` with its current weights,
        or ``None`` if one of them is not a supported MLP on ``(observation, action)``."""
        out = []
        keys = self.tensor_keys
        for critic in self.critics:
            network = getattr(critic, "network", critic)  # BoundCritic: a row of stacked params
            kernel = MLPKernel.from_module(network)
            if kernel is None or list(getattr(network, "in_keys", [])) != [keys.observation, keys.action]:
                return None
            if list(getattr(network, "out_keys", [])) != [keys.state_action_value]:
                return None
            params = critic.params if network is not critic else TensorDict.from_module(critic)
            out.append((kernel, [w.detach() if w is not None else None for w in kernel.weights(params)]))
        return out

    def _forward_kernels(self, population: Population, states: torch.Tensor, kernels) -> torch.Tensor:
        n = len(population)
        total = torch.zeros(n, dtype=torch.float64)
        kernels = [(k, k.compute_weights(ws, self.dtype)) for k, ws in kernels]  # the wide layers in dtype, once
        workspaces: list[dict] = [{} for _ in kernels]  # activation buffers reused across chunks
        # the actors' parameters looked up once per call, not once per chunk: 24% of the
        # actors' per-chunk cost at n = 10 (docs/performance.md)
        policy = population.batched_policy()
        for start in range(0, states.shape[0], self.chunk_size):
            obs = states[start : start + self.chunk_size]
            actions = policy(obs.expand(n, *obs.shape))  # [n, c, act]
            values = [shared_prefix_forward(k, ws, obs, actions, workspace=w) for (k, ws), w in zip(kernels, workspaces)]
            value = values[0] if len(values) == 1 else (
                torch.stack(values).amin(0) if self.twin_reduce == "min" else torch.stack(values).mean(0)
            )
            total += value.reshape(n, -1).sum(1, dtype=torch.float64)
        return (total / states.shape[0]).to(torch.float32)

    def _forward_modules(self, population: Population, states: torch.Tensor) -> torch.Tensor:
        n = len(population)
        keys = self.tensor_keys
        total = torch.zeros(n, dtype=torch.float64)
        ctx = torch.autocast("cpu", dtype=self.dtype) if self.dtype is not None else contextlib.nullcontext()
        policy = population.batched_policy()  # built once per call, as in _forward_kernels
        with ctx:
            for start in range(0, states.shape[0], self.chunk_size):
                obs = states[start : start + self.chunk_size]
                actions = policy(obs.expand(n, *obs.shape))  # [n, c, act]
                td = TensorDict(
                    {keys.observation: obs.expand(n, *obs.shape), keys.action: actions},
                    batch_size=[n, obs.shape[0]],
                )
                values = torch.stack([critic(td.clone(False)).get(keys.state_action_value) for critic in self.critics], 0)
                values = values.amin(0) if self.twin_reduce == "min" else values.mean(0)
                total += values.reshape(n, -1).sum(1, dtype=torch.float64)
        return (total / states.shape[0]).to(torch.float32)


def shared_prefix_forward(
    kernel: MLPKernel, weights: list[torch.Tensor | None], shared: torch.Tensor, per: torch.Tensor, *,
    workspace: dict | None = None,
) -> torch.Tensor:
    """An :class:`~torchrl_sc.kernels.MLPKernel` network's output for the inputs
    ``cat([shared, per[i]], -1)`` of ``m`` groups at once, with what depends on ``shared``
    alone computed once: ``shared`` ``[B, s]`` (the evaluation states, the same for every
    actor), ``per`` ``[m, B, p]`` (each actor's actions). Returns ``[m, B, out]``; no
    autograd (the surrogate's critic pass).

    Shared: the first layer's product with ``shared`` (plus bias), whose actions' part is
    folded into the activation pass (:func:`~torchrl_sc.native.first_layer`); for a
    two-stream first layer (the authors' critic) the whole state stream *and its part of
    the next layer's product*, so the wide hidden product multiplies only the action
    stream's columns (200 of the authors' critic's 400: half its FLOPs).

    Mixed precision: the first layer runs in its weights' dtype and writes its activations
    in the second layer's weight dtype; from there each layer runs in its weights' dtype
    (:meth:`~torchrl_sc.kernels.MLPKernel.compute_weights` casts the wide layers), the
    LayerNorms and the last pass in float32.

    Args:
        kernel, weights: the network (:meth:`~torchrl_sc.kernels.MLPKernel.weights`,
            unstacked).
        shared, per: as above.

    Keyword Args:
        workspace: a dict kept by the caller across calls of the same shapes: the
            activations are written into buffers allocated once (fresh multi-MB tensors per
            call cost page faults that made the element-wise layers ~2x slower on the
            reference machine). The result may be one of them: use it before the next call.

    When the network ends in ``[LayerNorm ->] ELU -> Linear(., 1)`` (both critics) the last
    two layers are one native pass (:func:`~torchrl_sc.native.bias_elu_linear`). The output
    is float32 for any compute dtype.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> critic = make_critic(4, 2)
        >>> kernel = MLPKernel.from_module(critic)
        >>> weights = kernel.weights(TensorDict.from_module(critic).detach())
        >>> obs, actions = torch.randn(5, 4), torch.randn(3, 5, 2)
        >>> q = shared_prefix_forward(kernel, weights, obs, actions)
        >>> torch.allclose(q[1], critic.module(obs, actions[1]), atol=1e-5)
        True
    """
    layers, n = kernel.layers, len(kernel.layers)
    w0, b0, w0b, b0b, gamma0, beta0 = kernel.layer_weights(weights, 0)
    if w0.ndim != 2:
        raise ValueError("shared_prefix_forward needs unstacked weights")
    ws = workspace if workspace is not None else {}

    def buffer(name: str, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        key = (name, shape, dtype)
        buf = ws.get(key)
        if buf is None:
            buf = ws[key] = torch.empty(shape, dtype=dtype)
        return buf

    split = shared.shape[-1]
    m, rows = per.shape[0], per.shape[1]
    per = per.reshape(m * rows, -1)
    hidden = kernel.layer_weights(weights, 1)[0].dtype if n > 1 else w0.dtype  # the dtype of the layer reading them
    first = layers[0]
    with torch.no_grad():
        if w0b is not None:  # the state stream once, the action stream per row
            if w0.shape[-1] != split:
                raise ValueError(f"shared must hold the state stream's {w0.shape[-1]} columns, got {split}")
            hs = torch.addmm(b0, shared, w0.t()) if b0 is not None else shared @ w0.t()
            _activate_(first.act, hs)
            base = (b0b if b0b is not None else w0b.new_zeros(w0b.shape[0])).reshape(1, -1)
            h = buffer("z0", (m * rows, w0b.shape[0]), hidden)
            first_layer(base, per, w0b, _ACT_NAMES[first.act], h)
        else:
            base = torch.addmm(b0, shared, w0[:, :split].t()) if b0 is not None else shared @ w0[:, :split].t()
            h = buffer("z0", (m * rows, w0.shape[0]), hidden if first.norm is None else torch.float32)
            first_layer(base, per, w0[:, split:], None if first.norm else _ACT_NAMES[first.act], h)
            if first.norm is not None:
                h = _norm_act_(h, None, (gamma0, beta0, first.norm[2]), first.act, buffer("elu0", h.shape, h.dtype))
                h = h.to(hidden)
        w_last, b_last = kernel.layer_weights(weights, n - 1)[:2]
        fuse_last = layers[-1].act is None and layers[-1].norm is None and w_last.shape[0] == 1
        for i in range(1, n):
            layer = layers[i]
            w, b, _, _, gamma, beta = kernel.layer_weights(weights, i)
            norm = None if layer.norm is None else (gamma, beta, layer.norm[2])
            if i == 1 and w0b is not None:  # the state stream's part of this product, once per state
                k = w0.shape[0]
                b = (torch.addmm(b, hs.to(w.dtype), w[:, :k].t()) if b is not None else hs.to(w.dtype) @ w[:, :k].t()).float()
                w = w[:, k:]
            out = buffer(f"z{i}", (m * rows, w.shape[0]), h.dtype)
            torch.mm(h, w.t(), out=out)
            if fuse_last and i == n - 2 and layer.act is nn.ELU:
                # the last hidden layer and the one-output layer (Q): bias [+ LayerNorm] + ELU
                # + dot in one read of the activations, the output in float32
                return bias_elu_linear(out, b, w_last, b_last, layer_norm=norm).view(m, rows, 1)
            h = _norm_act_(out, b, norm, layer.act, buffer("elu", tuple(out.shape), out.dtype))
    return h.view(m, rows, -1).float()


def _activate_(act: type | None, h: torch.Tensor) -> None:
    """Apply an activation in place."""
    if act is nn.ELU:
        bias_elu_(h, None)
    elif act is nn.Tanh:
        h.tanh_()
    elif act is nn.ReLU:
        h.relu_()


def _norm_act_(
    z: torch.Tensor, bias: torch.Tensor | None, norm: tuple | None, act: type | None, scratch: torch.Tensor
) -> torch.Tensor:
    """``act(norm(z + bias))`` for :func:`shared_prefix_forward`'s hidden
    layers, in place on ``z`` [rows, C] where it can; ``bias`` is ``[C]`` or ``[P, C]``
    repeated over groups of ``P`` rows; ``norm``: ``(weight, bias, eps)`` or ``None``.
    ``scratch``: a buffer like ``z`` for :func:`~torchrl_sc.native.bias_elu_`'s fallback."""
    grouped = z if bias is None or bias.ndim == 1 else z.view(-1, *bias.shape)
    bias = None if bias is None else bias.to(z.dtype)
    if norm is None and act is nn.ELU:  # bias + ELU in one pass
        bias_elu_(grouped, bias, scratch=scratch.view(grouped.shape))
        return z
    if bias is not None:
        grouped.add_(bias)
    if norm is not None:
        z = torch.nn.functional.layer_norm(z, z.shape[-1:], norm[0].to(z.dtype), norm[1].to(z.dtype), norm[2])
    _activate_(act, z)
    return z


def _storage_column(storage, key: str) -> torch.Tensor:
    """One column of a TorchRL tensor storage, without materialising the other keys."""
    data = getattr(storage, "_storage", None)
    if isinstance(data, TensorDictBase):
        return data.get(key)
    # Generic fallback (other storages): index the whole storage.
    return storage[: len(storage)].get(key)
