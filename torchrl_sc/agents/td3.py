"""The TD3 agent of CEM-RL (and the ``td3`` baseline), assembled from TorchRL objectives.

Fujimoto et al., "Addressing Function Approximation Error in Actor-Critic Methods" (ICML
2018), as used by CEM-RL (``apourchot/CEM-RL``, ``es_grad.py --use_td3``):

* actor: :func:`~torchrl_sc.population.make_actor` (the population's architecture, so the
  actor and the population can exchange parameters);
* twin critics: :func:`~torchrl_sc.agents.ddpg.make_critic` with ``arch="text"``
  (``concat(s, a) -> 400 -> 300 -> 1``, as in CEM-RL's TD3), stacked by
  :class:`torchrl.objectives.TD3Loss` (``num_qvalue_nets=2``), target policy smoothing
  (noise 0.2 clipped at 0.5), clipped double-Q targets, MSE loss, TD(0), ``gamma = 0.99``;
* delayed policy updates: :class:`TD3Stepper` is TorchRL's
  :class:`~torchrl.trainers.algorithms.td3.TD3OptimizationStepper` (critic every step, actor
  every ``policy_delay`` steps) and also moves the target networks (``tau = 0.005``) only on
  actor steps, as in the TD3 paper;
* optimisers: Adam, CEM-RL's learning rates (1e-3 / 1e-3).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate, TD3Loss, ValueEstimators
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from torchrl_sc.agents.ddpg import make_critic
from torchrl_sc.agents.fused import FusedStepperMixin
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.optim import ForeachSoftUpdate, make_adam, optimizer_step
from torchrl_sc.population import make_actor

__all__ = ["TD3_DEFAULTS", "BoundCritic", "TD3Agent", "TD3Stepper"]

# CEM-RL's es_grad.py / TD3 defaults
TD3_DEFAULTS = {
    "actor_lr": 1e-3,
    "critic_lr": 1e-3,
    "tau": 0.005,
    "batch_size": 100,
    "policy_noise": 0.2,
    "noise_clip": 0.5,
    "policy_delay": 2,
    "explore_sigma": 0.1,
    "learning_starts": 10_000,
}


class BoundCritic(nn.Module):
    """One critic of a stacked ensemble as an ordinary TensorDict module: runs the loss's
    ``qvalue_network`` with ``params`` (a view of one row of the stacked parameters, so it
    always sees the current weights). Used by :class:`~torchrl_sc.fitness.CriticFitness`
    (twin critics, min) and by CEM-RL's actor steps."""

    def __init__(self, network: TensorDictModule, params: TensorDictBase, *, detach: bool = True) -> None:
        super().__init__()
        self.network = network
        self._params = params
        self.detach = detach
        self.in_keys = list(network.in_keys)
        self.out_keys = list(network.out_keys)

    @property
    def params(self) -> TensorDictBase:
        """This critic's parameters (a view of its row of the stacked parameters)."""
        return self._params

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        params = self._params.detach() if self.detach else self._params
        with params.to_module(self.network):
            return self.network(td)


class _Shim:
    """What :class:`TD3OptimizationStepper` reads from a trainer, for use without one."""

    clip_grad_norm = True
    clip_norm = None
    replay_buffer = None

    def __init__(self, loss: TD3Loss) -> None:
        self.loss_module = loss

    def compute_loss(self, sub_batch: TensorDictBase, method: str | None = None) -> Any:
        return self.loss_module(sub_batch) if method is None else getattr(self.loss_module, method)(sub_batch)


