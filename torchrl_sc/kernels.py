"""Hand-written forward and backward passes of small MLPs, for the hot gradient updates.

The DDPG / TD3 updates of ERL, PDERL and CEM-RL run one small-batch update per env frame
(ERL) or several (CEM-RL), so on a CPU their cost is dominated by per-op overhead rather
than by FLOPs: autograd bookkeeping, ``TensorDict`` plumbing and module calls cost as much
as the matmuls themselves (``docs/performance.md``). :class:`MLPKernel` runs a critic made
of ``Linear`` layers and ELU / ReLU / Tanh activations (the paper's ``400-300`` ELU critic,
:func:`~torchrl_sc.agents.ddpg.make_critic`) as a fixed sequence of ``addmm`` / ``bmm``
calls with its own backward pass, which

* computes weight gradients only for the rows that need them (the DDPG update evaluates the
  critic on the replayed actions and on the actor's actions in *one* call, but only the
  first half of the rows contributes to the critic's gradient, only the second half to the
  actor's: :meth:`MLPKernel.backward`'s ``weight_rows`` / ``input_rows``);
* evaluates a stack of critics (TD3's twin critics, ``[2, ...]`` parameters) with batched
  matrix products;
* adds the bias and applies ELU in one pass after the product
  (:func:`torchrl_sc.native.bias_elu_`, a fused C kernel built on first use), or, without
  it, as ``max(z, exp(min(z, 0)) - 1)`` (:func:`elu`): the same function (max abs.
  deviation ~6e-8 from :func:`torch.nn.functional.elu`), 2-3x faster on CPU than torch's
  ELU kernel, which goes through ``expm1``, ~8x slower than ``exp`` on the reference
  machine.

The TorchRL losses (``DDPGLoss`` / ``TD3Loss``) stay the specification: the agents' fused
steppers read and write the losses' own parameter TensorDicts, and tests check each fused
update against the TorchRL loss path (``tests/test_kernels.py``).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_sc.native import (
    bias_elu_,
    bias_elu_linear,
    elu_backward,
    first_layer,
    mlp_layers,
    stacked_mlp,
)

__all__ = ["MLPKernel", "elu", "mlp_apply", "mlp_function", "native_mlp_function"]


def elu(z: torch.Tensor) -> torch.Tensor:
    """ELU (``alpha = 1``) as ``max(z, exp(min(z, 0)) - 1)``.

    The same function (``e^z - 1 >= z``), equal to :func:`torch.nn.functional.elu` up to
    ~6e-8 absolute (``exp(z) - 1`` instead of ``expm1(z)`` for ``z < 0``; exact for
    ``z >= 0``), and 2-3x faster on CPU for the ``[128..2560, 300..400]`` activations of
    the critic, where torch's ELU kernel goes through a slow ``expm1``. When ``z`` needs a
    gradient, :func:`torch.nn.functional.elu` runs instead (the kernels' own backward uses
    the output, ``elu'(z) = elu(z) + 1`` for ``z < 0``).

    Examples:
        >>> z = torch.linspace(-3, 3, 7)
        >>> torch.allclose(elu(z), torch.nn.functional.elu(z), atol=1e-6)
        True
    """
    if z.requires_grad and torch.is_grad_enabled():
        return torch.nn.functional.elu(z)
    m = z.clamp_max(0).exp_().sub_(1)
    return torch.maximum(m, z, out=m)


def _elu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return elu_backward(grad, out)  # in place on grad when native: MLPKernel.backward's grads are fresh


def _tanh_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.tanh_backward(grad, out)


def _relu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    return torch.ops.aten.threshold_backward(grad, out, 0)


# activation module -> (forward, backward from the forward's output)
_ACTS: dict[type, tuple[Callable, Callable]] = {
    nn.ELU: (elu, _elu_backward),
    nn.Tanh: (torch.tanh, _tanh_backward),
    nn.ReLU: (torch.relu, _relu_backward),
}
_ACT_NAMES: dict[type | None, str | None] = {nn.ELU: "elu", nn.Tanh: "tanh", nn.ReLU: "relu", None: None}


def _sequential(module: nn.Module) -> tuple[nn.Sequential, tuple[str, ...]] | None:
    """The ``nn.Sequential`` inside a TensorDictModule / ValueOperator (or the module
    itself), with the key prefix of its parameters in the module's parameter TensorDict."""
    prefix: tuple[str, ...] = ()
    while not isinstance(module, nn.Sequential):
        inner = getattr(module, "module", None)
        if not isinstance(inner, nn.Module):
            return None
        module, prefix = inner, (*prefix, "module")
    return module, prefix


class MLPKernel:
    """Forward and backward of a ``Linear`` / activation MLP, computed by hand.

    Built from a module with :meth:`from_module` (``None`` when the architecture is not a
    plain ``nn.Sequential`` of ``Linear`` and ELU(alpha=1) / ReLU / Tanh layers; callers then
    keep the autograd path). Works on one network (``weight [out, in]``) or a stack of them
    (``weight [m, out, in]``, TD3's twin critics) and reads the parameters from the
    network's parameter TensorDict (``loss.value_network_params`` ...).

    Args:
        layers: ``(weight_key, bias_key | None, activation_type | None)`` per linear layer.

    Examples:
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from tensordict import TensorDict
        >>> critic = make_critic(11, 3)
        >>> kernel = MLPKernel.from_module(critic)
        >>> params = TensorDict.from_module(critic)
        >>> x = torch.randn(5, 14)
        >>> q, cache = kernel.forward(kernel.weights(params), x)
        >>> torch.allclose(q, critic.module(x), atol=1e-5)
        True
    """

    def __init__(self, layers: list[tuple[tuple, tuple | None, type | None]]) -> None:
        self.layers = layers

    @classmethod
    def from_module(cls, module: nn.Module) -> MLPKernel | None:
        """The kernel of ``module`` (an ``nn.Sequential`` or a TensorDict module around one),
        or ``None`` if it has other layers (LayerNorm, dropout, custom modules ...)."""
        found = _sequential(module)
        if found is None:
            return None
        seq, prefix = found
        layers: list[list] = []
        for name, layer in seq.named_children():
            if isinstance(layer, nn.Linear):
                bias = (*prefix, name, "bias") if layer.bias is not None else None
                layers.append([(*prefix, name, "weight"), bias, None])
            elif type(layer) in _ACTS and layers and layers[-1][2] is None and not getattr(layer, "inplace", False):
                if isinstance(layer, nn.ELU) and layer.alpha != 1.0:
                    return None
                layers[-1][2] = type(layer)
            else:
                return None
        if not layers:
            return None
        return cls([tuple(entry) for entry in layers])

    def weights(self, params: TensorDictBase) -> list[torch.Tensor]:
        """``[w0, b0, w1, b1, ...]`` (``None`` for a missing bias), views into ``params``."""
        out = []
        for w, b, _ in self.layers:
            out.append(params.get(w))
            out.append(params.get(b) if b is not None else None)
        return out

    def forward(
        self, weights: list[torch.Tensor], x: torch.Tensor, *, save: bool = True
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Output for inputs ``x`` (``[B, in]``, or ``[m, B, in]`` for stacked weights; a
        2-D ``x`` is shared by all ``m`` networks) and the activations the backward needs
        (empty when ``save=False``). No autograd graph is built."""
        cache: list[torch.Tensor] = []
        h = x
        with torch.no_grad():
            for i, (_, _, act) in enumerate(self.layers):
                w, b = weights[2 * i], weights[2 * i + 1]
                if save:
                    cache.append(h)
                stacked = w.ndim == 3
                if stacked and h.ndim == 2:
                    h = h.expand(w.shape[0], *h.shape)
                if act is nn.ELU:  # product, then bias + ELU in one pass (torchrl_sc.native)
                    h = torch.bmm(h, w.transpose(1, 2)) if stacked else h @ w.t()
                    bias_elu_(h, None if b is None else b.unsqueeze(-2) if stacked else b)
                    continue
                if stacked:
                    h = torch.baddbmm(b.unsqueeze(-2), h, w.transpose(1, 2)) if b is not None else torch.bmm(h, w.transpose(1, 2))
                else:
                    h = torch.addmm(b, h, w.t()) if b is not None else h @ w.t()
                if act is not None:
                    h = _ACTS[act][0](h)
        if save:
            cache.append(h)
        return h, cache

    def forward_shared_prefix(
        self, weights: list[torch.Tensor], shared: torch.Tensor, per: torch.Tensor, *, workspace: dict | None = None
    ) -> torch.Tensor:
        """Output for the inputs ``cat([shared, per[i]], -1)`` of ``m`` groups at once, with
        the first layer's part for ``shared`` computed once: ``shared`` ``[B, s]`` (e.g. the
        evaluation states, the same for every actor), ``per`` ``[m, B, p]`` (each actor's
        actions). Returns ``[m, B, out]``; no autograd, no cache (surrogate fitness).

        Mixed precision: the first layer runs in its weights' dtype (its product is tiny:
        ``s + p`` inputs) and writes its activations in the second layer's weight dtype;
        from there each layer runs in its weights' dtype. With float32 inputs and first
        layer and bfloat16 later layers (:class:`~torchrl_sc.fitness.CriticFitness` with
        ``dtype=torch.bfloat16``) only the wide products are bfloat16.

        ``workspace``: a dict kept by the caller across calls of the same shapes; the
        activations are then written into buffers allocated once and the activations run in
        place. Fresh multi-MB tensors per call cost page faults that made the element-wise
        layers ~2x slower on the reference machine. The returned tensor may be one of those
        buffers: use it before the next call with the same workspace. When the network ends
        in ELU -> ``Linear(., 1)`` (the paper's critic) the last two layers are one native
        pass (:func:`~torchrl_sc.native.bias_elu_linear`) and the output is float32 for any
        compute dtype.
        """
        w0, b0 = weights[0], weights[1]
        if w0.ndim != 2:
            raise ValueError("forward_shared_prefix needs unstacked weights")
        ws = workspace if workspace is not None else {}

        def buffer(name: str, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
            key = (name, shape, dtype)
            buf = ws.get(key)
            if buf is None:
                buf = ws[key] = torch.empty(shape, dtype=dtype)
            return buf

        split = shared.shape[-1]
        m, rows = per.shape[0], per.shape[1]
        # the activations take the dtype of the layer that reads them (the last layer's
        # input dtype for a one-layer network)
        hidden = weights[2].dtype if len(self.layers) > 1 else w0.dtype
        with torch.no_grad():
            base = torch.addmm(b0, shared, w0[:, :split].t()) if b0 is not None else shared @ w0[:, :split].t()
            h = buffer("z0", (m * rows, w0.shape[0]), hidden)
            # the actions' few columns are multiply-adds in the activation pass (native)
            first_layer(base, per.reshape(m * rows, -1), w0[:, split:], _ACT_NAMES[self.layers[0][2]], h)
            last = len(self.layers) - 1
            for i in range(1, len(self.layers)):
                w, b = weights[2 * i], weights[2 * i + 1]
                out = buffer(f"z{i}", (m * rows, w.shape[0]), h.dtype)
                act = self.layers[i][2]
                if act is nn.ELU and i == last - 1 and self.layers[last][2] is None and weights[2 * last].shape[0] == 1:
                    # the last hidden layer and the one-output layer (Q): bias + ELU + dot
                    # in one read of the activations, the output in float32
                    torch.mm(h, w.t(), out=out)
                    q = bias_elu_linear(out, b, weights[2 * last], weights[2 * last + 1])
                    return q.view(m, rows, 1)
                if act is nn.ELU:  # the product, then bias + ELU in one pass
                    torch.mm(h, w.t(), out=out)
                    bias_elu_(out, b, scratch=buffer("elu", tuple(out.shape), out.dtype))
                else:
                    if b is not None:
                        torch.addmm(b, h, w.t(), out=out)
                    else:
                        torch.mm(h, w.t(), out=out)
                    _activate_(act, out)
                h = out
        return h.view(m, rows, -1)

    def backward(
        self,
        weights: list[torch.Tensor],
        cache: list[torch.Tensor],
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
                (``None`` rows: no input gradient).
            weight_grads: ``False`` computes only the input gradient.

        Returns:
            the weight gradients (same layout as ``weights``; ``None`` when not computed) and
            the input gradient (or ``None``).
        """
        n = len(self.layers)
        grads: list[torch.Tensor | None] = [None] * (2 * n)
        # without weight gradients only the input rows are carried through the layers
        sel = slice(None) if weight_grads or input_rows is None else input_rows
        g = grad_out if weight_grads else grad_out[..., sel, :]
        if self.layers[-1][2] is not None:  # the activations' backward may write in place
            g = g.clone()
        rows = slice(None) if weight_rows is None else slice(0, weight_rows)
        with torch.no_grad():
            for i in range(n - 1, -1, -1):
                act = self.layers[i][2]
                if act is not None:
                    out = cache[i + 1] if weight_grads else cache[i + 1][..., sel, :]
                    g = _ACTS[act][1](g, out)
                w, b = weights[2 * i], weights[2 * i + 1]
                if weight_grads:
                    gz, hin = g[..., rows, :], cache[i][..., rows, :]
                    if w.ndim == 3:
                        if hin.ndim == 2:
                            hin = hin.expand(w.shape[0], *hin.shape)
                        grads[2 * i] = torch.bmm(gz.transpose(1, 2), hin)
                        if b is not None:
                            grads[2 * i + 1] = gz.sum(-2)
                    else:
                        grads[2 * i] = gz.t() @ hin
                        if b is not None:
                            grads[2 * i + 1] = gz.sum(0)
                if i > 0:
                    g = torch.bmm(g, w) if w.ndim == 3 else g @ w
            if input_rows is None:
                return grads, None
            gi = g[..., input_rows, :] if weight_grads else g
            w0 = weights[0] if input_cols is None else weights[0][..., input_cols]
            gx = torch.bmm(gi, w0) if w0.ndim == 3 else gi @ w0
        return grads, gx


def _activate_(act: type | None, h: torch.Tensor) -> None:
    """Apply a Tanh / ReLU activation in place (ELU layers go through
    :func:`~torchrl_sc.native.bias_elu_` with their bias)."""
    if act is nn.Tanh:
        h.tanh_()
    elif act is nn.ReLU:
        h.relu_()


def mlp_function(net: nn.Sequential, params: TensorDictBase, prefix: tuple[str, ...] = ()) -> Callable[[torch.Tensor], torch.Tensor]:
    """The differentiable forward of an ``nn.Sequential`` MLP (``Linear``, 1-D
    ``LayerNorm``, activations) with the parameters in ``params``, as direct
    ``torch.nn.functional`` calls on tensors looked up here, once: no module / TensorDict
    plumbing per call. The function keeps those tensors (updates in place are seen)."""
    ops: list[Callable[[torch.Tensor], torch.Tensor]] = []
    for name, layer in net.named_children():
        if isinstance(layer, nn.Linear):
            w = params.get((*prefix, name, "weight"))
            b = params.get((*prefix, name, "bias")) if layer.bias is not None else None
            ops.append(lambda h, w=w, b=b: torch.nn.functional.linear(h, w, b))
        elif isinstance(layer, nn.LayerNorm):
            w, b = params.get((*prefix, name, "weight")), params.get((*prefix, name, "bias"))
            ops.append(lambda h, w=w, b=b, shape=layer.normalized_shape, eps=layer.eps: torch.nn.functional.layer_norm(h, shape, w, b, eps))
        elif type(layer) in _ACTS:
            ops.append(_ACTS[type(layer)][0])
        else:
            ops.append(layer)

    def forward(x: torch.Tensor) -> torch.Tensor:
        for op in ops:
            x = op(x)
        return x

    return forward


def mlp_apply(net: nn.Sequential, params: TensorDictBase, x: torch.Tensor, prefix: tuple[str, ...] = ()) -> torch.Tensor:
    """:func:`mlp_function` of ``net`` with ``params``, applied to ``x`` (differentiable)."""
    return mlp_function(net, params, prefix)(x)


def native_mlp_function(net: nn.Sequential, params: TensorDictBase, prefix: tuple[str, ...] = ()) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """A no-gradient forward of one ``nn.Sequential`` MLP as a one-network
    :func:`~torchrl_sc.native.stacked_mlp` (one native call), or ``None`` when the layers
    are not ``Linear`` [-> ``LayerNorm``] [-> Tanh / ReLU / ELU] groups or the native
    kernels are unavailable. Its weights are re-read at every call (``pack_once=False``):
    TorchRL writes target parameters through ``.data``."""
    def get(name: str, leaf: str) -> torch.Tensor:
        return params.get((*prefix, name, leaf)).detach().unsqueeze(0)  # a stack of one network

    steps: list[tuple] = []
    for name, layer in net.named_children():
        if isinstance(layer, nn.Linear):
            steps.append(("linear", get(name, "weight"), get(name, "bias") if layer.bias is not None else None))
        elif isinstance(layer, nn.LayerNorm) and len(layer.normalized_shape) == 1 and layer.elementwise_affine \
                and layer.bias is not None:
            steps.append(("layer_norm", get(name, "weight"), get(name, "bias"), layer.eps))
        elif type(layer) in _ACT_NAMES and getattr(layer, "alpha", 1.0) == 1.0 and not getattr(layer, "inplace", False):
            steps.append(("act", _ACT_NAMES[type(layer)]))
        else:
            return None
    layers = mlp_layers(steps)
    fn = stacked_mlp(layers, pack_once=False) if layers is not None else None
    if fn is None:
        return None
    return lambda x: fn(x.reshape(-1, x.shape[-1]))[0].reshape(*x.shape[:-1], -1)
