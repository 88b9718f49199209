"""The hooks that make a TorchRL trainer a hybrid: the evolution step and the RL sync, and
the once-per-generation check that stops a diverged RL agent (:class:`LossCheckHook`).

Both work on the library's :class:`~torchrl_sc.trainers.hybrid.HybridTrainer` and on a
user's plain :class:`torchrl.trainers.Trainer` with TorchRL's own collector running the RL
actor. On the latter, :class:`EvolutionHook` also ranks the population (``evaluator=``)
and adds its transitions to the generation's batch, so that the trainer counts them and
the replay buffer (registered after it) stores them; an SC control
(``GenerationControl(...).register(trainer)``) then steers that ranking. Each hook raises
at ``register`` when it cannot work there.
"""

from __future__ import annotations

import time
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.trainers import ReplayBufferTrainer, Trainer, TrainerHookBase

from torchrl_sc.collectors.population import PopulationCollector
from torchrl_sc.configs import checks
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, rl_sync_slot
from torchrl_sc.faults import TrainingDivergedError
from torchrl_sc.population import Population
from torchrl_sc.registry import attach, attached, population_evaluation
from torchrl_sc.trainers.state import GenerationState, PopulationEvaluation

__all__ = ["EvolutionHook", "LossCheckHook", "RLSyncHook"]


def _registered_replay_extend(trainer: Trainer) -> bool:
    """Whether a TorchRL ``ReplayBufferTrainer.extend`` is already a ``batch_process`` op
    (reads TorchRL's op list: there is no public accessor)."""
    ops = getattr(trainer, "_batch_process_ops", [])
    # TorchRL wraps each op in a timing closure that keeps the op as ``__wrapped__``
    return any(
        isinstance(getattr(getattr(op, "__wrapped__", op), "__self__", None), ReplayBufferTrainer) for op, _ in ops
    )


def append_transitions(
    batch: TensorDictBase, transitions: TensorDictBase | None, keys: list | None = None
) -> TensorDictBase:
    """One generation's batch: a TorchRL collector's ``batch`` (flattened) followed by the
    population's ``transitions``, on ``keys`` (default: the entries both have), in
    ``batch``'s dtypes and without dim names, so that every generation's batch has the
    layout the replay buffer's storage took from the first one.

    Examples:
        >>> from tensordict import TensorDict
        >>> rl = TensorDict(observation=torch.zeros(2, 3, 11), batch_size=[2, 3])
        >>> pop = TensorDict(observation=torch.ones(5, 11), individual=torch.zeros(5), batch_size=[5])
        >>> append_transitions(rl, pop).batch_size
        torch.Size([11])
    """
    flat = batch.reshape(-1)
    if keys is None:
        if transitions is None:
            raise ValueError("keys: needed when there are no transitions to take them from")
        keys = [k for k in flat.keys(True, True) if k in transitions.keys(True, True)]
    if not keys:
        raise ValueError("the collector's batch and the population's transitions share no entries")
    parts = [flat.select(*keys)]
    if transitions is not None and transitions.numel():
        ours = transitions.select(*keys)
        for key in keys:
            ours.set(key, ours.get(key).to(flat.get(key).dtype).reshape(-1, *flat.get(key).shape[1:]))
        parts.append(ours)
    out = torch.cat(parts, 0) if len(parts) > 1 else parts[0].clone()
    out.names = None
    return out


