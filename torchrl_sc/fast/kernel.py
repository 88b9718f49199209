"""Hand-written forward and backward passes of small MLPs, for the hot gradient updates.

The DDPG / TD3 updates of ERL, PDERL and CEM-RL run one small-batch update per env frame
(ERL) or several (CEM-RL), so on a CPU their cost is dominated by per-op overhead rather
than by FLOPs: autograd bookkeeping, ``TensorDict`` plumbing and module calls cost as much
as the matmuls themselves (``docs/performance.md``). :class:`MLPKernel` runs a critic made
of ``Linear`` layers, LayerNorms and ELU / ReLU / Tanh activations (both critics of
:func:`~torchrl_sc.agents.ddpg.make_critic`: the authors' two-stream critic with its
LayerNorm, and the text's ``400-300`` ELU MLP) as a fixed sequence of ``addmm`` / ``bmm`` /
``native_layer_norm`` calls with its own backward pass, which

* computes weight gradients only for the rows that need them (the DDPG update evaluates the
  critic on the replayed actions and on the actor's actions in *one* call, but only the
  first half of the rows contributes to the critic's gradient, only the second half to the
  actor's: :meth:`MLPKernel.backward`'s ``weight_rows`` / ``input_rows``);
* evaluates a stack of critics (TD3's twin critics, ``[2, ...]`` parameters) with batched
  matrix products;
* runs a LayerNorm between a ``Linear`` and its activation as ``aten.native_layer_norm``
  (with its affine for one network; by hand for a stack, whose affine is per network) and
  ``native_layer_norm_backward``, its weight / bias gradients from the same rows as the
  ``Linear``'s, and a two-stream first layer as two products on the input's column blocks;
* adds the bias and applies ELU in one pass after the product
  (:func:`torchrl_sc.fast.native.bias_elu_`, a C kernel when the kernels are turned on), or
  as ``max(z, exp(min(z, 0)) - 1)`` (:func:`~torchrl_sc.fast.functional.elu`): the same
  function (max abs. deviation ~6e-8 from :func:`torch.nn.functional.elu`), without
  torch's ELU kernel's slow ``expm1``.

The TorchRL losses (``DDPGLoss`` / ``TD3Loss``) stay the specification: the fused steppers
(:mod:`torchrl_sc.fast.steppers`) read and write the losses' own parameter TensorDicts, and
tests check each fused update against the core's TorchRL loss path
(``tests/test_fast_paths.py``, ``tests/test_critic_arch.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_sc.agents.ddpg import TwoStreamCritic
from torchrl_sc.fast.functional import _ACTS
from torchrl_sc.fast.native import bias_elu_

__all__ = ["ForwardCache", "KernelLayer", "MLPKernel", "two_stream_layers"]


class KernelLayer(NamedTuple):
    """One layer of an :class:`MLPKernel`: ``act(norm(x @ W.T + b))``.

    Each field holds parameter keys (tuples of strings) in the network's parameter
    TensorDict, or ``None`` where the layer has no such part.

    Attributes:
        weight, bias: the ``Linear``'s ``weight`` / ``bias`` keys (``bias=None``: no bias).
        act: the activation's module type (``nn.ELU`` / ``nn.ReLU`` / ``nn.Tanh``) or ``None``.
        norm: ``(weight key, bias key, eps)`` of a ``LayerNorm`` over the layer's outputs,
            applied before the activation (the authors' critic's hidden layer).
        stream: ``(weight key, bias key | None)`` of a second ``Linear`` on the input
            columns after the first one's ``in_features``; the layer's output is then
            ``cat([x[..., :k] @ W.T + b, x[..., k:] @ W2.T + b2], -1)`` (the authors'
            critic's state and action streams). First layer only, and without ``norm``.
    """

    weight: tuple[str, ...]
    bias: tuple[str, ...] | None = None
    act: type | None = None
    norm: tuple[tuple[str, ...], tuple[str, ...], float] | None = None
    stream: tuple[tuple[str, ...], tuple[str, ...] | None] | None = None

    def param_keys(self) -> list[tuple[str, ...] | None]:
        """The keys in :meth:`MLPKernel.weights` order: weight, bias, then the stream's
        weight and bias, then the LayerNorm's weight and bias (the last two pairs only
        when present)."""
        keys = [self.weight, self.bias]
        if self.stream is not None:
            keys += list(self.stream)
        if self.norm is not None:
            keys += list(self.norm[:2])
        return keys

    def prefixed(self, prefix: tuple[str, ...]) -> KernelLayer:
        """The same layer with every key under ``prefix``."""

        def pre(key):
            return None if key is None else (*prefix, *key)

        norm = None if self.norm is None else (pre(self.norm[0]), pre(self.norm[1]), self.norm[2])
        stream = None if self.stream is None else (pre(self.stream[0]), pre(self.stream[1]))
        return KernelLayer(pre(self.weight), pre(self.bias), self.act, norm, stream)


def two_stream_layers(critic: TwoStreamCritic) -> list[KernelLayer]:
    """:class:`~torchrl_sc.agents.ddpg.TwoStreamCritic` as :class:`KernelLayer` s: the two
    streams as one two-input first layer, the hidden layer with its LayerNorm, the output.

    Examples:
        >>> [layer.weight for layer in two_stream_layers(TwoStreamCritic(3, 1))]
        [('state_embed', 'weight'), ('hidden', 'weight'), ('out', 'weight')]
    """
    norm = None if critic.norm is None else (("norm", "weight"), ("norm", "bias"), critic.norm.eps)
    return [
        KernelLayer(
            ("state_embed", "weight"),
            ("state_embed", "bias"),
            nn.ELU,
            stream=(("action_embed", "weight"), ("action_embed", "bias")),
        ),
        KernelLayer(("hidden", "weight"), ("hidden", "bias"), nn.ELU, norm=norm),
        KernelLayer(("out", "weight"), ("out", "bias")),
    ]


def _unwrap(module: nn.Module, found: Callable[[nn.Module], bool]) -> tuple[nn.Module, tuple[str, ...]] | None:
    """The first module for which ``found`` holds, going down the ``.module`` of
    TensorDictModule / ValueOperator wrappers, with the key prefix of its parameters in
    the outer module's parameter TensorDict."""
    prefix: tuple[str, ...] = ()
    while not found(module):
        inner = getattr(module, "module", None)
        if not isinstance(inner, nn.Module):
            return None
        module, prefix = inner, (*prefix, "module")
    return module, prefix


