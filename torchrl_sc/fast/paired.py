"""The DDPG update's critic pass on the replayed and the actor's actions for the *same*
states, with a two-stream first layer (the authors' critic, :func:`~torchrl_sc.fast.kernel.two_stream_layers`):
the state stream and its columns of the next layer's product are computed once for both.

``DDPGLoss`` evaluates ``Q(s, a)`` (value loss) and ``Q(s, mu(s))`` (actor loss) with the
same critic parameters; the fused update (:class:`~torchrl_sc.fast.steppers.FusedDDPGStepper`)
runs both halves as one ``[2B]`` call of :class:`~torchrl_sc.fast.kernel.MLPKernel`, in
which the state stream ``elu(s W_s^T + b_s)`` and its share ``h_s W_{1,s}^T`` of the hidden
layer's product are the same for both halves. :class:`PairedCriticPass` computes them for
``B`` rows instead of ``2B`` (forward), and in the backward carries only the action
stream's gradient for the actor's rows (the observations need no gradient, and only the
replayed rows count towards the weight gradients): the hidden layer's forward and input
gradient take 3/4 of the ``[2B]`` call's multiply-adds, about a sixth less matmul work
for the critic per update (``docs/performance.md``). Same function as the ``[2B]`` kernel call up to
float rounding (the hidden product is summed in two parts); tested equal in
``tests/test_fast_paths.py``.
"""

from __future__ import annotations

import torch
from torch import nn

from torchrl_sc.fast.functional import _ACTS
from torchrl_sc.fast.kernel import MLPKernel
from torchrl_sc.fast.native import bias_elu_

__all__ = ["PairedCriticPass"]


def _activate(h: torch.Tensor, bias: torch.Tensor | None, act: type | None) -> torch.Tensor:
    """``act(h + bias)`` (in place where it can be: ``h`` is a fresh product)."""
    if act is nn.ELU:
        return bias_elu_(h, bias)
    if bias is not None:
        h = h.add_(bias)
    return h if act is None else _ACTS[act][0](h)


