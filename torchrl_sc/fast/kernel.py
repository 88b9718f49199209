"""The layers of a small MLP critic, read from its module: what the surrogate's hand path
(:mod:`torchrl_sc.fast.surrogate`) runs.

:class:`MLPKernel` describes a critic made of ``Linear`` layers, LayerNorms and ELU / ReLU
/ Tanh activations (both critics of :func:`~torchrl_sc.agents.ddpg.make_critic`: the
authors' two-stream critic with its LayerNorm, and the text's ``400-300`` ELU MLP) as
:class:`KernelLayer` s and looks their parameters up in the network's parameter
TensorDict; one network (``weight [out, in]``) or a stack (``[m, out, in]``). The RL
update's passes are :mod:`torchrl_sc.fast.lean`'s.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_sc.agents.ddpg import TwoStreamCritic

__all__ = ["ACT_NAMES", "KernelLayer", "MLPKernel", "two_stream_layers"]

#: activation module -> the name the native kernels and the surrogate use
ACT_NAMES: dict[type | None, str | None] = {nn.ELU: "elu", nn.Tanh: "tanh", nn.ReLU: "relu", None: None}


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
            type(layer) in ACT_NAMES
            and last is not None
            and "act" not in last
            and not getattr(layer, "inplace", False)
            and getattr(layer, "alpha", 1.0) == 1.0
        ):
            last["act"] = type(layer)
        else:
            return None
    return [KernelLayer(**layer) for layer in layers] or None


class MLPKernel:
    """The layers of a ``Linear`` / ``LayerNorm`` / activation MLP and their parameters.

    Built from a module with :meth:`from_module`: an ``nn.Sequential`` of ``Linear [->
    LayerNorm] [-> ELU(alpha=1) / ReLU / Tanh]`` groups (the text critic), the authors'
    two-stream critic (:class:`~torchrl_sc.agents.ddpg.TwoStreamCritic`,
    :func:`two_stream_layers`), or a module that describes itself with a
    ``kernel_layers()`` method returning :class:`KernelLayer` s, possibly
    inside TensorDictModule / ValueOperator wrappers; ``None`` otherwise (callers then run
    the module). Works on one network (``weight [out, in]``) or a stack of them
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
        >>> [layer.act.__name__ if layer.act else None for layer in kernel.layers]
        ['ELU', 'ELU', None]
        >>> [tuple(w.shape) for w in kernel.weights(params)[:4]]
        [(200, 11), (200,), (200, 3), (200,)]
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