def _sequential(module: nn.Module) -> tuple[nn.Sequential, tuple[str, ...]] | None:
    """The ``nn.Sequential`` inside a TensorDictModule / ValueOperator (or the module itself)."""
    return _unwrap(module, lambda m: isinstance(m, nn.Sequential))  # type: ignore[return-value]


def _sequential_layers(seq: nn.Sequential) -> list[KernelLayer] | None:
    """``Linear [-> LayerNorm] [-> activation]`` groups of ``seq``, or ``None``."""
    layers: list[dict] = []
    for name, layer in seq.named_children():
        last = layers[-1] if layers else None
        if isinstance(layer, nn.Linear):
            layers.append({"weight": (name, "weight"), "bias": (name, "bias") if layer.bias is not None else None})
        elif (
            isinstance(layer, nn.LayerNorm)
            and last is not None
            and "norm" not in last
            and "act" not in last
            and layer.normalized_shape == (seq[int(last["weight"][0])].out_features,)
            and layer.elementwise_affine
            and layer.bias is not None
        ):
            last["norm"] = ((name, "weight"), (name, "bias"), layer.eps)
        elif (
            type(layer) in _ACTS
            and last is not None
            and "act" not in last
            and not getattr(layer, "inplace", False)
            and getattr(layer, "alpha", 1.0) == 1.0
        ):
            last["act"] = type(layer)
        else:
            return None
    return [KernelLayer(**layer) for layer in layers] or None


