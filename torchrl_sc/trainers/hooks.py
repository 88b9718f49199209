"""The hooks that make a TorchRL trainer a hybrid, after the ranking
(:class:`~torchrl_sc.trainers.ranking.RankHook`): the evolution step and the RL sync, and
the once-per-generation check that stops a diverged RL agent (:class:`LossCheckHook`).

They read the generation's ranked population TensorDict (``RankHook.td``) and find each
other among the modules the trainer registered; they work on the library's
:class:`~torchrl_sc.trainers.hybrid.HybridTrainer` and on a user's plain
:class:`torchrl.trainers.Trainer` alike. Each raises at ``register`` when it cannot work
there.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.configs import checks
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, GAResult, rl_sync_slot
from torchrl_sc.faults import TrainingDivergedError
from torchrl_sc.modules import registered_module
from torchrl_sc.population import Population
from torchrl_sc.trainers.ranking import RankHook, ranking_of

__all__ = ["EvolutionHook", "LossCheckHook", "RLSyncHook"]


class EvolutionHook(TrainerHookBase):
    """``batch_process``, after the ranking: one step of the evolutionary algorithm on this
    generation's ranked population (:attr:`RankHook.td <torchrl_sc.trainers.ranking.RankHook.td>`).

    After a generation the surrogate ranked, and with the control's ``elite_protection``,
    the step gets the recorded champion as ``protect=`` (Section 4.2.3: it is put back in
    place of the worst individual that is not a new elite). Also keeps ERL's RL selection
    statistics: after a real evaluation, the role the step gave to the slot holding the RL
    actor's latest copy (elite / selected / discarded, Fig. 8). Register it after the
    :class:`~torchrl_sc.trainers.ranking.RankHook`.

    Args:
        population: the population evolved in place.
        algorithm: an object with ``step(population, fitness, *, protect=None) -> GAResult``
            (and, optionally, ``check_population(population)``, called here: a population
            it cannot step raises before any work).

    Attributes:
        result: the latest step's :class:`~torchrl_sc.evolution.ga.GAResult`.
        rl_roles: how often the synchronised RL actor was ranked elite / selected /
            discarded.
        timings: accumulated ``evolution`` seconds.

    Raises:
        ConfigError: ``algorithm.check_population`` rejects ``population`` (e.g. the
            GAs' ``pop_size: must be an integer >= 2``).
        TypeError / ValueError at :meth:`register`: no ranking registered before it, or one
            that ranks another population.

    Examples:
        >>> from torchrl_sc import ERLGeneticAlgorithm, make_actor
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), 4)
        >>> EvolutionHook(pop, ERLGeneticAlgorithm(0.3)).rl_roles
        {'elite': 0, 'selected': 0, 'discarded': 0}
    """

    def __init__(self, population: Population, algorithm: ERLGeneticAlgorithm) -> None:
        check_population = getattr(algorithm, "check_population", None)
        if check_population is not None:  # a population it cannot step: say so before any work
            check_population(population)
        self.population = population
        self.algorithm = algorithm
        self.ranking: RankHook | None = None
        self.trainer: Any = None
        self.result: GAResult | None = None
        self.rl_roles = {"elite": 0, "selected": 0, "discarded": 0}
        self.timings: dict[str, float] = defaultdict(float)

    def __call__(self, batch: TensorDictBase) -> None:
        ranking = self.ranking
        assert ranking is not None and ranking.td is not None, "register the EvolutionHook after a RankHook"
        td = ranking.td
        real = bool(td.get("real").all())
        control = ranking.control
        protect = ranking.record.champion if not real and control is not None and control.elite_protection else None
        t0 = time.perf_counter()
        self.result = self.algorithm.step(self.population, td.get("fitness"), protect=protect)
        rl_sync = registered_module(self.trainer, lambda m: isinstance(m, RLSyncHook))
        slot = rl_sync.slot_in(td, ranking.generation) if rl_sync is not None and real else None
        if slot is not None:
            self.rl_roles[self.result.role_of(slot)] += 1
        self.timings["evolution"] += time.perf_counter() - t0

    def register(self, trainer: Trainer, name: str = "evolution") -> None:
        ranking = ranking_of(trainer)
        if ranking is None:
            raise TypeError("EvolutionHook.register: register a RankHook (which ranks the population) first")
        if ranking.population is not self.population:
            raise ValueError("EvolutionHook.register: the trainer ranks another population than this hook evolves")
        self.ranking, self.trainer = ranking, trainer
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {
            "algorithm": self.algorithm.state_dict(),
            "result": None if self.result is None else dataclasses.asdict(self.result),
            "rl_roles": dict(self.rl_roles),
            "timings": dict(self.timings),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.algorithm.load_state_dict(state_dict["algorithm"])
        result = state_dict["result"]
        self.result = None if result is None else GAResult(**result)
        self.rl_roles.update(state_dict["rl_roles"])
        self.timings.clear()
        self.timings.update(state_dict["timings"])


class RLSyncHook(TrainerHookBase):
    """``post_steps``: every ``period`` generations, copy the RL actor into the population.

    The copy replaces the slot chosen by :func:`~torchrl_sc.evolution.ga.rl_sync_slot`
    (the worst individual of this generation's ranking unless it now holds a new elite,
    as in the authors' SERL scripts). Following the paper (Alg. 4, line 10) it only
    happens after a *real* evaluation; with ``wait_for_learning`` (ERL / SERL) only once
    the agent has started learning (a gradient update happened: counted at
    ``post_optim``), without it (PDERL's ``agent.py``) from the first generation.

    Args:
        population: the population.
        actor: the RL actor.
        period: sync period in generations (Table 3).

    Keyword Args:
        wait_for_learning: no sync before the trainer's first gradient update.

    Attributes:
        slot: the slot of the latest copy (``None`` before the first), made in generation
            ``synced_at``.

    Raises:
        TypeError at :meth:`register`: no ranking and evolution registered before it.

    Examples:
        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> trainer.rl_sync.period, trainer.rl_sync.wait_for_learning  # Table 3 (Hopper); ERL
        (1, True)
    """

    def __init__(
        self,
        population: Population,
        actor: TensorDictModule,
        period: int,
        *,
        wait_for_learning: bool = True,
    ) -> None:
        checks.check("sync_period", period)
        self.population = population
        self.actor = actor
        self.period = period
        self.wait_for_learning = bool(wait_for_learning)
        self.ranking: RankHook | None = None
        self.evolution: EvolutionHook | None = None
        self.updates_seen = 0
        self.num_syncs = 0
        self.slot: int | None = None
        self.synced_at = 0

    def slot_in(self, td: TensorDictBase, generation: int) -> int | None:
        """Where the copy made in the generation before ``generation`` is in the ranked
        population TensorDict ``td`` (IC's preselection moves or drops it: ``"pool_index"``);
        ``None`` when there was no copy then, or it was dropped."""
        if self.slot is None or self.synced_at != generation - 1:
            return None
        if "pool_index" not in td.keys():
            return self.slot
        hits = (td.get("pool_index") == self.slot).nonzero().flatten()
        return int(hits[0]) if len(hits) else None

    def _count_update(self) -> None:
        self.updates_seen += 1

    def __call__(self) -> None:
        ranking, evolution = self.ranking, self.evolution
        assert ranking is not None and evolution is not None
        td = ranking.td
        if td is None or not bool(td.get("real").all()) or ranking.generation % self.period:
            return
        if self.wait_for_learning and self.updates_seen == 0:
            return
        slot = rl_sync_slot(td.get("fitness"), evolution.result)
        self.population.replace(slot, self.actor)
        self.slot, self.synced_at = slot, ranking.generation
        self.num_syncs += 1

    def register(self, trainer: Trainer, name: str = "rl_sync") -> None:
        ranking = ranking_of(trainer)
        evolution = registered_module(trainer, lambda m: isinstance(m, EvolutionHook))
        if ranking is None or evolution is None:
            raise TypeError("RLSyncHook.register: register the RankHook and the EvolutionHook first")
        if ranking.population is not self.population:
            raise ValueError("RLSyncHook.register: the trainer ranks another population than this hook's")
        self.ranking, self.evolution = ranking, evolution
        trainer.register_op("post_optim", self._count_update)
        trainer.register_op("post_steps", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {
            "num_syncs": self.num_syncs,
            "updates_seen": self.updates_seen,
            "slot": self.slot,
            "synced_at": self.synced_at,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.num_syncs = int(state_dict["num_syncs"])
        self.updates_seen = int(state_dict["updates_seen"])
        self.slot = state_dict["slot"]
        self.synced_at = int(state_dict["synced_at"])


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
