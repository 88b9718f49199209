"""The DDPG agent of ERL / SERL, assembled from TorchRL objectives (Table 2 settings).

* actor: :func:`~torchrl_sc.population.make_actor` (64-64 tanh, LayerNorm option), with the
  output layer scaled by 0.1 at init as in ERL's RL actor;
* critic: ``Q(s, a)``, by default the authors' code's :class:`TwoStreamCritic` (state and
  action streams of 200, concatenated, ``-> 300`` with LayerNorm -> 1, ELU); ``critic="text"``
  gives Section 5.2's ``concat(s, a) -> 400 -> 300 -> 1`` ELU MLP; output layer scaled by
  0.1 at init (ERL) in both;
* loss: :class:`torchrl.objectives.DDPGLoss` with a target actor and a target critic, TD(0)
  targets with ``gamma = 0.99``, bootstrapping cut only on *termination* (not time-limit
  truncation);
* targets: :class:`torchrl.objectives.SoftUpdate` with ``tau = 0.001``;
* optimisers: ``torch.optim.Adam`` (fused), actor lr 5e-5, critic lr 5e-4, critic gradient
  norm clipped at 10 (ERL);
* updates go through :class:`DDPGOptimizationStepper`, a TorchRL
  :class:`~torchrl.trainers.OptimizationStepper` (``compile=True``: through
  ``torch.compile``). An optional backend registers a faster subclass
  (:mod:`torchrl_sc.backends`, ``"ddpg_stepper"``; the library's is :mod:`torchrl_sc.fast`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import DDPGLoss, LossModule, SoftUpdate, ValueEstimators
from torchrl.trainers import OptimizationStepper, Trainer

from torchrl_sc import backends
from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.devices import check_init_generator, drawing_from
from torchrl_sc.optim import make_adam
from torchrl_sc.population import make_actor

__all__ = [
    "CRITIC_ARCHS",
    "AgentParts",
    "CriticArch",
    "DDPGAgent",
    "DDPGOptimizationStepper",
    "StepperParts",
    "TwoStreamCritic",
    "check_rl_settings",
    "make_critic",
]


class TwoStreamCritic(nn.Module):
    """The critic ``Q(s, a)`` of the authors' code (SERL ``core/ddpg.py``, the same in ERL's
    and PDERL's), which produced the paper's numbers (Table 2's ``400, 300`` critic; the
    architecture behind Appendix C / Table 6's ``C_f``)::

        h = cat([elu(state_embed(s)), elu(action_embed(a))])   # 200 + 200
        q = out(elu(norm(hidden(h))))                          # 400 -> 300 -> 1

    ``norm`` is ``nn.LayerNorm(300)`` (``use_ln=True`` there). The authors' LayerNorm is
    their own ``gamma * (x - mean) / (std + 1e-6) + beta`` with the *unbiased* standard
    deviation added to epsilon, where ``nn.LayerNorm`` divides by ``sqrt(biased variance +
    1e-5)``: the same normalisation up to a factor ``sqrt((n - 1) / n)`` (0.998 for 300
    features) and the epsilon's placement. The output layer's initial weight and bias are
    scaled by ``out_scale`` (``0.1`` there).

    Args:
        obs_dim, action_dim: input sizes.

    Keyword Args:
        embed_width: width of each stream (200).
        hidden_width: width of the hidden layer (300).
        layer_norm: the LayerNorm after the hidden layer (``False``: none).
        out_scale: scale of the output layer's initial parameters (``None``: PyTorch's init).

    Examples:
        >>> q = TwoStreamCritic(11, 3)
        >>> q(torch.zeros(5, 11), torch.zeros(5, 3)).shape
        torch.Size([5, 1])
        >>> [name for name, _ in q.named_parameters()][::2]
        ['state_embed.weight', 'action_embed.weight', 'hidden.weight', 'norm.weight', 'out.weight']
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        embed_width: int = 200,
        hidden_width: int = 300,
        layer_norm: bool = True,
        out_scale: float | None = 0.1,
    ) -> None:
        super().__init__()
        self.state_embed = nn.Linear(obs_dim, embed_width)
        self.action_embed = nn.Linear(action_dim, embed_width)
        self.hidden = nn.Linear(2 * embed_width, hidden_width)
        self.norm = nn.LayerNorm(hidden_width) if layer_norm else None
        self.out = nn.Linear(hidden_width, 1)
        if out_scale is not None:
            with torch.no_grad():
                self.out.weight.mul_(out_scale)
                self.out.bias.mul_(out_scale)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = torch.cat([F.elu(self.state_embed(observation)), F.elu(self.action_embed(action))], -1)
        h = self.hidden(h)
        if self.norm is not None:
            h = self.norm(h)
        return self.out(F.elu(h))


