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
* optimisers: ``torch.optim.Adam`` (fused), CEM-RL's learning rates (1e-3 / 1e-3).

An optional backend registers a faster :class:`TD3Stepper` subclass
(:mod:`torchrl_sc.backends`, ``"td3_stepper"``; the library's is :mod:`torchrl_sc.fast`).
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

from torchrl_sc import backends
from torchrl_sc.agents.ddpg import AgentParts, StepperParts, check_rl_settings, make_critic
from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import CEMRL, TABLE2
from torchrl_sc.devices import check_init_generator, drawing_from
from torchrl_sc.population import make_actor

__all__ = ["TD3_DEFAULTS", "BoundCritic", "TD3Agent", "TD3Stepper"]

# CEM-RL's es_grad.py / TD3 defaults: a view of the presets (kept for code that imports it)
TD3_DEFAULTS = {
    name: getattr(CEMRL, name)
    for name in (
        "actor_lr",
        "critic_lr",
        "tau",
        "batch_size",
        "policy_noise",
        "noise_clip",
        "policy_delay",
        "explore_sigma",
        "learning_starts",
    )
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


class TD3Stepper(StepperParts, TD3OptimizationStepper):
    """TorchRL's TD3 stepper, plus the target-network update on actor steps only, CEM-RL's
    critic-only step and its actors' policy-gradient backward.

    Args:
        optimizer_actor, optimizer_critic: the optimisers.
        target_updater: the :class:`~torchrl.objectives.SoftUpdate` of the loss (its
            ``loss_module`` is the :class:`~torchrl.objectives.TD3Loss`).

    Keyword Args:
        policy_delay: actor (and target) update every this many critic updates (TD3: 2).
        generator: the :class:`torch.Generator` (on the networks' device) that the target
            policy smoothing noise is drawn from; ``TD3Loss`` takes none, so its losses run
            inside :func:`~torchrl_sc.devices.drawing_from` (default ``None``: torch's global RNG).

    Examples:
        >>> agent = TD3Agent(3, 1, backend="core")
        >>> type(agent.stepper).__name__, agent.stepper.policy_update_delay
        ('TD3Stepper', 2)
    """

    def __init__(
        self,
        optimizer_actor: torch.optim.Optimizer,
        optimizer_critic: torch.optim.Optimizer,
        target_updater: SoftUpdate,
        *,
        policy_delay: int = CEMRL.policy_delay,
        generator: torch.Generator | None = None,
    ) -> None:
        checks.check("td3.policy_delay", policy_delay)
        super().__init__(optimizer_actor, optimizer_critic, policy_update_delay=policy_delay)
        self.target_updater = target_updater
        self.generator = generator
        self.actor_updates = 0
        self.loss: TD3Loss = target_updater.loss_module

    @property
    def num_updates(self) -> int:
        return self._update_counter

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        with drawing_from(self.generator):
            out = super().step(trainer, sub_batch)
        if self._update_counter % self.policy_update_delay == 0:
            self.actor_updates += 1
            self.target_updater.step()
        return out

    def critic_step(self, batch: TensorDictBase) -> torch.Tensor:
        """One critic-only Adam step on ``TD3Loss.value_loss`` (CEM-RL's
        ``critic.update``); returns the loss. The target networks are not moved."""
        with drawing_from(self.generator):
            loss, _ = self.loss.value_loss(batch)
        self.optimizer_critic.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer_critic.step()
        self.optimizer_critic.zero_grad(set_to_none=True)
        return loss.detach()

    def policy_backward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Backpropagate ``-sum_i mean_b Q_1(obs[i, b], action[i, b])`` into ``action``'s
        graph with the first critic fixed (CEM-RL's actor steps, ``[m, B, .]`` inputs);
        returns ``Q_1`` ``[m, B, 1]`` (detached)."""
        network = self.loss.qvalue_network
        params = self.loss.qvalue_network_params[0].detach()
        td = TensorDict({"observation": obs, "action": action}, batch_size=obs.shape[:-1])
        with params.to_module(network):
            q = network(td).get("state_action_value")
        (-q.squeeze(-1).mean(-1).sum()).backward()
        return q.detach()


class TD3Agent(AgentParts):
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
        backend: ``"fast"`` (the fast backend's lean update) or ``"core"`` (the TorchRL
            loss); ``None`` (default): the process's (:mod:`torchrl_sc.backends`: fast when
            installed). :attr:`backend` says which runs.
        device: where the networks, their targets, the action spec and the optimiser
            states live (default CPU); initialised on the CPU, then moved.
        generator: a CPU :class:`torch.Generator` the initial weights are drawn from
            (default: torch's global RNG).
        noise_generator: a :class:`torch.Generator` on ``device`` that the target policy
            smoothing noise is drawn from (:class:`TD3Stepper`; on another device than the
            CPU also ``TD3Loss``'s resampled second critic; default: torch's global RNG).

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
        actor_lr: float = CEMRL.actor_lr,
        critic_lr: float = CEMRL.critic_lr,
        gamma: float = TABLE2.gamma,
        tau: float = CEMRL.tau,
        policy_noise: float = CEMRL.policy_noise,
        noise_clip: float = CEMRL.noise_clip,
        policy_delay: int = CEMRL.policy_delay,
        layer_norm: bool = True,
        critic_hidden: Sequence[int] = TABLE2.critic_hidden,
        backend: str | None = None,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
        noise_generator: torch.Generator | None = None,
    ) -> None:
        check_rl_settings(actor_lr=actor_lr, critic_lr=critic_lr, gamma=gamma, tau=tau)
        checks.check("td3.policy_noise", policy_noise)
        checks.check("td3.noise_clip", noise_clip)  # policy_delay: TD3Stepper's check
        check_init_generator(generator)
        stepper_cls = backends.resolve("td3_stepper", backend, TD3Stepper)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.device = torch.device(device if device is not None else "cpu")
        if noise_generator is not None and noise_generator.device.type != self.device.type:
            raise ValueError(
                f"noise_generator: must draw on the agent's device ({self.device}), got one on {noise_generator.device}"
            )
        # TD3Loss draws too (it resamples its second critic, on the agent's device)
        second_critic = noise_generator if self.device.type != "cpu" else None
        with drawing_from(generator), drawing_from(second_critic):
            self.actor: TensorDictModule = make_actor(obs_dim, action_dim, layer_norm=layer_norm).to(self.device)
            # CEM-RL's critic is the 400-300 MLP on concat(s, a) (its TD3 code), not ERL's two streams
            critic = make_critic(obs_dim, action_dim, arch="text", hidden=critic_hidden).to(self.device)
            spec = Bounded(-1.0, 1.0, shape=(action_dim,), device=self.device)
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
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma, device=self.device)
        self.target_updater = stepper_cls.make_target_updater(self.loss, tau)
        self.actor_lr = actor_lr
        self.actor_optim = stepper_cls.make_optimizer(self.loss.actor_network_params.values(True, True), actor_lr)
        self.critic_optim = stepper_cls.make_optimizer(self.loss.qvalue_network_params.values(True, True), critic_lr)
        self.stepper = stepper_cls(
            self.actor_optim,
            self.critic_optim,
            self.target_updater,
            policy_delay=policy_delay,
            generator=noise_generator,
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
        loss = self.stepper.critic_step(batch)
        self.target_updater.step()
        return loss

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
