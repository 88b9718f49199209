"""The population's forward as batched matrix products (:mod:`torchrl_sc.backends` slot
``"population"``): for actors that are an ``nn.Sequential`` of ``Linear`` / 1-D
``LayerNorm`` / Tanh / ReLU / ELU layers (the paper's), each layer is one batched product
over the stacked weights instead of :func:`torch.vmap` over a module call, whose set-up
dominates for the small actors and batches of population evaluation
(``docs/performance.md``); with the native kernels on, a no-gradient forward is one call of
:func:`torchrl_sc.fast.native.stacked_mlp`. Other architectures keep the core's vmap, with
a one-time INFO line. Tested equal to the vmapped forward
(``tests/test_fast_paths.py``).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torch import nn

import torchrl_sc.fast.native as native
from torchrl_sc.fast._warn import info_once

__all__ = ["BatchedMatmulPopulation"]


class BatchedMatmulPopulation:
    """The ``"population"`` backend: :meth:`forward` and :meth:`policy` for the templates it
    covers, ``None`` (after a one-time warning) for the others.

    Examples:
        >>> from torchrl_sc.population import Population, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(5, 2), n=3)
        >>> obs = torch.randn(3, 4, 5)
        >>> fast = BatchedMatmulPopulation().forward(pop.template, pop.params, obs, per_individual=True)
        >>> torch.allclose(fast, pop._vmapped_each(pop.params, obs), atol=1e-6)
        True
    """

    def __init__(self) -> None:
        self._plans: weakref.WeakKeyDictionary[nn.Module, list[tuple] | None] = weakref.WeakKeyDictionary()

    def plan(self, template: nn.Module) -> list[tuple] | None:
        """``template``'s layers (cached per template), or ``None`` if not covered."""
        if template not in self._plans:
            plan = self._plans[template] = _mlp_plan(template)
            if plan is None:
                info_once(
                    f"torchrl_sc.fast: the population's actor ({type(template).__name__}) is not an nn.Sequential of "
                    "Linear / LayerNorm / Tanh-ReLU-ELU layers; its forward runs through torch.vmap",
                )
        return self._plans[template]

    def covers(self, template: nn.Module) -> bool:
        """Whether :meth:`forward` runs ``template`` (else the core's vmap does)."""
        return self.plan(template) is not None

    def forward(
        self, template: nn.Module, params: TensorDictBase, obs: torch.Tensor, *, per_individual: bool
    ) -> torch.Tensor | None:
        """:meth:`~torchrl_sc.population.Population.forward` / ``apply`` (differentiable)."""
        plan = self.plan(template)
        return None if plan is None else _mlp_forward(plan, params, obs, per_individual=per_individual)

    def policy(self, template: nn.Module, params: TensorDictBase) -> Callable[[torch.Tensor], torch.Tensor] | None:
        """:meth:`~torchrl_sc.population.Population.batched_policy`'s function (lookups once)."""
        plan = self.plan(template)
        return None if plan is None else _mlp_inference(plan, params)


_ACTIVATIONS = {nn.Tanh: torch.tanh, nn.ReLU: torch.relu, nn.ELU: torch.nn.functional.elu}


def _mlp_plan(net: nn.Module) -> list[tuple] | None:
    """The layers of an ``nn.Sequential`` of ``Linear`` / 1-D ``LayerNorm`` / Tanh / ReLU /
    ELU (default arguments), or ``None`` for any other architecture (then the population
    runs through ``torch.vmap``)."""
    if not isinstance(net, nn.Sequential):
        return None
    plan: list[tuple] = []
    for name, layer in net.named_children():
        if isinstance(layer, nn.Linear):
            plan.append(("linear", name, layer.bias is not None))
        elif isinstance(layer, nn.LayerNorm):
            if len(layer.normalized_shape) != 1 or not layer.elementwise_affine or getattr(layer, "bias", None) is None:
                return None
            plan.append(("layer_norm", name, layer.normalized_shape[0], layer.eps))
        elif type(layer) in _ACTIVATIONS and not getattr(layer, "inplace", False):
            if isinstance(layer, nn.ELU) and layer.alpha != 1.0:
                return None
            plan.append(("act", _ACTIVATIONS[type(layer)]))
        else:
            return None
    return plan