class TD3Stepper(FusedStepperMixin, TD3OptimizationStepper):
    """TorchRL's TD3 stepper, plus the target-network update on actor steps only.

    Args:
        optimizer_actor, optimizer_critic: the optimisers.
        target_updater: the :class:`~torchrl.objectives.SoftUpdate` of the loss (its
            ``loss_module`` is the :class:`~torchrl.objectives.TD3Loss`).

    Keyword Args:
        policy_delay: actor (and target) update every this many critic updates (TD3: 2).
        fused: run the critic and actor steps through
            :class:`~torchrl_sc.agents.fused.FusedActorCritic` (``TD3Loss``'s value and
            actor losses on the same parameters, hand-written critic backward, the twin
            critics as batched matmuls, the actor loss evaluating only the first critic,
            which is all ``TD3Loss`` uses of it). ``None`` (default): fused when the
            networks are supported; ``False``: TorchRL's ``TD3OptimizationStepper`` path.
    """

    def __init__(
        self, optimizer_actor, optimizer_critic, target_updater: SoftUpdate, *, policy_delay: int = 2,
        fused: bool | None = None,
    ) -> None:
        if not isinstance(policy_delay, int) or policy_delay < 1:
            raise ValueError(f"policy_delay must be an integer >= 1, got {policy_delay!r}")
        super().__init__(optimizer_actor, optimizer_critic, policy_update_delay=policy_delay)
        self.target_updater = target_updater
        self.actor_updates = 0
        loss = target_updater.loss_module
        self.loss = loss
        self._init_fused(loss, loss.qvalue_network, fused)

    @property
    def num_updates(self) -> int:
        return self._update_counter

    def _clip(self, trainer, optimizer: torch.optim.Optimizer) -> None:
        clip_norm = getattr(trainer, "clip_norm", None)
        if clip_norm is None:
            return
        params = list(self._params(optimizer))
        if getattr(trainer, "clip_grad_norm", True):
            torch.nn.utils.clip_grad_norm_(params, clip_norm)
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
        actor_action = f.actor(loss.actor_network_params, obs)
        weights = f.first_critic_weights(loss.qvalue_network_params)
        q, grad_x = f.action_gradient(weights, obs, actor_action, -1.0 / obs.shape[0])
        actor_action.backward(grad_x)
        self._clip(trainer, self.optimizer_actor)
        optimizer_step(self.optimizer_actor)
        self.optimizer_actor.zero_grad(set_to_none=self.zero_grad_set_to_none)
        return -q.mean()

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        parts = self._fused.unpack(sub_batch) if self._fused is not None else None
        if parts is None:
            out = super().step(trainer, sub_batch)
        else:
            self._update_counter += 1
            q_loss, td_error = self.fused_critic_step(parts, trainer)
            actor_loss = q_loss.new_zeros(())
            if self._update_counter % self.policy_update_delay == 0:
                actor_loss = self.fused_actor_step(parts[0], trainer)
            replay_buffer = getattr(trainer, "replay_buffer", None)
            if replay_buffer is not None and hasattr(replay_buffer, "update_tensordict_priority"):
                sub_batch.set(self.loss.tensor_keys.priority, td_error.max(0)[0])
                replay_buffer.update_tensordict_priority(sub_batch)
            out = TensorDict({self.critic_loss_key: q_loss.detach(), self.actor_loss_key: actor_loss.detach()}, batch_size=[])
        if self._update_counter % self.policy_update_delay == 0:
            self.actor_updates += 1
            self.target_updater.step()
        return out


