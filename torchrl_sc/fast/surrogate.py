"""The surrogate's hand path: :class:`~torchrl_sc.fitness.critic.CriticFitness` for critics
that :class:`~torchrl_sc.fast.kernel.MLPKernel` runs (both critics of
:func:`~torchrl_sc.agents.ddpg.make_critic`), registered by :func:`torchrl_sc.fast.enable`
in the ``"critic_fitness"`` slot (:func:`kernel_fitness`).

What depends on the states alone is computed once per chunk for all individuals
(:func:`shared_prefix_forward`: the first layer's state part; for the authors' two-stream
critic the state stream and its part of the hidden layer's product), the actions' part of
the first layer is folded into its activation pass, the last hidden layer (with its
LayerNorm) and the one-output layer are one pass, and the actors run through the
population's batched policy; the element-wise passes are native kernels when those are
turned on (:mod:`torchrl_sc.fast.native`). Other critics, or renamed keys the kernels do
not follow, keep the core's module path with a one-time INFO line. Tested equal to the core's
fitness and ranking (``tests/test_fast_paths.py``, ``tests/test_critic_arch.py``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sc.fast._warn import info_once
from torchrl_sc.fast.kernel import ACT_NAMES, MLPKernel
from torchrl_sc.fast.native import bias_elu_, bias_elu_linear, first_layer

__all__ = ["critic_kernels", "kernel_fitness", "shared_prefix_forward"]


def critic_kernels(fitness) -> list[tuple[MLPKernel, list[torch.Tensor]]] | None:
    """Each of ``fitness``'s critics' :class:`~torchrl_sc.fast.kernel.MLPKernel` with
    its current weights, or ``None`` if one of them is not a supported MLP on
    ``(observation, action)`` (with ``fitness``'s keys)."""
    out = []
    keys = fitness.tensor_keys
    for critic in fitness.critics:
        network = getattr(critic, "network", critic)  # BoundCritic: a row of stacked params
        kernel = MLPKernel.from_module(network)
        if kernel is None or list(getattr(network, "in_keys", [])) != [keys.observation, keys.action]:
            return None
        if list(getattr(network, "out_keys", [])) != [keys.state_action_value]:
            return None
        params = critic.params if network is not critic else TensorDict.from_module(critic)
        out.append((kernel, [w.detach() if w is not None else None for w in kernel.weights(params)]))
    return out


def kernel_fitness(fitness, population, states: torch.Tensor) -> torch.Tensor | None:
    """:meth:`~torchrl_sc.fitness.critic.CriticFitness.evaluate` through the kernels, or
    ``None`` (after a one-time warning) when a critic is not covered."""
    kernels = critic_kernels(fitness)
    if kernels is None:
        info_once(
            "torchrl_sc.fast: the surrogate's kernel path does not cover this critic (not a Linear / LayerNorm / "
            "ELU-ReLU-Tanh MLP or TwoStreamCritic on (observation, action), or renamed keys); CriticFitness runs "
            "its module path",
        )
        return None
    if states.device.type != "cpu":
        info_once(
            "torchrl_sc.fast: the surrogate's kernel path runs on CPU only; CriticFitness runs its module path",
        )
        return None
    n = len(population)
    total = torch.zeros(n, dtype=torch.float64)
    kernels = [(k, k.compute_weights(ws, fitness.dtype)) for k, ws in kernels]  # the wide layers in dtype, once
    workspaces: list[dict] = [{} for _ in kernels]  # activation buffers reused across chunks
    policy = population.batched_policy()  # the actors' parameters looked up once per call
    for start in range(0, states.shape[0], fitness.chunk_size):
        obs = states[start : start + fitness.chunk_size]
        actions = policy(obs.expand(n, *obs.shape))  # [n, c, act]
        values = [shared_prefix_forward(k, ws, obs, actions, workspace=w) for (k, ws), w in zip(kernels, workspaces)]
        value = (
            values[0]
            if len(values) == 1
            else (torch.stack(values).amin(0) if fitness.twin_reduce == "min" else torch.stack(values).mean(0))
        )
        total += value.reshape(n, -1).sum(1, dtype=torch.float64)
    return (total / states.shape[0]).to(torch.float32)


def shared_prefix_forward(
    kernel: MLPKernel,
    weights: list[torch.Tensor | None],
    shared: torch.Tensor,
    per: torch.Tensor,
    *,
    workspace: dict | None = None,
) -> torch.Tensor:
    """An :class:`~torchrl_sc.fast.kernel.MLPKernel` network's output for the inputs
    ``cat([shared, per[i]], -1)`` of ``m`` groups at once, with what depends on ``shared``
    alone computed once: ``shared`` ``[B, s]`` (the evaluation states, the same for every
    actor), ``per`` ``[m, B, p]`` (each actor's actions). Returns ``[m, B, out]``; no
    autograd (the surrogate's critic pass).

    Shared: the first layer's product with ``shared`` (plus bias), whose actions' part is
    folded into the activation pass (:func:`~torchrl_sc.fast.native.first_layer`); for a
    two-stream first layer (the authors' critic) the whole state stream *and its part of
    the next layer's product*, so the wide hidden product multiplies only the action
    stream's columns (200 of the authors' critic's 400: half its FLOPs).

    Mixed precision: the first layer runs in its weights' dtype and writes its activations
    in the second layer's weight dtype; from there each layer runs in its weights' dtype
    (:meth:`~torchrl_sc.fast.kernel.MLPKernel.compute_weights` casts the wide layers), the
    LayerNorms and the last pass in float32.

    Args:
        kernel, weights: the network (:meth:`~torchrl_sc.fast.kernel.MLPKernel.weights`,
            unstacked).
        shared, per: as above.

    Keyword Args:
        workspace: a dict kept by the caller across calls of the same shapes: the
            activations are written into buffers allocated once (fresh multi-MB tensors per
            call cost page faults). The result may be one of them: use it before the next
            call.

    When the network ends in ``[LayerNorm ->] ELU -> Linear(., 1)`` (both critics) the last
    two layers are one native pass (:func:`~torchrl_sc.fast.native.bias_elu_linear`). The output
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
            first_layer(base, per, w0b, ACT_NAMES[first.act], h)
        else:
            base = torch.addmm(b0, shared, w0[:, :split].t()) if b0 is not None else shared @ w0[:, :split].t()
            h = buffer("z0", (m * rows, w0.shape[0]), hidden if first.norm is None else torch.float32)
            first_layer(base, per, w0[:, split:], None if first.norm else ACT_NAMES[first.act], h)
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
                b = (
                    torch.addmm(b, hs.to(w.dtype), w[:, :k].t()) if b is not None else hs.to(w.dtype) @ w[:, :k].t()
                ).float()
                w = w[:, k:]
            out = buffer(f"z{i}", (m * rows, w.shape[0]), h.dtype)
            torch.mm(h, w.t(), out=out)
            if fuse_last and i == n - 2 and layer.act is nn.ELU:
                # the last hidden layer and the one-output layer (Q): bias [+ LayerNorm] + ELU
                # + dot in one read of the activations, the output in float32
                return bias_elu_linear(out, b, w_last, b_last, layer_norm=norm).view(m, rows, 1)
            h = _norm_act_(out, b, norm, layer.act, buffer("elu", tuple(out.shape), out.dtype))
    return h.view(m, rows, -1).float()


def _covers(fitness) -> bool:
    """Whether :func:`kernel_fitness` runs ``fitness``'s critics (CPU ones it covers)."""
    kernels = critic_kernels(fitness)
    return kernels is not None and all(w is None or w.device.type == "cpu" for _, ws in kernels for w in ws)


kernel_fitness.covers = _covers  # type: ignore[attr-defined]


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
    ``scratch``: a buffer like ``z`` for :func:`~torchrl_sc.fast.native.bias_elu_`'s fallback."""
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