def _mlp_forward(plan: list[tuple], params: TensorDictBase, obs: torch.Tensor, *, per_individual: bool) -> torch.Tensor:
    """Every individual's MLP as batched matrix products over the stacked weights.

    Same result as the vmapped ``functional_call`` (up to float rounding) with a handful
    of kernels per layer and no per-call vmap set-up, which dominates for the small actors
    and batches of population evaluation (and keeps autograd simple for the batched
    operators). ``obs``: ``[m, ..., d]`` (per individual) or ``[..., d]`` (shared).
    """
    # the native stack only where no gradient can be needed
    grad = torch.is_grad_enabled() and (obs.requires_grad or any(t.requires_grad for t in params.values(True, True)))
    if per_individual:
        return _mlp_inference(plan, params, use_native=not grad)(obs)
    m = params.batch_size[0]
    if not grad and native.available():  # shared inputs: read once by every network
        x = obs.reshape(-1, obs.shape[-1])
        out = _mlp_inference(plan, params)(x.expand(m, *x.shape))
        return out.reshape(m, *obs.shape[:-1], out.shape[-1])
    lead = obs.shape[:-1]
    h = obs.reshape(-1, obs.shape[-1])  # [T, d], broadcast against [m, d, o] below
    fused_tanh = _fused_tanh_steps(plan)
    for i, step in enumerate(plan):
        kind = step[0]
        if kind == "linear":
            w = params.get((step[1], "weight"))
            if step[2]:
                bias = params.get((step[1], "bias"))[:, None, :]
                h = (
                    torch.baddbmm(bias, h, w.transpose(1, 2))
                    if h.ndim == 3
                    else torch.matmul(h, w.transpose(1, 2)) + bias
                )
            else:
                h = torch.matmul(h, w.transpose(1, 2))
        elif kind == "layer_norm":
            if h.ndim == 2:
                h = h.expand(m, *h.shape)
            g = params.get((step[1], "weight"))[:, None, :]
            b = params.get((step[1], "bias"))[:, None, :]
            h = native.layer_norm_tanh(h, g, b, step[3], tanh=i + 1 in fused_tanh)  # native without autograd
        elif i not in fused_tanh:
            if h.ndim == 2:
                h = h.expand(m, *h.shape)
            h = step[1](h)
    if h.ndim == 2:
        h = h.expand(m, *h.shape)
    return h.reshape(m, *lead, h.shape[-1])


def _mlp_inference(
    plan: list[tuple], params: TensorDictBase, *, use_native: bool = True
) -> Callable[[torch.Tensor], torch.Tensor]:
    """:func:`_mlp_forward` for per-individual observations ``[m, ..., d]`` as a function
    with the parameter lookups (TensorDict gets, broadcast views) done once: a batched env
    step calls the population's policy with ~10 rows, where each lookup costs as much as the
    arithmetic. Differentiable (the batched operators train through it); where no gradient
    is needed and ``use_native`` (the default), the whole stack is one call of
    :func:`torchrl_sc.fast.native.stacked_mlp` when the native kernels are available."""
    m = params.batch_size[0]
    ops: list[tuple] = []
    fused_tanh = _fused_tanh_steps(plan)
    for i, step in enumerate(plan):
        if step[0] == "linear":
            wt = params.get((step[1], "weight")).transpose(1, 2)
            bias = params.get((step[1], "bias"))[:, None, :] if step[2] else None
            ops.append(("linear", wt, bias))
        elif step[0] == "layer_norm":
            w, b = params.get((step[1], "weight"))[:, None, :], params.get((step[1], "bias"))[:, None, :]
            ops.append(("layer_norm", step[2], step[3], w, b, i + 1 in fused_tanh))
        elif i not in fused_tanh:
            ops.append(("act", step[1]))

    layers = _native_layers(plan, params) if use_native else None
    fast = native.stacked_mlp(layers) if layers is not None else None
    tensors = [t for op in ops for t in op[1:] if isinstance(t, torch.Tensor)]

    def policy(obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[1:-1]
        if (
            fast is not None
            and obs.dtype == torch.float32
            and not (torch.is_grad_enabled() and (obs.requires_grad or any(t.requires_grad for t in tensors)))
        ):  # the whole stack in one native call (torchrl_sc.fast.native.stacked_mlp)
            out = fast(obs.reshape(m, -1, obs.shape[-1]))
            return out.reshape(m, *lead, out.shape[-1])
        x = h = obs.reshape(m, -1, obs.shape[-1])
        for op in ops:
            if op[0] == "linear":
                h = torch.matmul(h, op[1]) if op[2] is None else torch.baddbmm(op[2], h, op[1])
            elif op[0] == "layer_norm":  # in place when native: never on the caller's obs
                h = native.layer_norm_tanh(h.clone() if h is x else h, op[3], op[4], op[2], tanh=op[5])
            else:
                h = op[1](h)
        return h.reshape(m, *lead, h.shape[-1])

    return policy


_NATIVE_ACTIVATIONS = {torch.tanh: "tanh", torch.relu: "relu", torch.nn.functional.elu: "elu"}


def _native_layers(plan: list[tuple], params: TensorDictBase) -> list[tuple] | None:
    """The plan as :func:`torchrl_sc.fast.native.stacked_mlp` layers (see
    :func:`~torchrl_sc.fast.native.mlp_layers`), or ``None`` for other orders."""
    steps = []
    for step in plan:
        if step[0] == "linear":
            steps.append(
                ("linear", params.get((step[1], "weight")), params.get((step[1], "bias")) if step[2] else None)
            )
        elif step[0] == "layer_norm":
            steps.append(("layer_norm", params.get((step[1], "weight")), params.get((step[1], "bias")), step[3]))
        else:
            steps.append(("act", _NATIVE_ACTIVATIONS.get(step[1])))
    return native.mlp_layers(steps)


def _fused_tanh_steps(plan: list[tuple]) -> set[int]:
    """Indices of the tanh steps that directly follow a LayerNorm (the paper's actor:
    ``Linear -> LayerNorm -> Tanh``): :func:`torchrl_sc.fast.native.layer_norm_tanh` applies them
    with the LayerNorm, in one native pass when no gradient is needed."""
    return {
        i
        for i in range(1, len(plan))
        if plan[i][0] == "act" and plan[i][1] is torch.tanh and plan[i - 1][0] == "layer_norm"
    }