class TD3Agent:
    """TD3 built from TorchRL parts, with CEM-RL's settings.

    Args:
        obs_dim, action_dim: env dimensions.

    Keyword Args:
        actor_lr, critic_lr, gamma, tau: optimiser and target settings (CEM-RL: 1e-3,
            1e-3, 0.99, 0.005).
        policy_noise, noise_clip: target policy smoothing (0.2, 0.5).
        policy_delay: delayed policy updates (2).
        layer_norm: actor LayerNorm (must match the population for parameter exchange).
        critic_hidden: critic widths (400, 300) of the ``concat(s, a)`` MLP.
        fused: fused critic / actor steps (see :class:`TD3Stepper`; default: fused for the
            paper's networks).

    Attributes:
        actor, loss (:class:`~torchrl.objectives.TD3Loss`), target_updater, stepper
        (:class:`TD3Stepper`), critics (the two critics as :class:`BoundCritic`).

    Examples:
        >>> agent = TD3Agent(11, 3)
        >>> batch = TensorDict({
        ...     "observation": torch.randn(4, 11), "action": torch.rand(4, 3) * 2 - 1,
        ...     ("next", "observation"): torch.randn(4, 11), ("next", "reward"): torch.randn(4, 1),
        ...     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool)}, batch_size=[4])
        >>> _ = agent.update(batch); _ = agent.update(batch)
        >>> agent.stepper.num_updates, agent.stepper.actor_updates
        (2, 1)
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        actor_lr: float = TD3_DEFAULTS["actor_lr"],
        critic_lr: float = TD3_DEFAULTS["critic_lr"],
        gamma: float = TABLE2.gamma,
        tau: float = TD3_DEFAULTS["tau"],
        policy_noise: float = TD3_DEFAULTS["policy_noise"],
        noise_clip: float = TD3_DEFAULTS["noise_clip"],
        policy_delay: int = TD3_DEFAULTS["policy_delay"],
        layer_norm: bool = True,
        critic_hidden: Sequence[int] = TABLE2.critic_hidden,
        fused: bool | None = None,
    ) -> None:
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.actor: TensorDictModule = make_actor(obs_dim, action_dim, layer_norm=layer_norm)
        # CEM-RL's critic is the 400-300 MLP on concat(s, a) (its TD3 code), not ERL's two streams
        critic = make_critic(obs_dim, action_dim, arch="text", hidden=critic_hidden)
        spec = Bounded(-1.0, 1.0, shape=(action_dim,))
        self.loss = TD3Loss(
            self.actor,
            critic,
            action_spec=spec,
            num_qvalue_nets=2,
            policy_noise=policy_noise,
            noise_clip=noise_clip,
            loss_function="l2",
            delay_actor=True,
            delay_qvalue=True,
        )
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        self.target_updater = ForeachSoftUpdate(self.loss, tau=tau)
        self.actor_lr = actor_lr
        self.actor_optim = make_adam(self.loss.actor_network_params.values(True, True), lr=actor_lr)
        self.critic_optim = make_adam(self.loss.qvalue_network_params.values(True, True), lr=critic_lr)
        self.stepper = TD3Stepper(
            self.actor_optim, self.critic_optim, self.target_updater, policy_delay=policy_delay, fused=fused
        )
        self.critics = [BoundCritic(self.loss.qvalue_network, self.loss.qvalue_network_params[i]) for i in range(2)]
        self._shim = _Shim(self.loss)

    @property
    def critic(self) -> BoundCritic:
        """The first critic (the one TD3's actor loss follows)."""
        return self.critics[0]

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One TD3 step on ``batch`` (critic; actor and targets every ``policy_delay``)."""
        return self.stepper.step(self._shim, batch)

    def critic_update(self, batch: TensorDictBase) -> torch.Tensor:
        """One critic-only step (CEM-RL's ``critic.update``) and a soft target update."""
        parts = self.stepper.fused_actor_critic.unpack(batch) if self.stepper.fused else None
        if parts is not None:
            loss, _ = self.stepper.fused_critic_step(parts)
            self.target_updater.step()
            return loss.detach()
        loss, _ = self.loss.value_loss(batch)
        self.critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        optimizer_step(self.critic_optim)
        self.critic_optim.zero_grad(set_to_none=True)
        self.target_updater.step()
        return loss.detach()

    @staticmethod
    def _copy_policy(dest: TensorDictBase, params: TensorDictBase) -> None:
        if "module" in dest.keys() and "module" not in params.keys():
            dest = dest.get("module")  # the actor is a TensorDictModule around the net
        dest.data.update_(params.data)

    def set_target_policy(self, params: TensorDictBase) -> None:
        """Use ``params`` (one actor's, unbatched) as the target policy of the critic's TD
        targets (CEM-RL trains the critic towards each gradient actor in turn)."""
        self._copy_policy(self.loss.target_actor_network_params, params)

    def set_policy(self, params: TensorDictBase) -> None:
        """Load ``params`` (one actor's, unbatched) into the agent's actor (CEM-RL: the
        latest gradient-trained population member is "the TD3 actor")."""
        self._copy_policy(self.loss.actor_network_params, params)

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "stepper": self.stepper.state_dict()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.loss.load_state_dict(state_dict["loss"])
        self.stepper.load_state_dict(state_dict["stepper"])
        if self.stepper.fused_actor_critic is not None:  # in case a tensor was replaced
            self.stepper.fused_actor_critic.clear_cache()

