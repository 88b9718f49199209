"""CEM-RL (Pourchot & Sigaud, ICLR 2019), SCEM-RL-G / SCEM-RL-I (Wang et al., 2022,
Appendix D), and CEM-RL's two baselines, sep-CEM alone and TD3 alone.

One generation (``es_grad.py``), mapped onto the trainer's stages:

1. ``collect``: every individual (sampled by sep-CEM, half of them then trained by TD3's
   critic) runs one real episode; all transitions go to the replay buffer;
2. ``batch_process``: sep-CEM ``tell`` with the fitness, ``ask`` a new population;
3. ``optim_steps``: as many critic updates as frames were collected; the critic's TD target
   policy is, in turn, each of the ``grad_actors`` first new samples
   (:class:`CEMRLCriticStepper`);
4. ``post_steps``: the ``grad_actors`` first samples each take as many actor steps (TD3's
   deterministic policy gradient through the first critic, fresh Adam) as frames were
   collected, all of them in one batched step (:class:`CEMRLActorHook`).

The evolution step sees the population *after* the gradient steps, as in the reference
(Lamarckian: the CEM learns from the improved actors).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.trainers import OptimizationStepper, Trainer, TrainerHookBase

from torchrl_sc.agents.td3 import TD3Agent
from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import CEMRL
from torchrl_sc.faults import TrainingDivergedError
from torchrl_sc.fitness.critic import storage_column
from torchrl_sc.optim import make_adam, stacked_params
from torchrl_sc.population import Population

__all__ = [
    "CEMRLActorHook",
    "CEMRLCriticStepper",
]


class CEMRLCriticStepper(OptimizationStepper):
    """CEM-RL's critic phase: one TD3 critic update per call (twin critics, clipped
    double-Q, target policy smoothing) with the target policy switched every
    ``ceil(num / grad_actors)`` calls to the next gradient actor of the population.

    Args:
        agent: the :class:`~torchrl_sc.agents.td3.TD3Agent`.
        population: the population whose first ``grad_actors`` slots are the gradient actors.
        grad_actors: how many (CEM-RL: ``pop_size // 2``).
    """

    def __init__(self, agent: TD3Agent, population: Population, grad_actors: int) -> None:
        checks.check_grad_actors(grad_actors, len(population))
        self.agent = agent
        self.population = population
        self.grad_actors = grad_actors
        self.chunk = 1
        self.calls = 0
        self.num_updates = 0
        self.target_switches: list[int] = []

    def start_generation(self, num: int) -> None:
        """Called by the trainer before this generation's ``num`` updates."""
        self.calls = 0
        self.chunk = max(1, math.ceil(num / max(1, self.grad_actors)))
        self.target_switches = []

    def step(self, trainer: Trainer | None, sub_batch: TensorDictBase) -> TensorDictBase:
        if self.grad_actors and self.calls % self.chunk == 0:
            i = min(self.calls // self.chunk, self.grad_actors - 1)
            self.agent.set_target_policy(self.population.params[i])
            self.target_switches.append(i)
        self.calls += 1
        self.num_updates += 1
        loss = self.agent.critic_update(sub_batch)
        return TensorDict(loss_qvalue=loss)

    def state_dict(self) -> dict:
        return {"num_updates": self.num_updates, "agent": self.agent.state_dict()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.num_updates = int(state_dict["num_updates"])
        self.agent.load_state_dict(state_dict["agent"])


class CEMRLActorHook(TrainerHookBase):
    """``post_steps``: CEM-RL's actor phase, batched over the gradient actors.

    Each of the first ``grad_actors`` individuals takes as many Adam steps (fresh optimiser,
    the agent's actor learning rate) on ``-Q_1(s, pi_i(s))`` as the critic took this
    generation, each on its own batch of replay states, and is written back into the
    population. All actors step together: one vmapped forward/backward per step, one Adam
    over their stacked parameters (element-wise, so identical to one Adam per actor). The
    agent's own actor is then set to the first of them (the TD3 actor of ``sc.candidates=rl``).

    Args:
        population: the population.
        agent: the :class:`~torchrl_sc.agents.td3.TD3Agent` (its first critic, detached).
        replay_buffer: the shared replay buffer.
        grad_actors: how many individuals take gradient steps.

    Keyword Args:
        batch_size: states per actor per step (CEM-RL: 100).
        generator: the CPU :class:`torch.Generator` the states' rows are drawn from
            (default: torch's global RNG).
    """

    def __init__(
        self,
        population: Population,
        agent: TD3Agent,
        replay_buffer,
        grad_actors: int,
        *,
        batch_size: int = CEMRL.batch_size,
        generator: torch.Generator | None = None,
    ) -> None:
        checks.check_grad_actors(grad_actors, len(population))
        checks.check("batch_size", batch_size)
        self.population = population
        self.agent = agent
        self.replay_buffer = replay_buffer
        self.grad_actors = grad_actors
        self.batch_size = batch_size
        self.generator = generator
        self.trainer: Any = None
        self.actor_steps = 0
        self.metrics: dict[str, float] = {}
        self.timings: dict[str, float] = defaultdict(float)

    def _sample_states(self, m: int) -> torch.Tensor:
        """``m`` states drawn uniformly with replacement (CEM-RL's ``memory.sample``). A
        TorchRL tensor storage is read directly: the buffer's own ``sample`` is built for
        its configured batch size and would copy every key of the transitions."""
        rb = self.replay_buffer
        column = storage_column(rb.storage, "observation") if hasattr(rb, "storage") else None
        if column is None or not isinstance(column, torch.Tensor):
            return rb.sample(batch_size=m).get("observation")
        idx = torch.randint(len(rb), (m,), generator=self.generator)
        return column[idx]

    def train_actors(self, steps: int) -> float:
        """Run ``steps`` batched actor steps now; returns the last mean actor loss."""
        g = self.grad_actors
        if g == 0 or steps <= 0:
            return float("nan")
        idx = torch.arange(g)
        params, leaves = stacked_params(self.population.params[idx])
        optim = make_adam(leaves, lr=self.agent.actor_lr)
        q = torch.full((), float("nan"))
        for _ in range(steps):
            obs = self._sample_states(g * self.batch_size).reshape(g, self.batch_size, -1)
            action = self.population.apply(params, obs)
            optim.zero_grad(set_to_none=True)
            # -sum_i mean_b Q_1(s, pi_i(s)) through the first critic, held fixed
            q = self.agent.stepper.policy_backward(obs, action)
            optim.step()
        # once, after the last step: a NaN / inf in any step's gradient stays in Adam's state
        # and the weights, so the last Q values and the weights show it (no per-step work)
        self._check_finite(q.detach().reshape(g, -1).sum(1), leaves, steps)  # before the write-back
        last = float(-q.detach().mean())
        with torch.no_grad():
            self.population.params[idx] = params.detach()
        # the agent's actor mirrors the first gradient actor: "the TD3 actor" that IC's
        # candidates="rl" perturbs and that checkpoints export
        self.agent.set_policy(self.population.params[0])
        self.actor_steps += steps
        return last

    def _check_finite(self, q: torch.Tensor, leaves: list[torch.Tensor], steps: int) -> None:
        """Raise :class:`~torchrl_sc.faults.TrainingDivergedError` when an actor's Q values
        or its new parameters are not finite (one host read for the whole actor phase)."""
        weights = torch.stack([leaf.detach().reshape(self.grad_actors, -1).sum(1) for leaf in leaves])
        finite = torch.isfinite(q.to(weights.device)) & torch.isfinite(weights.sum(0))
        if bool(finite.all()):
            return
        bad = [int(i) for i in torch.nonzero(~finite).flatten()]
        raise TrainingDivergedError(
            f"CEM-RL actor loss is NaN at actor step {self.actor_steps + steps}: gradient actor(s) {bad} "
            f"of {self.grad_actors} have non-finite Q values or weights after this generation's {steps} steps; "
            "they were not written back (try a lower actor_lr, or check the env's rewards and observations)",
            update=self.actor_steps + steps,
            losses=["cem/actor_loss"],
        )

    def __call__(self) -> None:
        self.metrics = {}
        steps = self.trainer.updates_this_generation if self.trainer is not None else 0
        if not steps:
            return
        t0 = time.perf_counter()
        loss = self.train_actors(steps)
        self.timings["updates"] += time.perf_counter() - t0
        self.metrics["cem/actor_loss"] = loss

    def register(self, trainer: Trainer, name: str = "cem_actor_steps") -> None:
        """On a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer` (it reads how many critic
        updates the generation made: ``updates_this_generation``)."""
        if not isinstance(getattr(trainer, "updates_this_generation", None), int):
            raise TypeError("CEMRLActorHook.register: needs a HybridTrainer (its per-generation update count)")
        self.trainer = trainer
        trainer.register_op("post_steps", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict:
        return {"actor_steps": self.actor_steps, "timings": dict(self.timings)}

    def load_state_dict(self, state_dict: dict) -> None:
        self.actor_steps = int(state_dict["actor_steps"])
        self.timings.clear()
        self.timings.update(state_dict["timings"])
