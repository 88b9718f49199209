"""Leaner Adam steps and target updates for the fused steppers (:mod:`torchrl_sc.fast`).

Both lean on private torch / torchrl APIs (``torch._fused_adam_``, ``SoftUpdate``'s
``_sources`` / ``_targets``), which is why they live in the optional backend; both are
tested equal to :class:`torch.optim.Adam` and :class:`~torchrl.objectives.SoftUpdate`
(``tests/test_fast_paths.py``) and measured against them in ``docs/performance.md``.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.optim.optimizer as _optim_module
from torchrl.objectives import SoftUpdate

from torchrl_sc.fast._warn import info_once
from torchrl_sc.optim import make_adam

__all__ = ["ForeachSoftUpdate", "LeanAdam", "clip_grad_norm_", "lean_adam", "optimizer_step"]


class LeanAdam(torch.optim.Adam):
    """:class:`torch.optim.Adam` (``fused=True``) whose :meth:`step` skips the per-call
    Python set-up once the state exists.

    ``torch.optim.Adam.step`` regroups the parameters, grads and states by device and dtype
    on every call; for the small networks of ERL-style updates that bookkeeping costs more
    than the fused kernel itself (``docs/performance.md``). This subclass caches the per-group tensor lists after the first step and then calls the
    same fused kernel (``torch._fused_adam_``) directly: identical update rule, state and
    ``state_dict``. It falls back to the parent's ``step`` whenever the cache cannot be
    used (closure, a parameter without ``.grad``, AMSGrad / maximize / weight decay /
    capturable / differentiable settings, states replaced by ``load_state_dict``, inside
    ``torch.compile``).

    Examples:
        >>> p = torch.zeros(3, requires_grad=True)
        >>> opt = LeanAdam([p], lr=0.1, fused=True)
        >>> for _ in range(2):
        ...     p.grad = torch.ones(3); opt.step()
        >>> p.detach()
        tensor([-0.2000, -0.2000, -0.2000])
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._lean: list[tuple] | None = None

    def _build_cache(self) -> list[tuple] | None:
        cache = []
        for group in self.param_groups:
            if (
                group["amsgrad"]
                or group["maximize"]
                or group["weight_decay"]
                or group["capturable"]
                or group["differentiable"]
                or not group["fused"]
                or group.get("decoupled_weight_decay", False)
            ):
                return None
            params = [p for p in group["params"]]
            states = [self.state.get(p) for p in params]
            if any(p.device.type != "cpu" for p in params):
                info_once("torchrl_sc.fast: LeanAdam's cached step is CPU only; the fused torch Adam step runs")
                return None
            if any(
                not st or "exp_avg" not in st or p.dtype != torch.float32 or p.device.type != "cpu"
                for p, st in zip(params, states)
            ):
                return None
            if len({float(st["step"]) for st in states}) != 1:
                return None
            # one tensor of step counts per group, the states' "step" entries 0-dim views
            # of it: one add per step instead of a foreach add, which on CPU is a Python
            # loop of per-tensor adds (~4 us each)
            flat = torch.stack([st["step"] for st in states])
            for i, st in enumerate(states):
                st["step"] = flat[i]
            cache.append(
                (
                    group,
                    params,
                    [st["exp_avg"] for st in states],
                    [st["exp_avg_sq"] for st in states],
                    [st["step"] for st in states],
                    flat,
                )
            )
        return cache

    @torch.no_grad()
    def step(self, closure=None):  # type: ignore[override]
        if closure is None and self._lean_step():
            return None
        loss = super().step(closure)
        self._lean = self._build_cache()
        return loss

    def _lean_step(self) -> bool:
        """The cached fused step; ``False`` (nothing done) when the cache cannot be used."""
        # under torch.compile the parent's step is what dynamo knows how to trace
        if self._lean is None or torch.compiler.is_compiling():
            return False
        grads = [[p.grad for p in entry[1]] for entry in self._lean]
        if any(g is None for gs in grads for g in gs) or not self._states_unchanged():
            return False
        with torch.no_grad():
            for (group, params, exp_avgs, exp_avg_sqs, steps, flat), gs in zip(self._lean, grads):
                beta1, beta2 = group["betas"]
                flat.add_(1)
                torch._fused_adam_(
                    params,
                    gs,
                    exp_avgs,
                    exp_avg_sqs,
                    [],
                    steps,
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

    def _states_unchanged(self) -> bool:
        first_group = self._lean[0]
        st = self.state.get(first_group[1][0])
        return st is not None and st.get("exp_avg") is first_group[2][0] and st.get("step") is first_group[4][0]

    def zero_grad(self, set_to_none: bool = True) -> None:
        """:meth:`torch.optim.Optimizer.zero_grad`; ``set_to_none=True`` (the default) is a
        plain loop here, without the parent's profiler label and set-up."""
        if not set_to_none or torch.compiler.is_compiling():
            return super().zero_grad(set_to_none)
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        self._lean = None

    def add_param_group(self, param_group: dict) -> None:
        super().add_param_group(param_group)
        self._lean = None


def clip_grad_norm_(params: list[torch.Tensor], max_norm: float) -> None:
    """:func:`torch.nn.utils.clip_grad_norm_` (2-norm) with the same arithmetic and result,
    without its per-call regrouping of the gradients by device and dtype, which costs more
    than the norm of a small critic's gradients (``docs/performance.md``).

    The total norm is ``vector_norm(stack(_foreach_norm(grads)))`` and the factor
    ``max_norm / (norm + 1e-6)``, both as torch computes them. On the CPU the factor is
    compared with 1 on the host and the gradients are left untouched when it is not below 1
    (torch multiplies them by the clamped factor, 1.0: the same values); on other devices
    the clamped factor is applied without a host sync, as torch does.

    Args:
        params: tensors whose ``.grad`` is clipped in place (those without one are skipped).
        max_norm: the largest total gradient norm.

    Examples:
        >>> p = torch.zeros(4, requires_grad=True)
        >>> p.grad = torch.full((4,), 10.0)  # norm 20
        >>> clip_grad_norm_([p], 1.0)
        >>> round(float(p.grad.norm()), 4)
        1.0
    """
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    coef = max_norm / (total + 1e-6)
    if total.device.type != "cpu":
        torch._foreach_mul_(grads, torch.clamp(coef, max=1.0))
    elif coef.item() < 1.0:
        torch._foreach_mul_(grads, coef)


def optimizer_step(optimizer: torch.optim.Optimizer) -> None:
    """``optimizer.step()``; for a :class:`LeanAdam` with no step hooks and no patched
    ``step`` (an LR scheduler's counter), its cached fused step without
    ``torch.optim``'s per-call wrapper (profiler label and hook dispatch). The update is
    the same.

    Examples:
        >>> p = torch.zeros(2, requires_grad=True)
        >>> opt = lean_adam([p], lr=0.1)
        >>> for _ in range(3):
        ...     p.grad = torch.ones(2); optimizer_step(opt)
        >>> p.detach()
        tensor([-0.3000, -0.3000])
    """
    if (
        isinstance(optimizer, LeanAdam)
        and not torch.compiler.is_compiling()
        and "step" not in optimizer.__dict__
        and not optimizer._optimizer_step_pre_hooks
        and not optimizer._optimizer_step_post_hooks
        and not _optim_module._global_optimizer_pre_hooks
        and not _optim_module._global_optimizer_post_hooks
        and optimizer._lean_step()
    ):
        return
    optimizer.step()


def lean_adam(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
    """:class:`LeanAdam` (fused), or the core's Adam where fused Adam is not available.

    Examples:
        >>> opt = lean_adam([torch.zeros(3, requires_grad=True)], lr=1e-3)
        >>> type(opt).__name__
        'LeanAdam'
    """
    params = list(params)
    try:
        return LeanAdam(params, lr=lr, fused=True)
    except (RuntimeError, ValueError, TypeError):  # pragma: no cover - builds without fused Adam
        return make_adam(params, lr)


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate` (``target <- lerp(target, source,
    tau)``) as one ``torch._foreach_lerp_`` over all target parameters.

    ``SoftUpdate.step`` walks the source / target TensorDicts and checks them on every call,
    once per env frame in ERL (``docs/performance.md``). The leaf
    lists are collected once (the targets are updated in place, as by the parent) and the
    same lerp runs as a single foreach call. ``tau`` / ``eps``, ``init_`` and
    ``state_dict`` are the parent's.

    Examples:
        >>> from torchrl_sc import DDPGAgent
        >>> agent = DDPGAgent(3, 1)
        >>> updater = ForeachSoftUpdate(agent.loss, tau=0.001)
        >>> updater.step()
    """

    _pairs: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def _leaf_pairs(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        sources, targets = [], []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            for leaf in source.keys(True, True):
                t = target.get(leaf)
                if t.requires_grad:
                    raise RuntimeError("the target parameter is part of a graph.")
                sources.append(source.get(leaf).data)
                targets.append(t.data)
        return sources, targets

    @torch.no_grad()
    def step(self) -> None:
        if not self.initialized:
            return super().step()  # raises the parent's error
        if self._pairs is None:
            self._pairs = self._leaf_pairs()
        sources, targets = self._pairs
        torch._foreach_lerp_(targets, sources, 1 - self.eps)