class EvolutionHook(TrainerHookBase):
    """``batch_process``: one step of the evolutionary algorithm on this generation's fitness.

    On the library's trainers the collector ranks the population; on a user's TorchRL
    trainer, give ``evaluator=`` and the hook ranks it first (real episodes, or through an
    attached SC control) and returns the generation's batch with the population's
    transitions appended. Register it *before* the replay buffer's ``extend`` so that they
    are stored. Also keeps ERL's RL selection statistics: after a real evaluation, the role
    the GA gave to the slot holding the RL actor's latest copy (elite / selected /
    discarded, Fig. 8).

    Args:
        state: the shared :class:`~torchrl_sc.trainers.state.GenerationState`.
        population: the population evolved in place.
        algorithm: an object with ``step(population, fitness) -> GAResult`` (and, optionally,
            ``check_population(population)``, called here: a population it cannot step
            raises before any work).

    Keyword Args:
        evaluator: a :class:`~torchrl_sc.collectors.population.PopulationCollector`: rank
            the population here (a trainer whose collector does not).
        trials: episodes per individual with ``evaluator`` (Table 3).

    Raises:
        ConfigError: ``algorithm.check_population`` rejects ``population`` (e.g. the
            GAs' ``pop_size: must be an integer >= 2``).
        RuntimeError / TypeError at :meth:`register`: nothing ranks the population (no
            ``evaluator`` and a collector that does not), or both do, or the replay
            buffer's ``extend`` runs before it.

    Examples:
        >>> from torchrl_sc import ERLGeneticAlgorithm, PopulationCollector, make_actor
        >>> state, pop = GenerationState(), Population.from_factory(lambda: make_actor(11, 3), 4)
        >>> hook = EvolutionHook(state, pop, ERLGeneticAlgorithm(0.3), evaluator=PopulationCollector("Hopper-v5"))
        >>> hook.evaluation.trials
        1
    """

    def __init__(
        self,
        state: GenerationState,
        population: Population,
        algorithm: ERLGeneticAlgorithm,
        *,
        evaluator: PopulationCollector | None = None,
        trials: int = 1,
    ) -> None:
        check_population = getattr(algorithm, "check_population", None)
        if check_population is not None:  # a population it cannot step: say so before any work
            check_population(population)
        self.state = state
        self.population = population
        self.algorithm = algorithm
        self.evaluation = (
            PopulationEvaluation(state, evaluator, population, trials=trials) if evaluator is not None else None
        )
        self._keys: list | None = None  # the entries a generation's batch keeps (set by the first)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase | None:
        st = self.state
        out = None
        if self.evaluation is not None:
            st.begin()
            st.rl_frames = batch.numel()
            transitions = self.evaluation()
            if self._keys is None:
                self._keys = [
                    k for k in batch.keys(True, True) if transitions is not None and k in transitions.keys(True, True)
                ]
            out = append_transitions(batch, transitions, self._keys)
        if st.fitness is None:
            return out
        t0 = time.perf_counter()
        st.ga = self.algorithm.step(self.population, st.fitness)
        if st.real and st.rl_slot is not None:
            st.rl_roles[st.ga.role_of(st.rl_slot)] += 1
        st.rl_slot = None  # the slot's content changed (or is an unchanged elite copy elsewhere)
        st.timings["evolution"] += time.perf_counter() - t0
        return out

    def register(self, trainer: Trainer, name: str = "evolution") -> None:
        feeding = population_evaluation(trainer)
        if self.evaluation is None and feeding is None:
            raise TypeError(
                "EvolutionHook.register: nothing on this trainer ranks the population; pass "
                "evaluator=PopulationCollector(...) (and trials=) so the hook evaluates it"
            )
        if self.evaluation is not None and feeding is not None:
            raise RuntimeError(
                "EvolutionHook.register: the trainer's collector already ranks a population; drop evaluator="
            )
        if feeding is not None and (feeding.population is not self.population or feeding.state is not self.state):
            raise ValueError("EvolutionHook.register: the collector ranks another population or state than this hook's")
        if self.evaluation is not None:
            if _registered_replay_extend(trainer):
                raise RuntimeError(
                    "EvolutionHook.register: register it before the replay buffer's extend, "
                    "so the population's transitions are stored"
                )
            attach(trainer, "population_evaluation", self.evaluation)
        attach(trainer, "evolution", self)
        if hasattr(trainer, "updates_done"):  # a HybridTrainer: it declares the slots
            trainer.evolution = self
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"algorithm": self.algorithm.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.algorithm.load_state_dict(state_dict["algorithm"])


