"""The DDPG agent of ERL / SERL, assembled from TorchRL objectives (Table 2 settings).

* actor: :func:`~torchrl_sc.population.make_actor` (64-64 tanh, LayerNorm option), with the
  output layer scaled by 0.1 at init as in ERL's RL actor;
* critic: ``Q(s, a)``, ``concat(s, a) -> 400 -> 300 -> 1`` with ELU (Section 5.2), output
  layer scaled by 0.1 at init (ERL);
* loss: :class:`torchrl.objectives.DDPGLoss` with a target actor and a target critic, TD(0)
  targets with ``gamma = 0.99``, bootstrapping cut only on *termination* (not time-limit
  truncation);
* targets: :class:`torchrl.objectives.SoftUpdate` with ``tau = 0.001``;
* optimisers: Adam, actor lr 5e-5, critic lr 5e-4, critic gradient norm clipped at 10 (ERL);
* updates go through :class:`DDPGOptimizationStepper`, a TorchRL
  :class:`~torchrl.trainers.OptimizationStepper`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl.trainers import OptimizationStepper, Trainer

from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.optim import make_adam
from torchrl_sc.population import make_actor

__all__ = ["DDPGAgent", "DDPGOptimizationStepper", "make_critic"]


def make_critic(
    obs_dim: int,
    action_dim: int,
    *,
    hidden: Sequence[int] = TABLE2.critic_hidden,
    out_scale: float | None = 0.1,
) -> ValueOperator:
    """The paper's critic ``Q(s, a)``: ``concat(s, a) -> 400 -> 300 -> 1``, ELU.

    Returns a TorchRL :class:`~torchrl.modules.ValueOperator` reading ``observation`` and
    ``action`` and writing ``state_action_value``.

    Examples:
        >>> from tensordict import TensorDict
        >>> q = make_critic(11, 3)
        >>> q(TensorDict(observation=torch.zeros(5, 11), action=torch.zeros(5, 3), batch_size=[5]))[
        ...     "state_action_value"].shape
        torch.Size([5, 1])
    """
    net = MLP(
        in_features=obs_dim + action_dim,
        out_features=1,
        num_cells=list(hidden),
        activation_class=nn.ELU,
    )
    if out_scale is not None:
        last = [m for m in net.modules() if isinstance(m, nn.Linear)][-1]
        with torch.no_grad():
            last.weight.mul_(out_scale)
            last.bias.mul_(out_scale)
    return ValueOperator(net, in_keys=["observation", "action"])


class DDPGOptimizationStepper(OptimizationStepper):
    """One DDPG update: critic and actor Adam steps from one :class:`DDPGLoss` call.

    The actor loss is computed by TorchRL with the critic's parameters detached, so the
    summed backward gives each network exactly its own gradient. The critic's gradient
    norm is clipped (ERL: 10). Target networks are updated by the trainer's ``post_optim``
    hook (:class:`~torchrl.objectives.SoftUpdate`).

    Args:
        loss: the :class:`~torchrl.objectives.DDPGLoss`.
        actor_optim, critic_optim: their optimisers.

    Keyword Args:
        critic_grad_clip: max gradient norm of the critic (``None``: no clipping).
        compile: run the whole update (loss, backward, clipping, both Adam steps) through
            ``torch.compile``, as TorchRL's sota scripts do. Opt-in: the first update
            compiles for one to two minutes (cached in ``TORCHINDUCTOR_CACHE_DIR``); then
            ~1.2x the eager rate on the reference CPU (``docs/performance.md``). The eager
            path is the default and the reference.
    """

    def __init__(
        self,
        loss: DDPGLoss,
        actor_optim: torch.optim.Optimizer,
        critic_optim: torch.optim.Optimizer,
        *,
        critic_grad_clip: float | None = TABLE2.critic_grad_clip,
        compile: bool = False,
    ) -> None:
        self.loss = loss
        self.actor_optim = actor_optim
        self.critic_optim = critic_optim
        self.critic_grad_clip = critic_grad_clip
        self._critic_params = list(loss.value_network_params.values(True, True))
        self.num_updates = 0
        self.compiled = bool(compile)
        self._update = torch.compile(self._eager_update) if compile else self._eager_update

    def _eager_update(self, sub_batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        losses = self.loss(sub_batch)
        loss_actor, loss_value = losses.get("loss_actor"), losses.get("loss_value")
        (loss_actor + loss_value).backward()
        if self.critic_grad_clip is not None:
            nn.utils.clip_grad_norm_(self._critic_params, self.critic_grad_clip)
        self.critic_optim.step()
        self.actor_optim.step()
        self.actor_optim.zero_grad(set_to_none=True)
        self.critic_optim.zero_grad(set_to_none=True)
        return loss_actor.detach(), loss_value.detach(), losses.get("pred_value").detach()

    def step(self, trainer: Trainer | None, sub_batch: TensorDictBase) -> TensorDictBase:
        loss_actor, loss_value, pred_value = self._update(sub_batch)
        self.num_updates += 1
        return TensorDict(loss_actor=loss_actor, loss_value=loss_value, pred_value=pred_value)

    def state_dict(self) -> dict:
        return {
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state_dict: dict) -> None:
        self.actor_optim.load_state_dict(state_dict["actor_optim"])
        self.critic_optim.load_state_dict(state_dict["critic_optim"])
        self.num_updates = int(state_dict["num_updates"])


class DDPGAgent:
    """DDPG as used in ERL and SERL (Table 2), built from TorchRL parts.

    Args:
        obs_dim, action_dim: env dimensions.

    Keyword Args:
        actor_lr, critic_lr, gamma, tau: Table 2.
        layer_norm: actor LayerNorm (must match the population's actors for syncing).
        critic_hidden: critic widths (Table 2: 400, 300).
        critic_grad_clip: ERL clips the critic gradient norm at 10.
        compile: ``torch.compile`` the update (see :class:`DDPGOptimizationStepper`).

    Attributes:
        actor: the RL actor (TensorDictModule ``observation -> action``).
        critic: the critic (``ValueOperator`` ``(observation, action) -> state_action_value``).
        loss: :class:`~torchrl.objectives.DDPGLoss`.
        target_updater: :class:`~torchrl.objectives.SoftUpdate`.
        stepper: :class:`DDPGOptimizationStepper`.

    Examples:
        >>> from tensordict import TensorDict
        >>> agent = DDPGAgent(11, 3)
        >>> batch = TensorDict({
        ...     "observation": torch.randn(4, 11), "action": torch.rand(4, 3) * 2 - 1,
        ...     ("next", "observation"): torch.randn(4, 11), ("next", "reward"): torch.randn(4, 1),
        ...     ("next", "done"): torch.zeros(4, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool)}, batch_size=[4])
        >>> sorted(agent.update(batch).keys())
        ['loss_actor', 'loss_value', 'pred_value']
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        actor_lr: float = TABLE2.actor_lr,
        critic_lr: float = TABLE2.critic_lr,
        gamma: float = TABLE2.gamma,
        tau: float = TABLE2.tau,
        layer_norm: bool = True,
        critic_hidden: Sequence[int] = TABLE2.critic_hidden,
        critic_grad_clip: float | None = TABLE2.critic_grad_clip,
        compile: bool = False,
    ) -> None:
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.actor: TensorDictModule = make_actor(
            obs_dim, action_dim, layer_norm=layer_norm, out_scale=0.1
        )
        self.critic = make_critic(obs_dim, action_dim, hidden=critic_hidden)
        self.loss = DDPGLoss(self.actor, self.critic, delay_actor=True, delay_value=True)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
        self.target_updater = SoftUpdate(self.loss, tau=tau)
        self.actor_optim = make_adam(self.loss.actor_network_params.values(True, True), lr=actor_lr)
        self.critic_optim = make_adam(self.loss.value_network_params.values(True, True), lr=critic_lr)
        self.stepper = DDPGOptimizationStepper(
            self.loss, self.actor_optim, self.critic_optim, critic_grad_clip=critic_grad_clip, compile=compile
        )

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One gradient update on ``batch`` (critic, actor, then target networks)."""
        out = self.stepper.step(None, batch)
        self.target_updater.step()
        return out

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "stepper": self.stepper.state_dict()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.loss.load_state_dict(state_dict["loss"])
        self.stepper.load_state_dict(state_dict["stepper"])
