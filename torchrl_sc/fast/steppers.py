"""Fused DDPG / TD3 steppers: subclasses of the core's TorchRL steppers that run the same
losses on the same parameters through :class:`~torchrl_sc.fast.fused.FusedActorCritic`
(hand-written critic backward, the critic evaluated on replayed and actor actions in one
call, for the authors' two-stream critic with its state part once,
:class:`~torchrl_sc.fast.paired.PairedCriticPass`; the twin critics as batched matmuls), with :class:`~torchrl_sc.fast.optim.LeanAdam`
and :class:`~torchrl_sc.fast.optim.ForeachSoftUpdate`.

Registered by :func:`torchrl_sc.fast.enable` for the agents' ``"ddpg_stepper"`` /
``"td3_stepper"`` slots. Where the fused path does not cover the networks, the loss or a
batch, they warn once (:class:`~torchrl_sc.fast.FastPathWarning`) and run the parent's
TorchRL path.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import SoftUpdate

from torchrl_sc.agents.ddpg import DDPGOptimizationStepper
from torchrl_sc.agents.td3 import TD3Stepper
from torchrl_sc.fast._warn import info_once
from torchrl_sc.fast.fused import FusedActorCritic
from torchrl_sc.fast.optim import ForeachSoftUpdate, clip_grad_norm_, lean_adam, optimizer_step

__all__ = ["FusedDDPGStepper", "FusedTD3Stepper"]


class _FusedMixin:
    """What the fused DDPG and TD3 steppers share: building the fused pieces, the lean
    optimiser and target updater, the warnings when they do not apply."""

    _fused: FusedActorCritic | None = None
    _name = ""

    def _init_fused(self, loss, critic_network: nn.Module, *, why_not: str = "") -> None:
        self._fused, reason = (None, why_not) if why_not else FusedActorCritic.from_loss(loss, critic_network)
        if self._fused is None:
            info_once(
                f"torchrl_sc.fast: the fused {self._name} update does not apply ({reason}); "
                f"the TorchRL {self._name} loss runs instead"
            )

    def _parts(self, batch: TensorDictBase) -> tuple[torch.Tensor, ...] | None:
        parts = self._fused.unpack(batch) if self._fused is not None else None
        if parts is None and self._fused is not None:
            info_once(
                f"torchrl_sc.fast: the fused {self._name} update does not apply to this batch (not a flat [B] "
                "batch, or the value estimator is no longer TD(0)); the TorchRL loss runs for it"
            )
        return parts

    @staticmethod
    def make_optimizer(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Optimizer:
        """:class:`~torchrl_sc.fast.optim.LeanAdam` (fused Adam without per-step set-up)."""
        return lean_adam(params, lr)

    @staticmethod
    def make_target_updater(loss, tau: float) -> SoftUpdate:
        """:class:`~torchrl_sc.fast.optim.ForeachSoftUpdate` (one foreach lerp)."""
        return ForeachSoftUpdate(loss, tau=tau)

    @property
    def fused_actor_critic(self) -> FusedActorCritic | None:
        """The fused path's pieces (``None`` when the TorchRL loss path runs)."""
        return self._fused

    @property
    def fused(self) -> bool:  # type: ignore[override]
        """Whether updates run through the fused path."""
        return self._fused is not None

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)  # type: ignore[misc]
        if self._fused is not None:  # in case a tensor was replaced
            self._fused.clear_cache()


