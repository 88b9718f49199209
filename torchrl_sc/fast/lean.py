"""The lean DDPG / TD3 update: the TorchRL losses' math in as few tensor ops as it needs.

An update of ERL's networks is a few dozen small GEMMs; on a CPU what costs beyond them is
the number of ops (each a few microseconds of dispatch) and the passes over memory
(``docs/performance.md``). This module keeps both near their minimum:

* **Flat buffers** (:class:`FlatLayout`): the actor's and critic's parameters, their target
  copies, their gradients and both Adam moments each live in one contiguous buffer, and the
  loss's own ``nn.Parameter`` s (and target buffers) are re-pointed to views of it. The
  same objects stay in the loss's parameter TensorDicts, the optimisers' ``state`` and the
  population sync, so nothing else changes; but one Adam step is one ``_fused_adam_`` call
  per network, the gradient-norm clip one norm, and the soft target update of all networks
  one ``lerp_``.
* **Hand-written passes** (:class:`LeanNet`): ``Linear [-> LayerNorm] [-> activation]``
  layers (the actor, the text critic) and the authors' two-stream critic, one network or a
  stack (TD3's twin critics, ``[m, ...]`` parameters), with weight gradients written into
  the flat gradient buffer (``out=``) from the rows that need them only.
* **The DDPG pass on both action sets at once**: the critic is evaluated on the replayed
  and the actor's actions in one ``[2B]`` pass; a stream reading only the observation (the
  two-stream critic's state stream) runs on ``B`` rows and is shared by both halves; the
  critic's gradients come from the first half only, the actor's input gradient from the
  second (what ``DDPGLoss``' summed backward with a detached critic gives).

The TorchRL losses stay the specification (``tests/test_lean.py`` checks the parameters
against ``DDPGLoss`` / ``TD3Loss`` over many steps); :mod:`torchrl_sc.fast.steppers`
plugs this into the core's steppers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from torchrl_sc.fast._math import tanh
from torchrl_sc.fast.kernel import ACT_NAMES, MLPKernel

__all__ = ["FlatLayout", "LeanNet", "clip_flat_", "flat_adam_"]

_LOG2E = 1.4426950408889634
# the aten backward ops as resolved overloads: ``torch.ops.aten.<op>(...)`` resolves the
# overload in Python on every call, which costs more than a small op itself
_ELU_BACKWARD = torch.ops.aten.elu_backward.default
_TANH_BACKWARD = torch.ops.aten.tanh_backward.default
_RELU_BACKWARD = torch.ops.aten.threshold_backward.default
_LN_BACKWARD = torch.ops.aten.native_layer_norm_backward.default


def _act_(z: torch.Tensor, act: str | None) -> torch.Tensor:
    """``act(z)``, in place where that is cheaper. ELU as ``max(z, 2^(log2(e) min(z, 0)) - 1)``:
    the same function within 6e-8 absolute of :func:`torch.nn.functional.elu`, in 0.45x its
    time on the CPU (torch's ELU kernel's ``expm1`` is slow there, and ``exp2`` is twice as
    fast as ``exp``; ``docs/performance.md``)."""
    if act == "elu":
        m = torch.clamp_max(z, 0).mul_(_LOG2E).exp2_().sub_(1)
        return torch.maximum(m, z, out=z)
    if act == "tanh":
        return tanh(z)
    if act == "relu":
        return z.relu_()
    return z


def _act_backward(g: torch.Tensor, out: torch.Tensor, act: str | None) -> torch.Tensor:
    """The gradient through ``act`` from its output ``out``."""
    if act == "elu":
        return _ELU_BACKWARD(g, 1.0, 1, 1, True, out)
    if act == "tanh":
        return _TANH_BACKWARD(g, out)
    if act == "relu":
        return _RELU_BACKWARD(g, out, 0)
    return g


class FlatLayout:
    """One contiguous buffer per kind of tensor (parameters, targets, gradients, Adam
    moments) for a TorchRL actor-critic loss, its tensors re-pointed to views of it.

    Built once per loss (:meth:`of`); the parameters keep their identity (the loss's
    TensorDicts, the optimisers and every module hold the same ``nn.Parameter`` objects)
    and their values; only their storage moves. :meth:`intact` tells whether someone
    replaced a tensor since (then the lean path stops and the TorchRL path runs).

    Args:
        groups: ``{name: (params, targets)}`` in layout order (``"actor"``, ``"critic"``);
            ``targets`` the matching target tensors (same shapes), or ``None``.

    Attributes:
        params, grads, targets, exp_avg, exp_avg_sq: the flat buffers.
        ranges: ``{name: slice}`` of each group in them.
        steps: ``{name: [k] step counts}`` (the Adam states' ``"step"`` entries are 0-dim
            views of it).

    Examples:
        >>> from torchrl_sc import DDPGAgent
        >>> agent = DDPGAgent(3, 1, backend="core")
        >>> layout = FlatLayout.of(agent.loss)
        >>> w = agent.loss.actor_network_params.get(("module", "0", "weight"))
        >>> w.untyped_storage().data_ptr() == layout.params.untyped_storage().data_ptr()
        True
    """

    def __init__(self, groups: dict[str, tuple[list[torch.Tensor], list[torch.Tensor] | None]]) -> None:
        tensors = [t for params, _ in groups.values() for t in params]
        total = sum(t.numel() for t in tensors)
        first = tensors[0]
        kw = dict(dtype=first.dtype, device=first.device)
        self.params, self.grads = torch.empty(total, **kw), torch.zeros(total, **kw)
        self.targets = torch.empty(total, **kw)
        self.exp_avg, self.exp_avg_sq = torch.zeros(total, **kw), torch.zeros(total, **kw)
        self.ranges: dict[str, slice] = {}
        self.steps: dict[str, torch.Tensor] = {}
        self.groups: dict[str, tuple] = {}  # name -> params, grads, exp_avg, exp_avg_sq views, steps, steps[0]
        self._members: list[torch.Tensor] = []
        self._views: dict[int, tuple[torch.Tensor, ...]] = {}  # id(param) -> grad, exp_avg, exp_avg_sq views
        offset = 0
        for name, (params, targets) in groups.items():
            start = offset
            for i, p in enumerate(params):
                n = p.numel()
                region = slice(offset, offset + n)
                self._adopt(p, self.params, region)
                if targets is not None:
                    self._adopt(targets[i], self.targets, region)
                views = tuple(buf[region].view(p.shape) for buf in (self.grads, self.exp_avg, self.exp_avg_sq))
                self._views[id(p)] = views
                offset += n
            self.ranges[name] = region = slice(start, offset)
            self.steps[name] = steps = torch.zeros(len(params), **kw)
            self.groups[name] = (*(buf[region] for buf in self._buffers()), steps, steps[0])
        self._ptrs = [(t, t.data_ptr()) for t in self._members]

    def _buffers(self) -> tuple[torch.Tensor, ...]:
        return self.params, self.grads, self.exp_avg, self.exp_avg_sq

    def _adopt(self, t: torch.Tensor, buf: torch.Tensor, region: slice) -> None:
        view = buf[region].view(t.shape)
        view.copy_(t.detach())
        t.data = view
        self._members.append(t)

    @classmethod
    def of(cls, loss: nn.Module) -> FlatLayout:
        """The layout of a ``DDPGLoss`` / ``TD3Loss`` (built on first use, then the same
        object: kept on the loss, so the stepper and the target updater share it)."""
        layout = loss.__dict__.get("_torchrl_sc_flat")
        if layout is None:
            critic = "value_network" if hasattr(loss, "value_network_params") else "qvalue_network"
            groups = {}
            for name, key in (("actor", "actor_network"), ("critic", critic)):
                params = list(getattr(loss, f"{key}_params").values(True, True))
                targets = getattr(loss, f"target_{key}_params", None)
                groups[name] = (params, None if targets is None else list(targets.values(True, True)))
            layout = loss.__dict__["_torchrl_sc_flat"] = cls(groups)
        return layout

    def intact(self) -> bool:
        """Whether every tensor still lives where this layout put it."""
        return all(t.data_ptr() == ptr for t, ptr in self._ptrs)

    def grad(self, p: torch.Tensor) -> torch.Tensor:
        """The gradient view of parameter ``p``."""
        return self._views[id(p)][0]

    def bind_optimizer(self, name: str, optimizer: torch.optim.Optimizer) -> None:
        """Make ``optimizer``'s Adam state (a fresh one, or one just loaded) views of this
        layout's moment buffers, its ``"step"`` entries views of :attr:`steps` ``[name]``
        (the values are kept)."""
        params = [p for group in optimizer.param_groups for p in group["params"]]
        steps = self.steps[name]
        for i, p in enumerate(params):
            _, m, v = self._views[id(p)]
            state = optimizer.state[p]
            if state.get("exp_avg") is m and state.get("step") is not None and state["step"]._base is steps:
                continue
            if "exp_avg" in state:
                m.copy_(state["exp_avg"])
                v.copy_(state["exp_avg_sq"])
                steps[i] = float(state["step"])
            else:
                m.zero_(), v.zero_()
                steps[i] = 0.0
            state.update(exp_avg=m, exp_avg_sq=v, step=steps[i])

    def bound(self, name: str, optimizer: torch.optim.Optimizer) -> bool:
        """Whether ``optimizer``'s state is still this layout's (``load_state_dict`` replaces it)."""
        p = optimizer.param_groups[0]["params"][0]
        state = optimizer.state.get(p)
        return state is not None and state.get("exp_avg") is self._views[id(p)][1]


def flat_adam_(layout: FlatLayout, name: str, optimizer: torch.optim.Optimizer) -> bool:
    """One Adam step (``torch.optim.Adam``'s fused rule, its ``lr`` / ``betas`` / ``eps``
    read from ``optimizer`` now) on group ``name`` of ``layout``: one ``_fused_adam_`` call
    over the flat buffer (torch has the fused kernel for the CPU and CUDA). ``False``
    (nothing done) where the optimiser is not plain Adam on one parameter group.

    Args:
        layout: the loss's :class:`FlatLayout` (its gradient buffer holds the gradients).
        name: the group, ``"actor"`` or ``"critic"``.
        optimizer: that group's :class:`torch.optim.Adam` (its state becomes views of the
            layout's moment buffers on first use, or again after a ``load_state_dict``).

    Examples:
        >>> from torchrl_sc import DDPGAgent
        >>> agent = DDPGAgent(3, 1, backend="core")
        >>> layout = FlatLayout.of(agent.loss)
        >>> layout.grads.fill_(1.0)[:0].shape
        torch.Size([0])
        >>> before = layout.params.clone()
        >>> flat_adam_(layout, "critic", agent.critic_optim)
        True
        >>> step = before[layout.ranges["critic"]] - layout.params[layout.ranges["critic"]]
        >>> round(float(step.mean()), 6), agent.critic_optim.param_groups[0]["lr"]  # Adam's first step: lr
        (0.0005, 0.0005)
    """
    if len(optimizer.param_groups) != 1 or not isinstance(optimizer, torch.optim.Adam):
        return False
    group = optimizer.param_groups[0]
    if group["amsgrad"] or group["maximize"] or group["weight_decay"] or group.get("decoupled_weight_decay"):
        return False
    if not layout.bound(name, optimizer):
        layout.bind_optimizer(name, optimizer)
    params, grads, exp_avg, exp_avg_sq, steps, step = layout.groups[name]
    steps.add_(1)
    beta1, beta2 = group["betas"]
    torch._fused_adam_(
        [params],
        [grads],
        [exp_avg],
        [exp_avg_sq],
        [],
        [step],
        amsgrad=False,
        lr=group["lr"],
        beta1=beta1,
        beta2=beta2,
        weight_decay=0.0,
        eps=group["eps"],
        maximize=False,
        grad_scale=None,
        found_inf=None,
    )
    return True


def clip_flat_(grads: torch.Tensor, max_norm: float, *, sync_free: bool | None = None) -> None:
    """:func:`torch.nn.utils.clip_grad_norm_` on one flat gradient buffer: scale by
    ``max_norm / (norm + 1e-6)`` when that is below 1 (the factor in float32, as torch
    computes it).

    Args:
        grads: the flat gradients (e.g. ``layout.groups["critic"][1]``), clipped in place.
        max_norm: the largest total 2-norm.

    Keyword Args:
        sync_free: ``True``: the factor clamped to 1 on the device, the product always
            taken (no host read: what a CUDA graph can capture); ``False``: the norm read
            on the host, no product when nothing is clipped. The same numbers either way.
            ``None`` (default): ``False`` on the CPU, ``True`` elsewhere.

    Examples:
        >>> g = torch.full((4,), 10.0)  # norm 20
        >>> clip_flat_(g, 1.0)
        >>> round(float(g.norm()), 4)
        1.0
    """
    if sync_free is None:
        sync_free = grads.device.type != "cpu"
    total = torch.linalg.vector_norm(grads)
    if sync_free:
        grads.mul_(_clip_factor(total, max_norm).clamp_(max=1.0))
        return
    if grads.dtype == torch.float32:  # torch's float32 arithmetic, on the host
        coef = float(np.float32(max_norm) / (np.float32(total.item()) + np.float32(1e-6)))
    elif grads.dtype == torch.float64:
        coef = max_norm / (total.item() + 1e-6)
    else:
        coef = _clip_factor(total, max_norm).item()
    if coef < 1.0:
        grads.mul_(coef)


def _clip_factor(total: torch.Tensor, max_norm: float) -> torch.Tensor:
    """``max_norm / (total + 1e-6)`` on the device, as a true division (what the host forms
    compute; ``max_norm / tensor`` would multiply by a reciprocal); ``total`` is consumed."""
    return torch.full_like(total, max_norm).div_(total.add_(1e-6))


class _Layer(NamedTuple):
    """``act(norm(x @ w.T + b))``; ``w [out, in]`` or ``[m, out, in]``; views of the flat
    buffers, made once (``wt``: ``w`` transposed; ``bb``: the bias as the product's addend)."""

    w: torch.Tensor
    b: torch.Tensor | None
    gw: torch.Tensor | None
    gb: torch.Tensor | None
    act: str | None
    norm: tuple | None = None  # (gamma, beta, grad gamma, grad beta, eps)
    wt: torch.Tensor | None = None
    bb: torch.Tensor | None = None

    @classmethod
    def of(cls, w, b, gw, gb, act, norm=None) -> _Layer:
        stacked = w.ndim == 3
        wt = w.transpose(1, 2) if stacked else w.t()
        bb = None if b is None else (b.unsqueeze(1) if stacked else b)
        return cls(w, b, gw, gb, act, norm, wt, bb)


class _Stream(NamedTuple):
    """A first-layer stream: ``layer`` on input columns ``cols``, its outputs the next
    layer's input columns ``outs`` (``block``: the next layer's weight on those columns,
    transposed, and its gradient view)."""

    layer: _Layer
    cols: slice
    outs: slice
    block: tuple | None = None  # (w block, its transpose, grad block)


def _linear(h: torch.Tensor, layer: _Layer) -> torch.Tensor:
    if layer.w.ndim == 3:
        if h.ndim == 2:
            h = h.expand(layer.w.shape[0], *h.shape)
        return torch.baddbmm(layer.bb, h, layer.wt) if layer.b is not None else torch.bmm(h, layer.wt)
    return torch.addmm(layer.b, h, layer.wt) if layer.b is not None else torch.mm(h, layer.wt)


# MKL's sgemm is 2-3x slower for a product whose output has this few columns in the layout
# the passes ask for (weight gradients of the first layers, ``[out, 3 | 11]``, and the input
# gradient on the 3 action columns) than for its transpose: those run transposed (measured,
# docs/performance.md; the layout of a product, not a feature of one CPU)
_NARROW = 16


def _weight_grad_(layer: _Layer, g: torch.Tensor, h: torch.Tensor) -> None:
    """``layer``'s weight and bias gradients from output gradient ``g`` and input ``h``
    (the rows given), written into the flat gradient buffer."""
    _weight_grad_into(layer.gw, g, h)
    if layer.gb is not None:
        torch.sum(g, -2, out=layer.gb)


def _weight_grad_into(gw: torch.Tensor, g: torch.Tensor, h: torch.Tensor) -> None:
    if gw.ndim == 3:
        if h.ndim == 2:
            h = h.expand(gw.shape[0], *h.shape)
        if h.shape[-1] <= _NARROW:
            gw.copy_(torch.bmm(h.transpose(1, 2), g).transpose(1, 2))
        else:
            torch.bmm(g.transpose(1, 2), h, out=gw)
    elif h.shape[-1] <= _NARROW:
        gw.copy_(torch.mm(h.t(), g).t())
    else:
        torch.mm(g.t(), h, out=gw)


def _rows(t: torch.Tensor, rows: slice) -> torch.Tensor:
    """``t[..., rows, :]``, without an op when ``rows`` is all of them."""
    return t if rows == _ALL else t[..., rows, :]


_ALL = slice(None)


def _input_grad(g: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``g @ w`` (``w [out, in]`` or ``[m, out, in]``)."""
    if w.shape[-1] <= _NARROW:  # as the product with w's transpose, made contiguous
        wt = w.transpose(-1, -2).contiguous()
        return torch.bmm(g, wt.transpose(1, 2)) if w.ndim == 3 else torch.mm(g, wt.t())
    return torch.bmm(g, w) if w.ndim == 3 else torch.mm(g, w)


class _Saved(NamedTuple):
    """What :meth:`LeanNet.backward` needs from a :meth:`LeanNet.forward`: each stream's
    input, and per stream / later layer its LayerNorm's ``(input, mean, rstd)`` (or ``None``)
    and output."""

    inputs: list  # each stream's input
    rows: int  # the rows of the pass
    streams: list
    layers: list


class LeanNet:
    """Forward and backward passes of one network (or a stack of ``m``) whose parameters
    live in a :class:`FlatLayout`.

    Build with :meth:`from_module` from an ``nn.Sequential`` of ``Linear [-> LayerNorm]
    [-> ELU / ReLU / Tanh]`` groups or a :class:`~torchrl_sc.agents.ddpg.TwoStreamCritic`
    (possibly inside TensorDictModule / ValueOperator wrappers); a two-stream first layer
    is two streams on the observation and action columns.

    Args:
        streams: the first layer as one or more streams on column blocks of the input.
        layers: the layers after it.

    Keyword Args:
        shared_cols: leading input columns (the observation) that both halves of a paired
            pass share (:meth:`forward`'s ``shared_rows``).

    Examples:
        >>> from torchrl_sc import DDPGAgent
        >>> agent = DDPGAgent(11, 3, backend="core")
        >>> layout = FlatLayout.of(agent.loss)
        >>> critic = LeanNet.from_module(agent.critic, agent.loss.value_network_params, layout)
        >>> obs, action = torch.randn(5, 11), torch.randn(5, 3)
        >>> q, _ = critic.forward(torch.cat([obs, action], -1))
        >>> torch.allclose(q, agent.critic.module(obs, action), atol=1e-5)
        True
    """

    def __init__(self, streams: Sequence[_Stream], layers: Sequence[_Layer], *, shared_cols: int = 0) -> None:
        self.layers, self.shared_cols = list(layers), shared_cols
        self.streams = list(streams)
        if self.layers:
            nxt = self.layers[0]
            self.streams = [
                s._replace(
                    block=(
                        nxt.w[..., s.outs],
                        nxt.wt[..., s.outs, :],
                        None if nxt.gw is None else nxt.gw[..., s.outs],
                    )
                )
                for s in self.streams
            ]

    @classmethod
    def from_module(
        cls, module: nn.Module, params, layout: FlatLayout | None, *, shared_cols: int = 0
    ) -> LeanNet | None:
        """The passes of ``module`` (the architectures :meth:`MLPKernel.from_module
        <torchrl_sc.fast.kernel.MLPKernel.from_module>` reads) with the tensors of
        ``params`` (its parameter TensorDict, e.g. ``loss.value_network_params``, or the
        target's), gradients in ``layout`` (``None``: forward only); ``None`` for an
        unsupported architecture."""
        kernel = MLPKernel.from_module(module)
        if kernel is None:
            return None

        def grad(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if layout is None or t is None else layout.grad(t)

        def build(w_key, b_key, act, norm=None) -> _Layer:
            w, b = params.get(w_key), None if b_key is None else params.get(b_key)
            ln = None
            if norm is not None:
                gamma, beta = params.get(norm[0]), params.get(norm[1])
                ln = (gamma, beta, grad(gamma), grad(beta), norm[2])
            return _Layer.of(w, b, grad(w), grad(b), ACT_NAMES[act], ln)

        first, rest = kernel.layers[0], kernel.layers[1:]
        w = params.get(first.weight)
        k, o = w.shape[-1], w.shape[-2]
        streams = [_Stream(build(first.weight, first.bias, first.act, first.norm), slice(0, k), slice(0, o))]
        if first.stream is not None:  # the two-stream critic's action stream
            w2 = params.get(first.stream[0])
            cols, outs = slice(k, k + w2.shape[-1]), slice(o, o + w2.shape[-2])
            streams.append(_Stream(build(*first.stream, first.act), cols, outs))
        layers = [build(layer.weight, layer.bias, layer.act, layer.norm) for layer in rest]
        return cls(streams, layers, shared_cols=shared_cols)

    def first(self) -> LeanNet:
        """The first network of a stack as its own ``LeanNet`` (views; forward and input
        gradients only)."""

        def one(layer: _Layer) -> _Layer:
            norm = None if layer.norm is None else (layer.norm[0][0], layer.norm[1][0], None, None, layer.norm[4])
            return _Layer.of(layer.w[0], None if layer.b is None else layer.b[0], None, None, layer.act, norm)

        streams = [s._replace(layer=one(s.layer)) for s in self.streams]
        return LeanNet(streams, [one(layer) for layer in self.layers], shared_cols=self.shared_cols)

    @staticmethod
    def _post(layer: _Layer, z: torch.Tensor, save: bool) -> tuple[torch.Tensor, tuple | None]:
        """Norm and activation after the product ``z``, and what the backward needs."""
        norm = None
        if layer.norm is not None:
            gamma, beta, _, _, eps = layer.norm
            if gamma.ndim == 2:  # a stack: native_layer_norm's affine is one vector
                y, mean, rstd = torch.native_layer_norm(z, [z.shape[-1]], None, None, eps)
                y = torch.addcmul(beta.unsqueeze(1), y, gamma.unsqueeze(1))
            else:
                y, mean, rstd = torch.native_layer_norm(z, [z.shape[-1]], gamma, beta, eps)
            norm, z = (z, mean, rstd), y
        out = _act_(z, layer.act)
        return out, ((norm, out) if save else None)

    def _shared(self, s: _Stream, shared_rows: int) -> bool:
        return bool(shared_rows) and s.cols.stop <= self.shared_cols

    @torch.no_grad()
    def forward(
        self, x: torch.Tensor | Sequence[torch.Tensor], *, save: bool = True, shared_rows: int = 0
    ) -> tuple[torch.Tensor, _Saved | None]:
        """The output for inputs ``x`` ``[N, in]`` (``[m, N, in]`` or a shared ``[N, in]``
        for a stack), or each stream's own input (its columns of ``x``), and what
        :meth:`backward` needs (``None`` when ``save=False``); no autograd graph.

        Keyword Args:
            shared_rows: with ``N = 2 * shared_rows``, the two halves share their first
                :attr:`shared_cols` columns: a stream reading only those runs on the
                first half and serves both (the DDPG pass on replayed and actor actions;
                given per stream, that stream's input has the first half's rows only).
        """
        per_stream = not isinstance(x, torch.Tensor)
        inputs = list(x) if per_stream else [x[..., s.cols] for s in self.streams]
        rows = 2 * shared_rows if shared_rows else max(t.shape[-2] for t in inputs)
        outs = []
        entries = []
        for i, s in enumerate(self.streams):
            if not per_stream and self._shared(s, shared_rows):
                inputs[i] = inputs[i][..., :shared_rows, :]
            h, entry = self._post(s.layer, _linear(inputs[i], s.layer), save)
            outs.append(h)
            entries.append(entry)
        saved = _Saved(inputs, rows, entries, []) if save else None
        if not self.layers:
            return outs[0], saved
        nxt = self.layers[0]
        if len(self.streams) == 1:
            z = _linear(outs[0], nxt)
        else:  # the next layer's product per stream's block of its input columns
            order = sorted(range(len(outs)), key=lambda i: -outs[i].shape[-2])
            wt = self.streams[order[0]].block[1]
            z = torch.baddbmm(nxt.bb, outs[order[0]], wt) if wt.ndim == 3 else torch.addmm(nxt.b, outs[order[0]], wt)
            for i in order[1:]:
                wt = self.streams[i].block[1]
                if outs[i].shape[-2] == z.shape[-2]:
                    z = z.baddbmm_(outs[i], wt) if wt.ndim == 3 else z.addmm_(outs[i], wt)
                else:  # a shared stream: its product added to both halves
                    part = torch.bmm(outs[i], wt) if wt.ndim == 3 else torch.mm(outs[i], wt)
                    z.view(*z.shape[:-2], 2, shared_rows, z.shape[-1]).add_(part.unsqueeze(-3))
        h, entry = self._post(nxt, z, save)
        if saved is not None:
            saved.layers.append(entry)
        for layer in self.layers[1:]:
            h, entry = self._post(layer, _linear(h, layer), save)
            if saved is not None:
                saved.layers.append(entry)
        return h, saved

    @staticmethod
    def _through(layer: _Layer, g: torch.Tensor, entry: tuple, rows: slice | None) -> torch.Tensor:
        """From the gradient of ``layer``'s output to that of its product, through the
        activation and the LayerNorm (its affine gradients from ``rows``; ``None``: none)."""
        norm, out = entry
        g = _act_backward(g, out, layer.act)
        if norm is None:
            return g
        z, mean, rstd = norm
        gamma, beta, g_gamma, g_beta, _ = layer.norm
        shape = [z.shape[-1]]
        if gamma.ndim == 2:  # a stack: the affine by hand
            if rows is not None:
                xhat = (z[..., rows, :] - mean[..., rows, :]).mul_(rstd[..., rows, :])
                torch.sum(g[..., rows, :] * xhat, -2, out=g_gamma)
                torch.sum(g[..., rows, :], -2, out=g_beta)
            return _LN_BACKWARD(g * gamma.unsqueeze(1), z, shape, mean, rstd, None, None, [True, False, False])[0]
        if rows == slice(None):
            gz, dg, db = _LN_BACKWARD(g, z, shape, mean, rstd, gamma, beta, [True, True, True])
            g_gamma.copy_(dg), g_beta.copy_(db)
            return gz
        if rows is not None:
            _, dg, db = _LN_BACKWARD(g[rows], z[rows], shape, mean[rows], rstd[rows], gamma, beta, [False, True, True])
            g_gamma.copy_(dg), g_beta.copy_(db)
        return _LN_BACKWARD(g, z, shape, mean, rstd, gamma, beta, [True, False, False])[0]

    @torch.no_grad()
    def backward(
        self,
        saved: _Saved,
        g: torch.Tensor,
        *,
        weight_rows: slice | None = slice(None),
        input_rows: slice | None = None,
        input_cols: slice | None = None,
    ) -> torch.Tensor | None:
        """Gradients of ``sum(out * g)`` after :meth:`forward` (its ``saved``).

        Keyword Args:
            weight_rows: rows whose gradient counts towards the weights (written into the
                flat gradient buffer); ``None``: no weight gradients. After a paired
                forward (``shared_rows``) it must be the first half.
            input_rows, input_cols: rows / columns of the input gradient to return
                (``None`` rows: none); a shared stream's columns cannot be asked for.
        """
        rows = weight_rows
        layer_outs = [entry[1] for entry in saved.layers]
        for i in range(len(self.layers) - 1, 0, -1):
            layer = self.layers[i]
            gz = self._through(layer, g, saved.layers[i], rows)
            if rows is not None:
                _weight_grad_(layer, _rows(gz, rows), _rows(layer_outs[i - 1], rows))
            g = _input_grad(gz, layer.w)
        stream_grads = []
        if self.layers:
            nxt = self.layers[0]
            gz = self._through(nxt, g, saved.layers[0], rows)
            for s, (_, h) in zip(self.streams, saved.streams):
                w_block, _, gw = s.block
                if rows is not None:
                    _weight_grad_into(gw, _rows(gz, rows), _rows(h, rows))
                n = h.shape[-2]  # a shared stream: its (first-half) rows only
                stream_grads.append(_input_grad(gz[..., :n, :] if n != gz.shape[-2] else gz, w_block))
            if rows is not None and nxt.gb is not None:
                torch.sum(_rows(gz, rows), -2, out=nxt.gb)
        else:
            stream_grads = [g]
        parts = []
        cols = slice(*(input_cols or slice(None)).indices(self.streams[-1].cols.stop)[:2])
        for s, entry, gs, xs in zip(self.streams, saved.streams, stream_grads, saved.inputs):
            gz = self._through(s.layer, gs, entry, rows)
            if rows is not None:
                _weight_grad_(s.layer, _rows(gz, rows), _rows(xs, rows))
            lo, hi = max(cols.start, s.cols.start), min(cols.stop, s.cols.stop)
            if input_rows is None or lo >= hi:
                continue
            if gz.shape[-2] != saved.rows:
                raise ValueError("input_cols: the input gradient of a shared stream is not computed")
            w = s.layer.w[..., lo - s.cols.start : hi - s.cols.start]
            parts.append(_input_grad(gz[..., input_rows, :], w))
        if input_rows is None:
            return None
        return parts[0] if len(parts) == 1 else torch.cat(parts, -1)