CriticArch = Literal["authors", "text"]  # for type checkers; the accepted values are checks'
CRITIC_ARCHS: tuple[str, ...] = checks.CRITIC_ARCHS


def make_critic(
    obs_dim: int,
    action_dim: int,
    *,
    arch: CriticArch = "authors",
    hidden: Sequence[int] = TABLE2.critic_hidden,
    out_scale: float | None = 0.1,
) -> ValueOperator:
    """The critic ``Q(s, a)`` as a TorchRL :class:`~torchrl.modules.ValueOperator` reading
    ``observation`` and ``action`` and writing ``state_action_value``.

    Args:
        obs_dim, action_dim: env dimensions.

    Keyword Args:
        arch: ``"authors"`` (default): the authors' code's critic, :class:`TwoStreamCritic`
            (state and action streams of ``hidden[0] / 2`` each, concatenated, then
            ``hidden[1]`` with LayerNorm, ELU); ``"text"``: the paper's text (Section 5.2),
            ``concat(s, a) -> hidden -> 1`` MLP with ELU.
        hidden: widths (Table 2: ``400, 300``). For ``"authors"`` exactly two, the first
            even: the concatenated streams' width and the hidden layer's.
        out_scale: scale of the output layer's initial weight and bias (ERL: 0.1).

    Raises:
        ValueError: an unknown ``arch``, or ``hidden`` that does not fit it.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(observation=torch.zeros(5, 11), action=torch.zeros(5, 3), batch_size=[5])
        >>> make_critic(11, 3)(td)["state_action_value"].shape
        torch.Size([5, 1])
        >>> type(make_critic(11, 3).module).__name__, type(make_critic(11, 3, arch="text").module).__name__
        ('TwoStreamCritic', 'MLP')
    """
    hidden = tuple(hidden)
    if arch == "authors":
        if len(hidden) != 2 or hidden[0] % 2 or min(hidden) < 1:
            raise ValueError(f"hidden must be two widths, the first even, for arch='authors', got {hidden}")
        net: nn.Module = TwoStreamCritic(
            obs_dim, action_dim, embed_width=hidden[0] // 2, hidden_width=hidden[1], out_scale=out_scale
        )
        return ValueOperator(net, in_keys=["observation", "action"])
    if arch != "text":
        raise ValueError(f"arch must be one of {CRITIC_ARCHS}, got {arch!r}")
    net = MLP(in_features=obs_dim + action_dim, out_features=1, num_cells=list(hidden), activation_class=nn.ELU)
    if out_scale is not None:
        last = [m for m in net.modules() if isinstance(m, nn.Linear)][-1]
        with torch.no_grad():
            last.weight.mul_(out_scale)
            last.bias.mul_(out_scale)
    return ValueOperator(net, in_keys=["observation", "action"])


def check_rl_settings(*, actor_lr: float, critic_lr: float, gamma: float, tau: float) -> None:
    """The config's rules of the RL settings every agent shares (DDPG, TD3): a bad one
    raises :class:`~torchrl_sc.configs.checks.ConfigError` before any network is built.

    Examples:
        >>> check_rl_settings(actor_lr=1e-4, critic_lr=1e-3, gamma=0.99, tau=0.001)
        >>> check_rl_settings(actor_lr=1e-4, critic_lr=1e-3, gamma=1.5, tau=0.001)
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: gamma: must be a number in (0, 1], got 1.5
    """
    for name, value in (("actor_lr", actor_lr), ("critic_lr", critic_lr), ("gamma", gamma), ("tau", tau)):
        checks.check(name, value)