class FusedDDPGStepper(_FusedMixin, DDPGOptimizationStepper):
    """:class:`~torchrl_sc.agents.ddpg.DDPGOptimizationStepper` with ``DDPGLoss`` +
    backward + clipping + both Adam steps fused (the same math: the actor loss sees the
    critic before this update's critic step, as in the summed backward).

    ``compile=True`` compiles the parent's TorchRL-loss update instead (with a warning).

    Examples:
        >>> import torchrl_sc.fast
        >>> from torchrl_sc import DDPGAgent
        >>> DDPGAgent(3, 1, backend="fast").stepper.fused
        True
    """

    _name = "DDPG"

    def __init__(self, loss, actor_optim, critic_optim, **kwargs) -> None:
        super().__init__(loss, actor_optim, critic_optim, **kwargs)
        self._init_fused(
            loss, loss.value_network, why_not="compile=True compiles the TorchRL loss" if self.compiled else ""
        )

    def _apply_gradients(self) -> None:
        if self.critic_grad_clip is not None:
            clip_grad_norm_(self._critic_params, self.critic_grad_clip)
        if self.actor_grad_clip is not None:
            clip_grad_norm_(self._actor_params, self.actor_grad_clip)
        optimizer_step(self.critic_optim)
        optimizer_step(self.actor_optim)
        self.actor_optim.zero_grad(set_to_none=True)
        self.critic_optim.zero_grad(set_to_none=True)

    def _fused_update(self, parts: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        f, loss = self._fused, self.loss
        obs, action, next_obs, reward, terminated = parts
        batch = obs.shape[0]
        with torch.no_grad():
            next_action = f.actor_inference(loss.target_actor_network_params, next_obs)
            target = f.td_target(loss.target_value_network_params, next_obs, next_action, reward, terminated)
        actor_action, actor_cache = f.actor_forward(loss.actor_network_params, obs)
        weights = f.critic_weights(loss.value_network_params)
        paired = f.paired if f.paired is not None and f.paired.applies(weights) else None
        if paired is not None:  # two-stream critic: its state stream once for both halves
            q_all, cache = paired.forward(weights, obs, action, actor_action)
        else:
            x = torch.cat([torch.cat([obs, action], -1), torch.cat([obs, actor_action.detach()], -1)])
            q_all, cache = f.critic.forward(weights, x)
        q, q_actor = q_all[:batch], q_all[batch:]
        diff = q - target
        grad_q = torch.cat([diff * (2.0 / batch), torch.full_like(q_actor, -1.0 / batch)])
        if paired is not None:
            grads, grad_x = paired.backward(weights, cache, grad_q)
        else:
            grads, grad_x = f.critic.backward(
                weights,
                cache,
                grad_q,
                weight_rows=batch,
                input_rows=slice(batch, None),
                input_cols=slice(f.obs_dim, None),
            )
        f.set_grads(weights, grads)
        f.actor_backward(loss.actor_network_params, actor_action, actor_cache, grad_x)
        self._apply_gradients()
        td_error = diff.squeeze(-1).pow(2)
        return -q_actor.mean(), td_error.mean(), q.squeeze(-1), td_error

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        parts = self._parts(sub_batch)
        if parts is None:
            return super().step(trainer, sub_batch)
        loss_actor, loss_value, pred_value, td_error = self._fused_update(parts)
        sub_batch.set(self.loss.tensor_keys.priority, td_error, inplace=True)  # as DDPGLoss does
        self.num_updates += 1
        return TensorDict(loss_actor=loss_actor, loss_value=loss_value, pred_value=pred_value)


class FusedTD3Stepper(_FusedMixin, TD3Stepper):
    """:class:`~torchrl_sc.agents.td3.TD3Stepper` with fused critic and actor steps
    (``TD3Loss``'s value and actor losses on the same parameters, hand-written critic
    backward, the twin critics as batched matmuls, the actor loss evaluating only the first
    critic, which is all ``TD3Loss`` uses of it).

    Examples:
        >>> import torchrl_sc.fast
        >>> from torchrl_sc import TD3Agent
        >>> TD3Agent(3, 1, backend="fast").stepper.fused
        True
    """

    _name = "TD3"

    def __init__(self, optimizer_actor, optimizer_critic, target_updater: SoftUpdate, **kwargs) -> None:
        super().__init__(optimizer_actor, optimizer_critic, target_updater, **kwargs)
        self._init_fused(self.loss, self.loss.qvalue_network)

    def _clip(self, trainer, optimizer: torch.optim.Optimizer) -> None:
        clip_norm = getattr(trainer, "clip_norm", None)
        if clip_norm is None:
            return
        params = list(self._params(optimizer))
        if getattr(trainer, "clip_grad_norm", True):
            clip_grad_norm_(params, clip_norm)
        else:
            torch.nn.utils.clip_grad_value_(params, clip_norm)

    def fused_critic_step(self, parts: tuple[torch.Tensor, ...], trainer=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``TD3Loss.value_loss`` (target smoothing, clipped double-Q, summed MSE of both
        critics) + backward + critic Adam step. Returns the loss and the per-sample TD
        error ``[2, B]``."""
        f, loss = self._fused, self.loss
        obs, action, next_obs, reward, terminated = parts
        noise = (torch.randn_like(action) * loss.policy_noise).clamp(-loss.noise_clip, loss.noise_clip)
        with torch.no_grad():
            next_action = f.actor_inference(loss.target_actor_network_params, next_obs)
            next_action = (next_action + noise).clamp(loss.min_action, loss.max_action)
            target = f.td_target(loss.target_qvalue_network_params, next_obs, next_action, reward, terminated)
        weights = f.critic_weights(loss.qvalue_network_params)
        q, cache = f.critic.forward(weights, torch.cat([obs, action], -1))
        diff = q - target  # [2, B, 1]
        grads, _ = f.critic.backward(weights, cache, diff * (2.0 / obs.shape[0]))
        f.set_grads(weights, grads)
        self._clip(trainer, self.optimizer_critic)
        optimizer_step(self.optimizer_critic)
        self.optimizer_critic.zero_grad(set_to_none=self.zero_grad_set_to_none)
        td_error = diff.squeeze(-1).pow(2)
        return td_error.mean(-1).sum(), td_error

    def fused_actor_step(self, obs: torch.Tensor, trainer=None) -> torch.Tensor:
        """``TD3Loss.actor_loss`` (``-Q_1(s, pi(s))`` with the critic detached) + backward +
        actor Adam step."""
        f, loss = self._fused, self.loss
        actor_action, actor_cache = f.actor_forward(loss.actor_network_params, obs)
        weights = f.first_critic_weights(loss.qvalue_network_params)
        q, grad_x = f.action_gradient(weights, obs, actor_action, -1.0 / obs.shape[0])
        f.actor_backward(loss.actor_network_params, actor_action, actor_cache, grad_x)
        self._clip(trainer, self.optimizer_actor)
        optimizer_step(self.optimizer_actor)
        self.optimizer_actor.zero_grad(set_to_none=self.zero_grad_set_to_none)
        return -q.mean()

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        parts = self._parts(sub_batch)
        if parts is None:
            return super().step(trainer, sub_batch)
        self._update_counter += 1
        q_loss, td_error = self.fused_critic_step(parts, trainer)
        actor_loss = q_loss.new_zeros(())
        if self._update_counter % self.policy_update_delay == 0:
            actor_loss = self.fused_actor_step(parts[0], trainer)
        replay_buffer = getattr(trainer, "replay_buffer", None)
        if replay_buffer is not None and hasattr(replay_buffer, "update_tensordict_priority"):
            sub_batch.set(self.loss.tensor_keys.priority, td_error.max(0)[0])
            replay_buffer.update_tensordict_priority(sub_batch)
        if self._update_counter % self.policy_update_delay == 0:
            self.actor_updates += 1
            self.target_updater.step()
        return TensorDict(
            {self.critic_loss_key: q_loss.detach(), self.actor_loss_key: actor_loss.detach()}, batch_size=[]
        )

    def critic_step(self, batch: TensorDictBase) -> torch.Tensor:
        parts = self._parts(batch)
        if parts is None:
            return super().critic_step(batch)
        loss, _ = self.fused_critic_step(parts)
        return loss.detach()

    def policy_backward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self._fused is None:
            return super().policy_backward(obs, action)
        # loss = -sum_i mean_b Q(s, pi_i(s)): d loss / d Q = -1 / batch, critic fixed
        weights = self._fused.first_critic_weights(self.loss.qvalue_network_params)
        q, grad_action = self._fused.action_gradient(weights, obs, action, -1.0 / obs.shape[-2])
        action.backward(grad_action)
        return q