class RLSyncHook(TrainerHookBase):
    """``post_steps``: every ``period`` generations, copy the RL actor into the population.

    The copy replaces the slot chosen by :func:`~torchrl_sc.evolution.ga.rl_sync_slot`
    (the worst individual of this generation's ranking unless it now holds a new elite,
    as in the authors' SERL scripts). Following the paper (Alg. 4, line 10) it only
    happens after a *real* evaluation; with ``wait_for_learning`` (ERL / SERL) only once
    the agent has started learning (a gradient update happened: counted at
    ``post_optim``), without it (PDERL's ``agent.py``) from the first generation.

    Args:
        state: the shared :class:`~torchrl_sc.trainers.state.GenerationState`.
        population: the population.
        actor: the RL actor.
        period: sync period in generations (Table 3).

    Keyword Args:
        wait_for_learning: no sync before the trainer's first gradient update.

    Raises:
        TypeError at :meth:`register`: nothing on the trainer ranks this population
            (register the :class:`EvolutionHook` first).

    Examples:
        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> trainer.rl_sync.period, trainer.rl_sync.wait_for_learning  # Table 3 (Hopper); ERL
        (1, True)
    """

    def __init__(
        self,
        state: GenerationState,
        population: Population,
        actor: TensorDictModule,
        period: int,
        *,
        wait_for_learning: bool = True,
    ) -> None:
        checks.check("sync_period", period)
        self.state = state
        self.population = population
        self.actor = actor
        self.period = period
        self.wait_for_learning = bool(wait_for_learning)
        self.updates_seen = 0
        self.num_syncs = 0

    def target_slot(self) -> int:
        """The slot the RL actor would replace now."""
        return rl_sync_slot(self.state.fitness, self.state.ga)

    def _count_update(self) -> None:
        self.updates_seen += 1

    def __call__(self) -> None:
        st = self.state
        if not st.real or st.fitness is None or st.generation % self.period:
            return
        if self.wait_for_learning and self.updates_seen == 0:
            return
        slot = self.target_slot()
        self.population.replace(slot, self.actor)
        st.rl_slot = slot
        self.num_syncs += 1

    def register(self, trainer: Trainer, name: str = "rl_sync") -> None:
        feeding = population_evaluation(trainer)
        if feeding is None or attached(trainer, "evolution") is None:
            raise TypeError("RLSyncHook.register: register the EvolutionHook (which ranks the population) first")
        if feeding.population is not self.population or feeding.state is not self.state:
            raise ValueError("RLSyncHook.register: the trainer ranks another population or state than this hook's")
        if hasattr(trainer, "updates_done"):  # a HybridTrainer: it declares the slots
            trainer.rl_sync = self
        trainer.register_op("post_optim", self._count_update)
        trainer.register_op("post_steps", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"num_syncs": self.num_syncs, "updates_seen": self.updates_seen}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.num_syncs = int(state_dict["num_syncs"])
        self.updates_seen = int(state_dict.get("updates_seen", 0))


class LossCheckHook(TrainerHookBase):
    """``post_optim_complete_log``: raise :class:`TrainingDivergedError` when this
    generation's RL losses are not finite.

    TorchRL's ``Trainer.optim_steps`` already keeps the running mean of every loss the
    stepper returns over the generation's updates (``average_losses``); a NaN or ``inf``
    in any update stays in that mean. The hook reads it once per generation, after the
    last update and before the ``post_steps`` hooks (the RL sync), with one
    ``torch.isfinite`` over all losses: a single device-to-host read per generation, none
    per update.

    Examples:
        >>> from tensordict import TensorDict
        >>> hook = LossCheckHook()
        >>> hook(10, TensorDict(loss_value=torch.tensor(0.5), batch_size=[])) is None
        True
        >>> hook(20, TensorDict(loss_value=torch.tensor(float("nan")), batch_size=[]))
        Traceback (most recent call last):
        ...
        torchrl_sc.faults.TrainingDivergedError: RL loss is NaN at update 20: loss_value is not finite in updates 11-20 (the mean over the generation's updates); the RL agent diverged (try a lower actor_lr / critic_lr, or check the env's rewards and observations)
    """

    def __init__(self) -> None:
        self.last_update = 0  # optim count at the previous check
        self.checks = 0

    def __call__(self, optim_steps: int, average_losses: TensorDictBase | None) -> None:
        first, self.last_update = self.last_update + 1, int(optim_steps)
        if average_losses is None:
            return None
        values = [v for v in average_losses.values(True, True) if v.is_floating_point()]
        self.checks += 1
        if not values:
            return None
        if bool(torch.isfinite(torch.stack([v.detach().float().sum() for v in values])).all()):
            return None
        bad = [
            k
            for k, v in average_losses.items(True, True)
            if v.is_floating_point() and not bool(torch.isfinite(v).all())
        ]
        kind = "NaN" if any(bool(torch.isnan(average_losses.get(k)).any()) for k in bad) else "infinite"
        bad = [".".join(k) if isinstance(k, tuple) else k for k in bad]
        names = ", ".join(bad)
        raise TrainingDivergedError(
            f"RL loss is {kind} at update {optim_steps}: {names} {'is' if len(bad) == 1 else 'are'} not finite in "
            f"updates {first}-{optim_steps} (the mean over the generation's updates); the RL agent diverged "
            "(try a lower actor_lr / critic_lr, or check the env's rewards and observations)",
            update=int(optim_steps),
            losses=bad,
        )

    def register(self, trainer: Any, name: str = "loss_check") -> None:
        trainer.register_op("post_optim_complete_log", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {"last_update": self.last_update, "checks": self.checks}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.last_update = int(state_dict["last_update"])
        self.checks = int(state_dict["checks"])
