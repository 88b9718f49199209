"""Lean DDPG / TD3 steppers: subclasses of the core's TorchRL steppers that run the same
losses on the same parameters through :mod:`torchrl_sc.fast.lean` (flat parameter,
gradient and Adam buffers; hand-written passes; one fused Adam call per network, one norm
per clip, one ``lerp_`` for all target networks).

On a CUDA device each lean update replays as one CUDA graph
(:mod:`torchrl_sc.fast.graphs`; ``cuda_graph = False`` for eager updates), the same
updates in the same order (docs/performance.md, "The GPU path").

Registered by :func:`torchrl_sc.fast.enable` for the agents' ``"ddpg_stepper"`` /
``"td3_stepper"`` slots. Where the lean path does not cover the networks, the loss, the
optimisers or a batch, they say so once (an INFO line of the ``torchrl_sc.fast`` logger)
and run the parent's TorchRL path, on the same parameters and optimiser states.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import SoftUpdate
from torchrl.objectives.value import TD0Estimator

from torchrl_sc.agents.ddpg import DDPGOptimizationStepper
from torchrl_sc.agents.td3 import TD3Stepper
from torchrl_sc.fast._warn import info_once
from torchrl_sc.fast.graphs import GraphedUpdates
from torchrl_sc.fast.kernel import MLPKernel
from torchrl_sc.fast.lean import FlatLayout, LeanNet, clip_flat_, flat_adam_
from torchrl_sc.optim import make_adam

__all__ = ["LeanDDPGStepper", "LeanSoftUpdate", "LeanTD3Stepper"]


class LeanSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate` (``target <- lerp(target, source,
    1 - eps)``) as one ``lerp_`` over the loss's flat buffers
    (:class:`~torchrl_sc.fast.lean.FlatLayout`, once a lean stepper built them); the
    parent's step otherwise. ``tau`` / ``eps``, ``init_`` and ``state_dict`` are the parent's.

    Examples:
        >>> from torchrl_sc import DDPGAgent
        >>> agent = DDPGAgent(3, 1, backend="fast")
        >>> type(agent.target_updater).__name__
        'LeanSoftUpdate'
        >>> agent.target_updater.step()
    """

    @torch.no_grad()
    def step(self) -> None:
        layout = self.loss_module.__dict__.get("_torchrl_sc_flat")
        if not self.initialized or layout is None or not layout.intact():
            return super().step()
        layout.targets.lerp_(layout.params, 1 - self.eps)


