"""Fused actor-critic updates: the TorchRL DDPG / TD3 losses' math on their own parameters,
without the per-call module and TensorDict plumbing (``docs/performance.md``).

:class:`FusedActorCritic` is built from a TorchRL loss (``DDPGLoss`` or ``TD3Loss``) whose
actor is an ``nn.Sequential`` MLP (``Linear`` / ``LayerNorm`` / activations) and whose
critic(s) read ``(observation, action)`` and are networks :class:`~torchrl_sc.fast.kernel.MLPKernel`
runs: the authors' two-stream critic with its LayerNorm (the default) and the text's MLP
(:func:`~torchrl_sc.agents.ddpg.make_critic`). It reads and writes the loss's parameter
TensorDicts (the same ``nn.Parameter`` objects the optimisers, target updaters, population
sync and surrogate use), so the fused steppers (:mod:`torchrl_sc.fast.steppers`) are
drop-in subclasses of the core's: ``backend="core"`` runs the TorchRL loss instead, and the
tests check that both give the same parameters after the same updates.

The critic runs through :class:`~torchrl_sc.fast.kernel.MLPKernel` (hand-written backward,
weight gradients only from the rows that need them); so does the actor where its layers are
``Linear [-> LayerNorm] [-> activation]`` groups (:attr:`FusedActorCritic.actor_kernel`),
with the critic's input gradient as its output gradient, which is what the TorchRL losses
do with detached critic parameters; other ``nn.Sequential`` actors go through autograd
(:func:`~torchrl_sc.fast.functional.mlp_function`).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives.value import TD0Estimator

from torchrl_sc.fast.functional import mlp_function, native_mlp_function
from torchrl_sc.fast.kernel import MLPKernel, _sequential
from torchrl_sc.fast.paired import PairedCriticPass

__all__ = ["FusedActorCritic"]

_ACTOR_LAYERS = (nn.Linear, nn.LayerNorm, nn.Tanh, nn.ReLU, nn.ELU)


class FusedActorCritic:
    """The pieces of a fused update for one TorchRL actor-critic loss.

    Use :meth:`from_loss`; it says why when the loss's networks are not supported (the
    steppers then warn and use the TorchRL loss).

    Attributes:
        critic: the critic's :class:`~torchrl_sc.fast.kernel.MLPKernel`.
        actor_kernel: the actor's :class:`~torchrl_sc.fast.kernel.MLPKernel`, or ``None``
            (its layers are not ``Linear [-> LayerNorm] [-> activation]`` groups: autograd).
        paired: its :class:`~torchrl_sc.fast.paired.PairedCriticPass` (two-stream critics),
            or ``None``.
        obs_dim: observation width (the action columns of the critic input follow it).
        gamma: the loss's TD(0) discount (read from the loss on every use).
    """

    def __init__(self, loss, actor: nn.Sequential, actor_prefix: tuple, critic: MLPKernel, obs_dim: int) -> None:
        self.loss = loss
        self.actor_net, self.actor_prefix = actor, actor_prefix
        self.critic = critic
        self.actor_kernel = MLPKernel.from_module(loss.actor_network)
        # the DDPG update's pass with the two-stream critic's state part computed once
        self.paired = PairedCriticPass.from_kernel(critic)
        self.obs_dim = obs_dim
        est_keys = loss.value_estimator.tensor_keys
        self.obs_key = loss.actor_network.in_keys[0]
        self.action_key = loss.tensor_keys.action if hasattr(loss.tensor_keys, "action") else "action"
        self.reward_key = ("next", est_keys.reward)
        self.terminated_key = ("next", est_keys.terminated)
        self.next_obs_key = ("next", self.obs_key)
        # per parameter TensorDict: its tensors looked up once (an update did ~35
        # TensorDictParams lookups, each as costly as a small op)
        self._cache: dict[tuple[str, int], tuple] = {}

    def clear_cache(self) -> None:
        """Forget the parameter tensors looked up so far. The optimisers, target updaters
        and population sync update them in place; call this after *replacing* a tensor of
        the loss's parameter TensorDicts (the agents' ``load_state_dict`` does)."""
        self._cache.clear()

    def _cached(self, kind: str, params: TensorDictBase, build):
        key = (kind, id(params))
        entry = self._cache.get(key)
        if entry is None or entry[0] is not params:
            entry = self._cache[key] = (params, build(params))
        return entry[1]

    def critic_weights(self, critic_params: TensorDictBase) -> list[torch.Tensor | None]:
        """``self.critic.weights(critic_params)``, looked up once per TensorDict."""
        return self._cached("critic", critic_params, self.critic.weights)

    @property
    def gamma(self) -> float:
        """The loss's current TD(0) discount (read per call: the estimator can be replaced)."""
        return float(self.loss.value_estimator.gamma)

    @classmethod
    def from_loss(cls, loss, critic_network: nn.Module) -> tuple[FusedActorCritic | None, str]:
        """The fused pieces of ``loss`` (its ``critic_network``: ``value_network`` for
        DDPG, ``qvalue_network`` for TD3) and ``""``, or ``None`` and why not."""
        actor = loss.actor_network
        found = _sequential(actor)
        kernel = MLPKernel.from_module(critic_network)
        if found is None:
            return None, "the actor is not an nn.Sequential"
        if kernel is None:
            return None, "the critic is not a Linear / LayerNorm / ELU-ReLU-Tanh MLP or TwoStreamCritic"
        seq, prefix = found
        layers = list(seq.children())
        if not layers or not isinstance(layers[0], nn.Linear) or not all(isinstance(m, _ACTOR_LAYERS) for m in layers):
            return None, "the actor has layers other than Linear / LayerNorm / Tanh / ReLU / ELU"
        if list(actor.in_keys) != ["observation"] or list(actor.out_keys) != ["action"]:
            return None, "the actor's keys are not observation -> action"
        if list(critic_network.in_keys) != ["observation", "action"]:
            return None, "the critic's keys are not (observation, action)"
        if getattr(loss, "loss_function", "l2") != "l2" or not isinstance(
            getattr(loss, "_value_estimator", None), TD0Estimator
        ):
            return None, "the loss is not an l2 loss with TD(0) targets"
        obs_dim = layers[0].in_features
        first = kernel.layers[0]
        if first.stream is not None and critic_network.get_parameter(".".join(first.weight)).shape[-1] != obs_dim:
            return None, "the critic's state stream does not read exactly the observation columns"
        return cls(loss, seq, prefix, kernel, obs_dim), ""

    def unpack(self, batch: TensorDictBase) -> tuple[torch.Tensor, ...] | None:
        """``(obs, action, next_obs, reward, terminated)`` of a flat ``[B]`` batch, or
        ``None`` if the batch has another layout or the loss's value estimator is no longer
        TD(0) (then the TorchRL loss runs)."""
        if batch.batch_dims != 1 or not isinstance(self.loss.value_estimator, TD0Estimator):
            return None
        return (
            batch.get(self.obs_key),
            batch.get(self.action_key),
            batch.get(self.next_obs_key),
            batch.get(self.reward_key),
            batch.get(self.terminated_key),
        )

    def actor(self, params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
        """The actor's actions with ``params`` (differentiable)."""
        return self._cached("actor", params, lambda p: mlp_function(self.actor_net, p, self.actor_prefix))(obs)

    def actor_weights(self, params: TensorDictBase) -> list[torch.Tensor | None]:
        """``self.actor_kernel.weights(params)``, looked up once per TensorDict."""
        return self._cached("actor_kernel", params, self.actor_kernel.weights)

    def actor_forward(self, params: TensorDictBase, obs: torch.Tensor) -> tuple[torch.Tensor, object]:
        """The actor's actions with ``params`` and what :meth:`actor_backward` needs: the
        hand-written pass of :attr:`actor_kernel`, or autograd (the actions then carry the
        graph) when the actor has no kernel."""
        if self.actor_kernel is None:
            return self.actor(params, obs), None
        return self.actor_kernel.forward(self.actor_weights(params), obs)

    def actor_backward(self, params: TensorDictBase, actions: torch.Tensor, cache, grad_actions: torch.Tensor) -> None:
        """Set the actor parameters' ``.grad`` to the gradient of ``sum(actions * grad_actions)``
        (after :meth:`actor_forward` with the same ``params``)."""
        if self.actor_kernel is None:
            actions.backward(grad_actions)
            return
        weights = self.actor_weights(params)
        grads, _ = self.actor_kernel.backward(weights, cache, grad_actions)
        self.set_grads(weights, grads)

    def actor_inference(self, params: TensorDictBase, obs: torch.Tensor) -> torch.Tensor:
        """The actor's actions with ``params`` without autograd (the target actor): one
        native call when available (:func:`~torchrl_sc.fast.functional.native_mlp_function`)."""

        def build(p: TensorDictBase):
            return native_mlp_function(self.actor_net, p, self.actor_prefix) or mlp_function(
                self.actor_net, p, self.actor_prefix
            )

        with torch.no_grad():
            return self._cached("actor_inference", params, build)(obs)

    def td_target(
        self,
        critic_params: TensorDictBase,
        next_obs: torch.Tensor,
        next_action: torch.Tensor,
        reward: torch.Tensor,
        terminated: torch.Tensor,
    ) -> torch.Tensor:
        """TD(0) target ``r + gamma * (1 - terminated) * Q'(s', a')`` (min over stacked
        critics), as TorchRL's ``td0_return_estimate``. Shape ``[B, 1]``."""
        q2, _ = self.critic.forward(
            self.critic_weights(critic_params), torch.cat([next_obs, next_action], -1), save=False
        )
        if q2.ndim == 3:
            q2 = q2.min(0).values
        return reward + self.gamma * (~terminated).to(q2.dtype) * q2

    def first_critic_weights(self, critic_params: TensorDictBase) -> list[torch.Tensor | None]:
        """The weights of the critic (of the first one, for stacked critics)."""

        def build(params: TensorDictBase) -> list[torch.Tensor | None]:
            weights = self.critic.weights(params)
            if weights[0].ndim == 3:
                weights = [w[0] if w is not None else None for w in weights]
            return weights

        return self._cached("first_critic", critic_params, build)

    def action_gradient(
        self, weights: list[torch.Tensor | None], obs: torch.Tensor, action: torch.Tensor, grad_q: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``Q(obs, action)`` and ``d(grad_q * sum Q) / d action`` with the critic fixed
        (what backpropagating an actor loss through a detached critic gives). ``obs`` /
        ``action``: ``[..., d]``; the outputs keep the leading dims."""
        lead = obs.shape[:-1]
        x = torch.cat([obs, action.detach()], -1).reshape(-1, obs.shape[-1] + action.shape[-1])
        q, cache = self.critic.forward(weights, x)
        _, grad_action = self.critic.backward(
            weights,
            cache,
            torch.full_like(q, grad_q),
            input_rows=slice(None),
            input_cols=slice(self.obs_dim, None),
            weight_grads=False,
        )
        return q.reshape(*lead, 1), grad_action.reshape(*lead, -1)

    @staticmethod
    def set_grads(weights: list[torch.Tensor | None], grads: list[torch.Tensor | None]) -> None:
        for p, g in zip(weights, grads):
            if p is not None:
                p.grad = g