class PairedCriticPass:
    """Forward and backward of a two-stream critic on ``cat([(s, a), (s, a')])`` with the
    state part computed once (see the module docstring).

    Use :meth:`from_kernel`; ``None`` when the kernel's network is not a two-stream first
    layer followed by a plain (optionally LayerNorm-ed) layer (then the fused update keeps
    the ``[2B]`` kernel call).

    Args:
        kernel: the critic's :class:`~torchrl_sc.fast.kernel.MLPKernel`.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> critic = make_critic(11, 3)  # the authors' critic
        >>> kernel = MLPKernel.from_module(critic)
        >>> paired = PairedCriticPass.from_kernel(kernel)
        >>> w = kernel.weights(TensorDict.from_module(critic))
        >>> s, a, a2 = torch.randn(4, 11), torch.randn(4, 3), torch.randn(4, 3)
        >>> q, _ = paired.forward(w, s, a, a2)
        >>> ref, _ = kernel.forward(w, torch.cat([torch.cat([s, a], -1), torch.cat([s, a2], -1)]))
        >>> torch.allclose(q, ref, atol=1e-5)
        True
    """

    def __init__(self, kernel: MLPKernel) -> None:
        self.kernel = kernel
        self.tail = MLPKernel(kernel.layers[2:]) if len(kernel.layers) > 2 else None
        self._tail_start = kernel._start[2] if len(kernel.layers) > 2 else kernel._start[-1]

    @classmethod
    def from_kernel(cls, kernel: MLPKernel) -> PairedCriticPass | None:
        """The paired pass of ``kernel``, or ``None`` if it does not apply."""
        layers = kernel.layers
        if len(layers) < 2 or layers[0].stream is None or layers[1].stream is not None:
            return None
        return cls(kernel)

    def applies(self, weights: list[torch.Tensor | None]) -> bool:
        """Whether the weights are one network's (not a stack)."""
        return weights[0].ndim == 2

    def forward(
        self, weights: list[torch.Tensor | None], obs: torch.Tensor, action: torch.Tensor, actor_action: torch.Tensor
    ) -> tuple[torch.Tensor, tuple]:
        """``Q`` of ``cat([(obs, action), (obs, actor_action)])`` (``[2B, out]``) and what
        :meth:`backward` needs."""
        k = self.kernel
        w, b, w2, b2, _, _ = k.layer_weights(weights, 0)
        w1, b1, _, _, gamma, beta = k.layer_weights(weights, 1)
        first, hidden = k.layers[0], k.layers[1]
        batch, o1 = obs.shape[0], w.shape[0]
        with torch.no_grad():
            actions = torch.cat([action, actor_action.detach()])
            s = _activate(obs @ w.t(), b, first.act)  # [B, o1]: once for both halves
            a = _activate(actions @ w2.t(), b2, first.act)  # [2B, o2]
            shared = torch.addmm(b1, s, w1[:, :o1].t()) if b1 is not None else s @ w1[:, :o1].t()
            z = a @ w1[:, o1:].t()
            z.view(2, batch, -1).add_(shared)
            norm = None
            if hidden.norm is not None:
                pre = z
                z, mean, rstd = torch.ops.aten.native_layer_norm(pre, [pre.shape[-1]], gamma, beta, hidden.norm[2])
                norm = (pre, mean, rstd)
            h = _activate(z, None, hidden.act)
            q, tail_cache = (h, None) if self.tail is None else self.tail.forward(weights[self._tail_start :], h)
        return q, (obs, actions, s, a, h, norm, tail_cache)

    def backward(
        self, weights: list[torch.Tensor | None], cache: tuple, grad_out: torch.Tensor
    ) -> tuple[list[torch.Tensor | None], torch.Tensor]:
        """Weight gradients of ``sum(q * grad_out)`` from the first ``B`` (replayed) rows,
        in :meth:`~torchrl_sc.fast.kernel.MLPKernel.weights` order, and the gradient w.r.t.
        the actor's actions (the last ``B`` rows' action columns): what
        ``MLPKernel.backward(..., weight_rows=B, input_rows=slice(B, None),
        input_cols=slice(obs_dim, None))`` returns for the ``[2B]`` call."""
        k = self.kernel
        obs, actions, s, a, h, norm, tail_cache = cache
        w, b, w2, b2, _, _ = k.layer_weights(weights, 0)
        w1, b1, _, _, gamma, _ = k.layer_weights(weights, 1)
        first, hidden = k.layers[0], k.layers[1]
        batch, o1 = obs.shape[0], w.shape[0]
        grads: list[torch.Tensor | None] = [None] * k._start[-1]
        rows = slice(0, batch)
        with torch.no_grad():
            if self.tail is None:
                g = grad_out.clone() if hidden.act is not None else grad_out
            else:
                tail_grads, g = self.tail.backward(
                    weights[self._tail_start :], tail_cache, grad_out, weight_rows=batch, input_rows=slice(None)
                )
                grads[self._tail_start :] = tail_grads
            if hidden.act is not None:
                g = _ACTS[hidden.act][1](g, h)
            if norm is not None:
                pre, mean, rstd = norm
                xhat = (pre[rows] - mean[rows]).mul_(rstd[rows])
                end = k._start[2]
                grads[end - 2], grads[end - 1] = (g[rows] * xhat).sum(0), g[rows].sum(0)
                g = torch.ops.aten.native_layer_norm_backward(
                    g, pre, [pre.shape[-1]], mean, rstd, gamma, None, [True, False, False]
                )[0]
            s1 = k._start[1]
            grads[s1] = g[rows].t() @ torch.cat([s, a[rows]], -1)  # the [B] rows' layer input, as one product
            if b1 is not None:
                grads[s1 + 1] = g[rows].sum(0)
            g_s = g[rows] @ w1[:, :o1]  # the state stream: replayed rows only
            g_a = g @ w1[:, o1:]  # the action stream: both halves
            if first.act is not None:
                g_s = _ACTS[first.act][1](g_s, s)
                g_a = _ACTS[first.act][1](g_a, a)
            grads[0] = g_s.t() @ obs
            if b is not None:
                grads[1] = g_s.sum(0)
            grads[2] = g_a[rows].t() @ actions[rows]
            if b2 is not None:
                grads[3] = g_a[rows].sum(0)
            grad_actor_action = g_a[batch:] @ w2
        return grads, grad_actor_action