class _Lean(GraphedUpdates):
    """What both lean steppers share: the layout, the passes, the batch unpacking (and,
    from :class:`~torchrl_sc.fast.graphs.GraphedUpdates`, the CUDA-graph replay)."""

    _name = ""
    _critic_key = ""

    def _init_lean(self, loss, *, why_not: str = "") -> None:
        self._nets = None
        self._init_graphs()
        reason = why_not or self._why_not(loss)
        if not reason and (
            MLPKernel.from_module(loss.actor_network) is None
            or MLPKernel.from_module(getattr(loss, self._critic_key)) is None
        ):
            reason = "the actor or the critic is not a Linear / LayerNorm / ELU-ReLU-Tanh MLP or TwoStreamCritic"
        if not reason:  # the layout moves the loss's tensors: only once the passes are known to apply
            layout = FlatLayout.of(loss)
            critic = getattr(loss, self._critic_key)
            obs_dim = self._obs_dim(loss)
            nets = {
                "actor": LeanNet.from_module(loss.actor_network, loss.actor_network_params, layout),
                "target_actor": LeanNet.from_module(loss.actor_network, loss.target_actor_network_params, None),
                "critic": LeanNet.from_module(
                    critic, getattr(loss, f"{self._critic_key}_params"), layout, shared_cols=obs_dim
                ),
                "target_critic": LeanNet.from_module(critic, getattr(loss, f"target_{self._critic_key}_params"), None),
            }
            self._layout, self._nets, self._obs_dim_ = layout, nets, obs_dim
        if reason:
            info_once(
                f"torchrl_sc.fast: the lean {self._name} update does not apply ({reason}); "
                f"the TorchRL {self._name} loss runs instead"
            )

    def _why_not(self, loss) -> str:
        critic = getattr(loss, self._critic_key)
        if list(loss.actor_network.in_keys) != ["observation"] or list(loss.actor_network.out_keys) != ["action"]:
            return "the actor's keys are not observation -> action"
        if list(critic.in_keys) != ["observation", "action"]:
            return "the critic's keys are not (observation, action)"
        if getattr(loss, "loss_function", "l2") != "l2" or not isinstance(
            getattr(loss, "_value_estimator", None), TD0Estimator
        ):
            return "the loss is not an l2 loss with TD(0) targets"
        if getattr(loss, "target_actor_network_params", None) is None:
            return "the loss has no target networks"
        params = [
            *loss.actor_network_params.values(True, True),
            *getattr(loss, f"{self._critic_key}_params").values(True, True),
        ]
        if len({(p.dtype, p.device) for p in params}) != 1:
            return "the parameters do not share one dtype and device"
        return ""

    @staticmethod
    def _obs_dim(loss) -> int:
        net = loss.actor_network
        while not isinstance(net, nn.Sequential):
            net = net.module
        return next(m for m in net if isinstance(m, nn.Linear)).in_features

    def _unpack(self, batch: TensorDictBase) -> tuple[torch.Tensor, ...] | None:
        """``(obs, action, next_obs, reward, terminated)`` of a flat ``[B]`` batch, or
        ``None`` (then the TorchRL loss runs) for another layout, an estimator that is no
        longer TD(0) or a layout someone replaced tensors of."""
        if self._nets is None:
            return None
        loss = self.loss
        if (
            batch.batch_dims != 1
            or not isinstance(loss.value_estimator, TD0Estimator)
            or not self._layout.intact()
            or loss._maybe_get_priority_weight(batch) is not None
        ):
            info_once(
                f"torchrl_sc.fast: the lean {self._name} update does not apply to this batch (not a flat [B] batch, "
                "prioritized-replay weights, the value estimator no longer TD(0), or a parameter tensor replaced); "
                "the TorchRL loss runs"
            )
            return None
        return (
            batch.get("observation"),
            batch.get("action"),
            batch.get(("next", "observation")),
            batch.get(("next", "reward")),
            batch.get(("next", "terminated")),
        )

    def _td_target(self, next_obs, next_action, reward, terminated) -> torch.Tensor:
        """``r + gamma * (1 - terminated) * Q'(s', a')`` (min over stacked critics), as
        TorchRL's ``td0_return_estimate``; ``[B, 1]``."""
        critic = self._nets["target_critic"]
        x = [next_obs, next_action] if len(critic.streams) == 2 else torch.cat([next_obs, next_action], -1)
        q2, _ = critic.forward(x, save=False)
        if q2.ndim == 3:
            q2 = q2.min(0).values
        return torch.addcmul(reward, (~terminated).to(q2.dtype), q2, value=self._gamma())

    def _adam(self, name: str, optimizer: torch.optim.Optimizer) -> None:
        if not flat_adam_(self._layout, name, optimizer):
            raise RuntimeError(f"the lean update needs a plain torch.optim.Adam with one group for the {name}")

    @staticmethod
    def make_optimizer(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Optimizer:
        """The core's fused Adam (:func:`~torchrl_sc.optim.make_adam`); the lean path runs
        its rule on the flat buffers, with its ``lr`` / ``betas`` / ``eps`` and state."""
        return make_adam(params, lr)

    @staticmethod
    def make_target_updater(loss, tau: float) -> SoftUpdate:
        """:class:`LeanSoftUpdate` (one ``lerp_`` over the flat buffers)."""
        return LeanSoftUpdate(loss, tau=tau)

    @property
    def fused(self) -> bool:  # type: ignore[override]
        """Whether updates run through the lean path."""
        return self._nets is not None

    @property
    def layout(self) -> FlatLayout | None:
        """The loss's :class:`~torchrl_sc.fast.lean.FlatLayout` (``None`` when the TorchRL path runs)."""
        return self._layout if self._nets is not None else None


class LeanDDPGStepper(_Lean, DDPGOptimizationStepper):
    """:class:`~torchrl_sc.agents.ddpg.DDPGOptimizationStepper` with ``DDPGLoss`` + backward
    + clipping + both Adam steps as the lean path (the same math: the actor loss sees the
    critic before this update's critic step, as in the summed backward).

    ``compile=True`` compiles the parent's TorchRL-loss update instead (said once).

    Examples:
        >>> import torchrl_sc.fast
        >>> from torchrl_sc import DDPGAgent
        >>> DDPGAgent(3, 1, backend="fast").stepper.fused
        True
    """

    _name, _critic_key = "DDPG", "value_network"

    def __init__(self, loss, actor_optim, critic_optim, **kwargs) -> None:
        super().__init__(loss, actor_optim, critic_optim, **kwargs)
        self._init_lean(loss, why_not="compile=True compiles the TorchRL loss" if self.compiled else "")

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"critic": self.critic_optim, "actor": self.actor_optim}

    @torch.no_grad()
    def _lean_update(self, *parts: torch.Tensor) -> tuple[torch.Tensor, ...]:
        layout = self._layout
        q, q_actor, diff = self._gradients(parts)
        if self.critic_grad_clip is not None:
            clip_flat_(layout.groups["critic"][1], self.critic_grad_clip)
        if self.actor_grad_clip is not None:
            clip_flat_(layout.groups["actor"][1], self.actor_grad_clip)
        self._adam("critic", self.critic_optim)
        self._adam("actor", self.actor_optim)
        td_error = diff.squeeze(-1).pow(2)
        return -q_actor.mean(), td_error.mean(), q.squeeze(-1), td_error

    @torch.no_grad()
    def _gradients(self, parts: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        """Both networks' gradients of ``DDPGLoss`` into the flat buffer; returns ``Q(s, a)``,
        ``Q(s, pi(s))`` and ``Q(s, a) - y``."""
        nets = self._nets
        obs, action, next_obs, reward, terminated = parts
        batch = obs.shape[0]
        next_action, _ = nets["target_actor"].forward(next_obs, save=False)
        target = self._td_target(next_obs, next_action, reward, terminated)
        actor_action, actor_saved = nets["actor"].forward(obs)
        critic = nets["critic"]
        if len(critic.streams) == 2:  # two-stream: the state stream on the replayed observations once
            x = [obs, torch.cat([action, actor_action])]
        else:
            x = torch.cat([torch.cat([obs, obs]), torch.cat([action, actor_action])], -1)
        q_all, saved = critic.forward(x, shared_rows=batch)
        q, q_actor = q_all[:batch], q_all[batch:]
        diff = q - target
        grad_q = torch.cat([diff * (2.0 / batch), torch.full_like(q_actor, -1.0 / batch)])
        grad_action = nets["critic"].backward(
            saved,
            grad_q,
            weight_rows=slice(0, batch),
            input_rows=slice(batch, None),
            input_cols=slice(self._obs_dim_, None),
        )
        nets["actor"].backward(actor_saved, grad_action)
        return q, q_actor, diff

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        parts = self._unpack(sub_batch)
        if parts is None:
            return super().step(trainer, sub_batch)
        settings = (self.critic_grad_clip, self.actor_grad_clip)
        loss_actor, loss_value, pred_value, td_error = self._graphed(
            self._lean_update, ("critic", "actor"), settings, *parts
        )
        sub_batch.set(self.loss.tensor_keys.priority, td_error, inplace=True)  # as DDPGLoss does
        self.num_updates += 1
        return TensorDict(loss_actor=loss_actor, loss_value=loss_value, pred_value=pred_value)


class LeanTD3Stepper(_Lean, TD3Stepper):
    """:class:`~torchrl_sc.agents.td3.TD3Stepper` with lean critic and actor steps
    (``TD3Loss``'s value and actor losses on the same parameters: target smoothing noise
    drawn first, as ``TD3Loss``, the twin critics as batched products, the actor loss
    through the first critic only, which is all ``TD3Loss`` uses of it).

    Examples:
        >>> import torchrl_sc.fast
        >>> from torchrl_sc import TD3Agent
        >>> TD3Agent(3, 1, backend="fast").stepper.fused
        True
    """

    _name, _critic_key = "TD3", "qvalue_network"

    def __init__(self, optimizer_actor, optimizer_critic, target_updater: SoftUpdate, **kwargs) -> None:
        super().__init__(optimizer_actor, optimizer_critic, target_updater, **kwargs)
        self._init_lean(self.loss)
        if self._nets is not None:
            self._first_critic = self._nets["critic"].first()

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"critic": self.optimizer_critic, "actor": self.optimizer_actor}

    @staticmethod
    def _clip_settings(trainer) -> tuple:
        """The trainer's ``(clip_norm, clip_grad_norm)`` (no trainer: no clipping)."""
        return getattr(trainer, "clip_norm", None), getattr(trainer, "clip_grad_norm", True)

    def _clip(self, name: str) -> None:
        clip_norm, by_norm = self._clip_now
        if clip_norm is None:
            return
        grads = self._layout.groups[name][1]
        if by_norm:
            clip_flat_(grads, clip_norm)
        else:
            grads.clamp_(-clip_norm, clip_norm)

    @torch.no_grad()
    def lean_critic_step(self, parts: tuple[torch.Tensor, ...], trainer=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``TD3Loss.value_loss`` (target smoothing, clipped double-Q, summed MSE of both
        critics) + backward + critic Adam step. Returns the loss and the per-sample TD
        error ``[2, B]``. The smoothing noise is drawn first, as ``TD3Loss`` does, and
        outside the update's CUDA graph (where one runs), from :attr:`generator`."""
        loss, action = self.loss, parts[1]
        noise = torch.randn(action.shape, generator=self.generator, dtype=action.dtype, device=action.device)
        noise = (noise * loss.policy_noise).clamp(-loss.noise_clip, loss.noise_clip)
        self._clip_now = self._clip_settings(trainer)
        return self._graphed(self._critic_update, ("critic",), self._clip_now, *parts, noise)

    @torch.no_grad()
    def _critic_update(self, obs, action, next_obs, reward, terminated, noise) -> tuple[torch.Tensor, torch.Tensor]:
        loss, nets = self.loss, self._nets
        next_action, _ = nets["target_actor"].forward(next_obs, save=False)
        next_action = (next_action + noise).clamp(loss.min_action, loss.max_action)
        target = self._td_target(next_obs, next_action, reward, terminated)
        q, saved = nets["critic"].forward(torch.cat([obs, action], -1))
        diff = q - target  # [2, B, 1]
        nets["critic"].backward(saved, diff * (2.0 / obs.shape[0]))
        self._clip("critic")
        self._adam("critic", self.optimizer_critic)
        td_error = diff.squeeze(-1).pow(2)
        return td_error.mean(-1).sum(), td_error

    @torch.no_grad()
    def lean_actor_step(self, obs: torch.Tensor, trainer=None) -> torch.Tensor:
        """``TD3Loss.actor_loss`` (``-Q_1(s, pi(s))`` with the critic detached) + backward +
        actor Adam step."""
        self._clip_now = self._clip_settings(trainer)
        return self._graphed(self._actor_update, ("actor",), self._clip_now, obs)

    @torch.no_grad()
    def _actor_update(self, obs: torch.Tensor) -> torch.Tensor:
        actor = self._nets["actor"]
        actor_action, actor_saved = actor.forward(obs)
        q, grad_action = self._action_gradient(obs, actor_action)
        actor.backward(actor_saved, grad_action)
        self._clip("actor")
        self._adam("actor", self.optimizer_actor)
        return -q.mean()

    def _action_gradient(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``Q_1(obs, action)`` and ``d(-sum_rows mean_B Q_1) / d action`` with the critic
        fixed; ``[..., B, d]`` inputs, the outputs keep the leading dims."""
        lead, batch = obs.shape[:-1], obs.shape[-2]
        x = torch.cat([obs, action.detach()], -1).reshape(-1, obs.shape[-1] + action.shape[-1])
        q, saved = self._first_critic.forward(x)
        grad = self._first_critic.backward(
            saved,
            torch.full_like(q, -1.0 / batch),
            weight_rows=None,
            input_rows=slice(None),
            input_cols=slice(self._obs_dim_, None),
        )
        return q.reshape(*lead, 1), grad.reshape(*lead, -1)

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        parts = self._unpack(sub_batch)
        if parts is None:
            return super().step(trainer, sub_batch)
        self._update_counter += 1
        q_loss, td_error = self.lean_critic_step(parts, trainer)
        actor_loss = q_loss.new_zeros(())
        if self._update_counter % self.policy_update_delay == 0:
            actor_loss = self.lean_actor_step(parts[0], trainer)
        replay_buffer = getattr(trainer, "replay_buffer", None)
        if replay_buffer is not None and hasattr(replay_buffer, "update_tensordict_priority"):
            sub_batch.set(self.loss.tensor_keys.priority, td_error.max(0)[0])
            replay_buffer.update_tensordict_priority(sub_batch)
        if self._update_counter % self.policy_update_delay == 0:
            self.actor_updates += 1
            self.target_updater.step()
        return TensorDict({self.critic_loss_key: q_loss, self.actor_loss_key: actor_loss}, batch_size=[])

    def critic_step(self, batch: TensorDictBase) -> torch.Tensor:
        parts = self._unpack(batch)
        if parts is None:
            return super().critic_step(batch)
        loss, _ = self.lean_critic_step(parts)
        return loss

    def policy_backward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self._nets is None or not self._layout.intact():
            return super().policy_backward(obs, action)
        with torch.no_grad():
            q, grad_action = self._action_gradient(obs, action)
        action.backward(grad_action)
        return q