def _mm(h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``h @ w.T`` for one network (``w [out, in]``) or a stack (``w [m, out, in]``)."""
    return torch.bmm(h, w.transpose(1, 2)) if w.ndim == 3 else h @ w.t()


def _mm_t(g: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``g @ w`` (the backward of :func:`_mm`) for one network or a stack."""
    return torch.bmm(g, w) if w.ndim == 3 else g @ w


def _linear(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    if b is None:
        return _mm(h, w)
    return torch.baddbmm(b.unsqueeze(-2), h, w.transpose(1, 2)) if w.ndim == 3 else torch.addmm(b, h, w.t())


def _weight_grad(gz: torch.Tensor, hin: torch.Tensor) -> torch.Tensor:
    return torch.bmm(gz.transpose(1, 2), hin) if gz.ndim == 3 else gz.t() @ hin


def _cat_bias(
    b: torch.Tensor | None, b2: torch.Tensor | None, w: torch.Tensor, w2: torch.Tensor
) -> torch.Tensor | None:
    """The two streams' biases as one (zeros for a stream without one)."""
    if b is None and b2 is None:
        return None
    b = b if b is not None else w.new_zeros(w.shape[:-1])
    b2 = b2 if b2 is not None else w2.new_zeros(w2.shape[:-1])
    return torch.cat([b, b2], -1)


class ForwardCache(NamedTuple):
    """What :meth:`MLPKernel.backward` needs from a :meth:`MLPKernel.forward`."""

    activations: list[torch.Tensor]  # each layer's input, then the output
    norms: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]  # layer -> LayerNorm input, mean, rstd


class MLPKernel:
    """Forward and backward of a ``Linear`` / ``LayerNorm`` / activation MLP, computed by hand.

    Built from a module with :meth:`from_module`: an ``nn.Sequential`` of ``Linear [->
    LayerNorm] [-> ELU(alpha=1) / ReLU / Tanh]`` groups (the text critic), the authors'
    two-stream critic (:class:`~torchrl_sc.agents.ddpg.TwoStreamCritic`,
    :func:`two_stream_layers`), or a module that describes itself with a
    ``kernel_layers()`` method returning :class:`KernelLayer` s, possibly
    inside TensorDictModule / ValueOperator wrappers; ``None`` otherwise (callers then keep
    the autograd path). Works on one network (``weight [out, in]``) or a stack of them
    (``weight [m, out, in]``, TD3's twin critics) and reads the parameters from the
    network's parameter TensorDict (``loss.value_network_params`` ...).

    Args:
        layers: the layers, input to output.

    Examples:
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from tensordict import TensorDict
        >>> critic = make_critic(11, 3)  # the authors' critic: state / action streams, LayerNorm
        >>> kernel = MLPKernel.from_module(critic)
        >>> params = TensorDict.from_module(critic)
        >>> obs, action = torch.randn(5, 11), torch.randn(5, 3)
        >>> q, cache = kernel.forward(kernel.weights(params), torch.cat([obs, action], -1))
        >>> torch.allclose(q, critic.module(obs, action), atol=1e-5)
        True
    """

    def __init__(self, layers: Sequence[KernelLayer]) -> None:
        if not layers:
            raise ValueError("layers: at least one layer is needed")
        if any(layer.stream is not None for layer in layers[1:]) or (
            layers[0].stream and (layers[0].norm or len(layers) == 1)
        ):
            raise ValueError(
                "layers: only the first layer may have a second input stream, without norm, and followed by a layer"
            )
        self.layers = list(layers)
        self._start = [0]  # each layer's first slot in weights()
        for layer in self.layers:
            self._start.append(self._start[-1] + len(layer.param_keys()))

    @classmethod
    def from_module(cls, module: nn.Module) -> MLPKernel | None:
        """The kernel of ``module``, or ``None`` if its architecture is not supported."""
        # the method looked up on the class: TensorDictModule forwards unknown attributes to
        # the module it wraps, which would hide the wrapper's parameter prefix
        found = _unwrap(
            module,
            lambda m: (
                isinstance(m, (nn.Sequential, TwoStreamCritic)) or callable(getattr(type(m), "kernel_layers", None))
            ),
        )
        if found is None:
            return None
        inner, prefix = found
        if isinstance(inner, nn.Sequential):
            layers = _sequential_layers(inner)
        elif isinstance(inner, TwoStreamCritic):
            layers = two_stream_layers(inner)
        else:
            layers = inner.kernel_layers()
        return cls([layer.prefixed(prefix) for layer in layers]) if layers else None

    def weights(self, params: TensorDictBase) -> list[torch.Tensor | None]:
        """Every layer's :meth:`KernelLayer.param_keys` looked up in ``params`` (views;
        ``None`` for a missing bias), in one flat list: the layout of the gradients of
        :meth:`backward`."""
        return [None if key is None else params.get(key) for layer in self.layers for key in layer.param_keys()]

    def compute_weights(
        self, weights: list[torch.Tensor | None], dtype: torch.dtype | None
    ) -> list[torch.Tensor | None]:
        """``weights`` with the linear layers after the first in ``dtype`` (``None``: as
        they are): the wide products of :meth:`forward_shared_prefix`. The first layer
        (``obs + act`` inputs) and the LayerNorms stay as they are."""
        if dtype is None:
            return list(weights)
        out = list(weights)
        for i in range(1, len(self.layers)):
            for j in (self._start[i], self._start[i] + 1):
                out[j] = out[j].to(dtype) if out[j] is not None else None
        return out

    def layer_weights(self, weights: list, i: int) -> tuple:
        """Layer ``i``'s ``(w, b, w2, b2, norm_weight, norm_bias)`` (``None`` where absent)."""
        s, layer = self._start[i], self.layers[i]
        w, b = weights[s], weights[s + 1]
        w2 = b2 = gamma = beta = None
        if layer.stream is not None:
            w2, b2 = weights[s + 2], weights[s + 3]
        if layer.norm is not None:
            gamma, beta = weights[self._start[i + 1] - 2], weights[self._start[i + 1] - 1]
        return w, b, w2, b2, gamma, beta

    def forward(
        self, weights: list[torch.Tensor | None], x: torch.Tensor, *, save: bool = True
    ) -> tuple[torch.Tensor, ForwardCache | None]:
        """Output for inputs ``x`` (``[B, in]``, or ``[m, B, in]`` for stacked weights; a
        2-D ``x`` is shared by all ``m`` networks) and what the backward needs (``None``
        when ``save=False``). No autograd graph is built."""
        cache = ForwardCache([], {}) if save else None
        h = x
        with torch.no_grad():
            for i, layer in enumerate(self.layers):
                w, b, w2, b2, gamma, beta = self.layer_weights(weights, i)
                if cache is not None:
                    cache.activations.append(h)
                stacked = w.ndim == 3
                if stacked and h.ndim == 2:
                    h = h.expand(w.shape[0], *h.shape)
                if w2 is not None:  # two streams on the input's column blocks, concatenated
                    k = w.shape[-1]
                    h, b = torch.cat([_mm(h[..., :k], w), _mm(h[..., k:], w2)], -1), _cat_bias(b, b2, w, w2)
                elif layer.act is nn.ELU and layer.norm is None:
                    h = _mm(h, w)  # the bias is added in the ELU pass
                else:
                    h, b = _linear(h, w, b), None
                if layer.norm is not None:
                    z, eps = h, layer.norm[2]
                    if stacked:  # native_layer_norm's affine is one vector: the stack's by hand
                        h, mean, rstd = torch.ops.aten.native_layer_norm(z, [z.shape[-1]], None, None, eps)
                        h = torch.addcmul(beta.unsqueeze(-2), h, gamma.unsqueeze(-2))
                    else:
                        h, mean, rstd = torch.ops.aten.native_layer_norm(z, [z.shape[-1]], gamma, beta, eps)
                    if cache is not None:
                        cache.norms[i] = (z, mean, rstd)
                if layer.act is nn.ELU:  # bias (if not added yet) + ELU in one pass (torchrl_sc.fast.native)
                    bias_elu_(h, None if b is None else b.unsqueeze(-2) if stacked else b)
                    continue
                if b is not None:
                    h = h + (b.unsqueeze(-2) if stacked else b)
                if layer.act is not None:
                    h = _ACTS[layer.act][0](h)
        if cache is not None:
            cache.activations.append(h)
        return h, cache

    def backward(
        self,
        weights: list[torch.Tensor | None],
        cache: ForwardCache,
        grad_out: torch.Tensor,
        *,
        weight_rows: int | None = None,
        input_rows: slice | None = None,
        input_cols: slice | None = None,
        weight_grads: bool = True,
    ) -> tuple[list[torch.Tensor | None], torch.Tensor | None]:
        """Gradients of ``sum(out * grad_out)`` for a :meth:`forward` with ``save=True``.

        Args:
            weights, cache: as passed to / returned by :meth:`forward`.
            grad_out: gradient w.r.t. the output, same shape.

        Keyword Args:
            weight_rows: only the first ``weight_rows`` rows (along the batch dim) count
                towards the weight gradients (``None``: all rows).
            input_rows, input_cols: rows / input columns whose input gradient is returned
                (``None`` rows: no input gradient; ``input_cols`` a slice with step 1).
            weight_grads: ``False`` computes only the input gradient.

        Returns:
            the weight gradients (same layout as ``weights``; ``None`` when not computed) and
            the input gradient (or ``None``).
        """
        grads: list[torch.Tensor | None] = [None] * self._start[-1]
        # without weight gradients only the input rows are carried through the layers
        sel = slice(None) if weight_grads or input_rows is None else input_rows
        g = grad_out if weight_grads else grad_out[..., sel, :]
        if self.layers[-1].act is not None:  # the activations' backward may write in place
            g = g.clone()
        rows = slice(None) if weight_rows is None else slice(0, weight_rows)
        acts = cache.activations
        with torch.no_grad():
            for i in range(len(self.layers) - 1, -1, -1):
                layer, s = self.layers[i], self._start[i]
                w, _, w2, _, gamma, _ = self.layer_weights(weights, i)
                if layer.act is not None:
                    g = _ACTS[layer.act][1](g, acts[i + 1][..., sel, :])
                if layer.norm is not None:
                    z, mean, rstd = (t[..., sel, :] for t in cache.norms[i])
                    end = self._start[i + 1]
                    g, d_gamma, d_beta = self._layer_norm_backward(
                        g, z, mean, rstd, gamma, weights[end - 1], rows, weight_grads
                    )
                    if weight_grads:
                        grads[end - 2], grads[end - 1] = d_gamma, d_beta
                if weight_grads:
                    gz, hin = g[..., rows, :], acts[i][..., rows, :]
                    if w.ndim == 3 and hin.ndim == 2:
                        hin = hin.expand(w.shape[0], *hin.shape)
                    parts = [(s, gz, hin)]
                    if w2 is not None:  # each stream from its own input columns and outputs
                        k, o = w.shape[-1], w.shape[-2]
                        parts = [(s, gz[..., :o], hin[..., :k]), (s + 2, gz[..., o:], hin[..., k:])]
                    for slot, gp, hp in parts:
                        grads[slot] = _weight_grad(gp, hp)
                        if weights[slot + 1] is not None:
                            grads[slot + 1] = gp.sum(-2)
                if i > 0:
                    g = _mm_t(g, w)
            if input_rows is None:
                return grads, None
            gx = self._input_grad(weights, g[..., input_rows, :] if weight_grads else g, input_cols)
        return grads, gx

    @staticmethod
    def _layer_norm_backward(g, z, mean, rstd, gamma, beta, rows: slice, weight_grads: bool) -> tuple:
        """A LayerNorm's input gradient and, with ``weight_grads``, its affine gradients from
        the ``rows`` only (else ``None``); ``gamma [m, C]`` for a stack of networks. When
        every row of one network counts, aten's one pass gives all three."""
        stacked = gamma.ndim == 2
        if weight_grads and not stacked and rows == slice(None):
            return torch.ops.aten.native_layer_norm_backward(
                g, z, [z.shape[-1]], mean, rstd, gamma, beta, [True, True, True]
            )
        d_gamma = d_beta = None
        if weight_grads:
            xhat = (z[..., rows, :] - mean[..., rows, :]).mul_(rstd[..., rows, :])
            d_gamma, d_beta = (g[..., rows, :] * xhat).sum(-2), g[..., rows, :].sum(-2)
        g_in = torch.ops.aten.native_layer_norm_backward(
            g * gamma.unsqueeze(-2) if stacked else g,
            z,
            [z.shape[-1]],
            mean,
            rstd,
            None if stacked else gamma,
            None,
            [True, False, False],
        )[0]
        return g_in, d_gamma, d_beta

    def _input_grad(self, weights: list, g: torch.Tensor, cols: slice | None) -> torch.Tensor:
        """The gradient w.r.t. the input columns ``cols`` from the first layer's output
        gradient ``g`` (for two streams, only the streams those columns feed)."""
        w, _, w2, _, _, _ = self.layer_weights(weights, 0)
        if w2 is None:
            return _mm_t(g, w if cols is None else w[..., cols])
        k, o = w.shape[-1], w.shape[-2]
        start, stop, step = (cols or slice(None)).indices(k + w2.shape[-1])
        if step != 1:
            raise ValueError(f"input_cols must be a slice with step 1, got {cols!r}")
        parts = []
        if start < k:
            parts.append(_mm_t(g[..., :o], w[..., start : min(stop, k)]))
        if stop > k:
            parts.append(_mm_t(g[..., o:], w2[..., max(start - k, 0) : stop - k]))
        return parts[0] if len(parts) == 1 else torch.cat(parts, -1)