class StepperParts:
    """What an agent builds for its stepper: the optimisers and the target updater. A
    backend's stepper subclass overrides these (e.g. a leaner Adam)."""

    #: whether updates run through a fused path (a backend's subclass sets it)
    fused: bool = False

    @staticmethod
    def make_optimizer(params: Iterable[torch.Tensor], lr: float) -> torch.optim.Optimizer:
        """The optimiser the agent builds for this stepper (:func:`~torchrl_sc.optim.make_adam`)."""
        return make_adam(params, lr)

    @staticmethod
    def make_target_updater(loss: LossModule, tau: float) -> SoftUpdate:
        """The target-network updater the agent builds for this stepper."""
        return SoftUpdate(loss, tau=tau)


class DDPGOptimizationStepper(StepperParts, OptimizationStepper):
    """One DDPG update: critic and actor Adam steps from one :class:`DDPGLoss` call.

    The actor loss is computed by TorchRL with the critic's parameters detached, so the
    summed backward gives each network exactly its own gradient. The critic's gradient
    norm is clipped (ERL: 10), and the actor's where ``actor_grad_clip`` is set (PDERL:
    10). Target networks are updated by the agent (or the trainer's
    ``post_optim`` hook) with :meth:`make_target_updater`'s
    :class:`~torchrl.objectives.SoftUpdate`.

    Args:
        loss: the :class:`~torchrl.objectives.DDPGLoss`.
        actor_optim, critic_optim: their optimisers.

    Keyword Args:
        critic_grad_clip: max gradient norm of the critic (``None``: no clipping).
        actor_grad_clip: max gradient norm of the actor (``None``, ERL's: no clipping;
            PDERL: 10).
        compile: run the update (loss, backward, clipping, both Adam steps) through
            ``torch.compile``, as TorchRL's sota scripts do. Opt-in: the first update
            compiles for minutes on a small CPU (cached in ``TORCHINDUCTOR_CACHE_DIR``).

    Examples:
        >>> agent = DDPGAgent(3, 1, backend="core")
        >>> type(agent.stepper).__name__, agent.stepper.fused
        ('DDPGOptimizationStepper', False)
    """

    def __init__(
        self,
        loss: DDPGLoss,
        actor_optim: torch.optim.Optimizer,
        critic_optim: torch.optim.Optimizer,
        *,
        critic_grad_clip: float | None = TABLE2.critic_grad_clip,
        actor_grad_clip: float | None = None,
        compile: bool = False,
    ) -> None:
        self.loss = loss
        self.actor_optim = actor_optim
        self.critic_optim = critic_optim
        self.critic_grad_clip = critic_grad_clip
        self.actor_grad_clip = actor_grad_clip
        self._critic_params = list(loss.value_network_params.values(True, True))
        self._actor_params = list(loss.actor_network_params.values(True, True))
        self.num_updates = 0
        self.compiled = bool(compile)
        self._update = torch.compile(self._eager_update) if compile else self._eager_update

    def _apply_gradients(self) -> None:
        """Clip the critic's gradient norm (ERL) and the actor's (PDERL), step both
        optimisers, drop the grads."""
        if self.critic_grad_clip is not None:
            nn.utils.clip_grad_norm_(self._critic_params, self.critic_grad_clip)
        if self.actor_grad_clip is not None:
            nn.utils.clip_grad_norm_(self._actor_params, self.actor_grad_clip)
        self.critic_optim.step()
        self.actor_optim.step()
        self.actor_optim.zero_grad(set_to_none=True)
        self.critic_optim.zero_grad(set_to_none=True)

    def _eager_update(self, sub_batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        losses = self.loss(sub_batch)
        loss_actor, loss_value = losses.get("loss_actor"), losses.get("loss_value")
        (loss_actor + loss_value).backward()
        self._apply_gradients()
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


class AgentParts:
    """What both agents share once built: which backend runs their updates, their repr and
    their checkpoint (the loss's parameters and targets, the stepper's optimisers and
    counters). A subclass sets ``obs_dim``, ``action_dim``, ``device``, ``loss`` and ``stepper``.

    Examples:
        >>> agent = DDPGAgent(3, 1, backend="core")
        >>> agent.backend, sorted(agent.state_dict())
        ('core', ['loss', 'stepper'])
    """

    obs_dim: int
    action_dim: int
    device: torch.device
    loss: LossModule
    stepper: OptimizationStepper

    @property
    def backend(self) -> str:
        """``"fast"`` when its updates run the fast backend's fused path, else ``"core"``."""
        return "fast" if self.stepper.fused else "core"

    def __repr__(self) -> str:
        return f"{type(self).__name__}(obs_dim={self.obs_dim}, action_dim={self.action_dim}, device={self.device}, backend={self.backend!r})"

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "stepper": self.stepper.state_dict()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.loss.load_state_dict(state_dict["loss"])
        self.stepper.load_state_dict(state_dict["stepper"])


class DDPGAgent(AgentParts):
    """DDPG as used in ERL and SERL (Table 2), built from TorchRL parts.

    Args:
        obs_dim, action_dim: env dimensions.

    Keyword Args:
        actor_lr, critic_lr, gamma, tau: Table 2.
        layer_norm: actor LayerNorm (must match the population's actors for syncing).
        critic: the critic's architecture, ``"authors"`` (default) or ``"text"``
            (:func:`make_critic`'s ``arch``).
        critic_hidden: critic widths (Table 2: 400, 300; for ``"authors"``: the two
            streams' concatenated width, then the hidden layer's).
        critic_grad_clip: ERL clips the critic gradient norm at 10.
        actor_grad_clip: PDERL also clips the actor's at 10 (``None``: ERL, no clipping).
        compile: ``torch.compile`` the update (:class:`DDPGOptimizationStepper`).
        backend: ``"fast"`` (the fast backend's lean update) or ``"core"`` (the TorchRL
            loss); ``None`` (default): the process's (:mod:`torchrl_sc.backends`: fast when
            installed). :attr:`backend` says which runs.
        device: where the networks, their targets and the optimiser states live (default
            CPU). The networks are initialised on the CPU and then moved, so a seed gives
            the same initial weights on every device; update batches must be there too.
        generator: a CPU :class:`torch.Generator` the initial weights are drawn from
            (default: torch's global RNG).

    Attributes:
        actor: the RL actor (TensorDictModule ``observation -> action``).
        critic: the critic (``ValueOperator`` ``(observation, action) -> state_action_value``).
        loss: :class:`~torchrl.objectives.DDPGLoss`.
        target_updater: a :class:`~torchrl.objectives.SoftUpdate`.
        stepper: a :class:`DDPGOptimizationStepper`.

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
        critic: CriticArch = "authors",
        critic_hidden: Sequence[int] = TABLE2.critic_hidden,
        critic_grad_clip: float | None = TABLE2.critic_grad_clip,
        actor_grad_clip: float | None = None,
        compile: bool = False,
        backend: str | None = None,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        checks.check("critic", critic)
        check_rl_settings(actor_lr=actor_lr, critic_lr=critic_lr, gamma=gamma, tau=tau)
        check_init_generator(generator)
        stepper_cls = backends.resolve("ddpg_stepper", backend, DDPGOptimizationStepper)
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.device = torch.device(device if device is not None else "cpu")
        with drawing_from(generator):
            self.actor: TensorDictModule = make_actor(obs_dim, action_dim, layer_norm=layer_norm, out_scale=0.1)
            self.critic = make_critic(obs_dim, action_dim, arch=critic, hidden=critic_hidden)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.loss = DDPGLoss(self.actor, self.critic, delay_actor=True, delay_value=True)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma, device=self.device)
        self.target_updater = stepper_cls.make_target_updater(self.loss, tau)
        self.actor_optim = stepper_cls.make_optimizer(self.loss.actor_network_params.values(True, True), actor_lr)
        self.critic_optim = stepper_cls.make_optimizer(self.loss.value_network_params.values(True, True), critic_lr)
        self.stepper = stepper_cls(
            self.loss,
            self.actor_optim,
            self.critic_optim,
            critic_grad_clip=critic_grad_clip,
            actor_grad_clip=actor_grad_clip,
            compile=compile,
        )

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One gradient update on ``batch`` (critic, actor, then target networks)."""
        out = self.stepper.step(None, batch)
        self.target_updater.step()
        return out
