"""The trainer adapter of the SC controls: a thin :class:`~torchrl.trainers.TrainerHookBase`
that routes each generation's population evaluation through a control.

The control (:class:`~torchrl_sc.control.generation.GenerationControl` or
:class:`~torchrl_sc.control.individual.IndividualControl`) decides; the hook runs the real
evaluation when needed, keeps the trainer's generation state (fitness, real / surrogate,
champion) and timings, and logs ``sc/*``. It duck-types the trainer, so this layer imports
nothing from :mod:`torchrl_sc.trainers`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from tensordict import TensorDictBase
from torchrl.trainers import TrainerHookBase

from torchrl_sc.control.base import SurrogateControl, population_td
from torchrl_sc.control.generation import GenerationControl
from torchrl_sc.control.individual import IndividualControl
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.registry import attached, population_evaluation

__all__ = ["ControlHook"]


class ControlHook(TrainerHookBase):
    """Attach a surrogate control to a trainer (``control.register(trainer)`` builds one).

    The trainer needs what the control uses, and :meth:`register` raises when it is missing
    instead of training the plain hybrid: a population evaluation that a control can
    steer (a :class:`~torchrl_sc.trainers.state.PopulationEvaluation`: the library
    trainers' collector has one; on a plain TorchRL trainer, an
    :class:`~torchrl_sc.trainers.hooks.EvolutionHook` with ``evaluator=``), a replay buffer
    (``trainer.replay_buffer``), the agent's critic (``trainer.agent``) unless the control
    was given its ``critic_fitness``, and, for GC's elite protection, an evolution hook
    registered before it.

    Args:
        control: the control.
    """

    def __init__(self, control: SurrogateControl) -> None:
        if not isinstance(control, (GenerationControl, IndividualControl)):
            raise TypeError(f"control: must be a GenerationControl or an IndividualControl, got {type(control).__name__}")
        self.control = control
        self.evaluation: Any = None

    # ------------------------------------------------------------------ attachment
    def register(self, trainer: Any, name: str | None = None) -> None:
        control = self.control
        evaluation = population_evaluation(trainer)
        if evaluation is None:
            raise TypeError(
                f"{type(control).__name__}.register: nothing on this trainer ranks a population: use a library trainer, "
                "or register an EvolutionHook(..., evaluator=PopulationCollector(...)) first"
            )
        if getattr(evaluation, "control", None) is not None:
            raise RuntimeError("this trainer already has a surrogate control attached")
        replay_buffer = getattr(trainer, "replay_buffer", None)
        if control.critic_fitness is None:
            agent = getattr(trainer, "agent", None)
            if agent is None or replay_buffer is None:
                raise TypeError(
                    f"{type(control).__name__}.register: the trainer needs an RL agent (trainer.agent) and a replay "
                    "buffer (trainer.replay_buffer), or give the control its critic_fitness="
                )
            critics = getattr(agent, "critics", None) or agent.critic
            control.critic_fitness = CriticFitness(critics, replay_buffer, k=control.k)
        elif control.critic_fitness.replay_buffer is None:
            if replay_buffer is None:
                raise TypeError(f"{type(control).__name__}.register: critic_fitness has no replay buffer and neither has the trainer")
            control.critic_fitness.replay_buffer = replay_buffer
        if control.template is None:
            control.set_actor(evaluation.population)
        if isinstance(control, IndividualControl):
            control.num_candidates(len(evaluation.population))  # fail now on a bad alpha * n
            if control.candidates == "distribution" and control.sampler is None:
                algorithm = getattr(attached(trainer, "evolution"), "algorithm", None)
                if not callable(getattr(algorithm, "sample", None)):
                    raise TypeError("candidates='distribution' needs a trainer whose evolution samples a distribution (CEM)")
                control.sampler = algorithm.sample
            if control.rl_actor is None and getattr(trainer, "agent", None) is not None:
                control.rl_actor = trainer.agent.actor
        if isinstance(control, GenerationControl):
            if attached(trainer, "evolution") is None:
                raise RuntimeError("GenerationControl.register: register the evolution hook first (elite protection runs after it)")
            trainer.register_op("batch_process", self.after_evolution)
        evaluation.control = self
        self.evaluation = evaluation
        if hasattr(trainer, "control"):  # HybridTrainer declares it
            trainer.control = control
        trainer.register_module(name or ("generation_control" if isinstance(control, GenerationControl) else "individual_control"), self)

    # ------------------------------------------------------------------ one generation
    def evaluate_population(self, evaluation: Any) -> TensorDictBase | None:
        """Rank this generation's population through the control; returns the real
        evaluation's transitions (``None`` for a surrogate generation)."""
        control, st = self.control, evaluation.state
        spent = (control.eval_time, control.accuracy_time)
        if isinstance(control, GenerationControl):
            td = self._generation(evaluation)
        else:
            td = self._individual(evaluation)
        st.timings["surrogate"] += control.eval_time - spent[0]
        st.timings["accuracy"] += control.accuracy_time - spent[1]
        st.metrics.update(control.metrics(not st.real))
        return td

    def _real(self, evaluation: Any) -> TensorDictBase | None:
        td = evaluation.real_evaluation()
        self.control.real_eval_frames.append(evaluation.state.pop_frames)
        return td

    def _generation(self, evaluation: Any) -> TensorDictBase | None:
        control, st = self.control, evaluation.state
        out = control(population_td(evaluation.population))
        if not bool(out.get(control.tensor_keys.real).all()):
            st.fitness = st.surrogate_fitness = out.get(control.tensor_keys.fitness)
            st.real = False
            st.pop_frames = 0
            if control.real_eval_frames:
                control.frames_saved += float(np.mean(control.real_eval_frames))
            return None
        td = self._real(evaluation)
        if control.track_accuracy and control.warm():
            st.surrogate_fitness = control.surrogate(evaluation.population, accuracy=True)
            st.metrics["sc/spearman"] = control.track(st.surrogate_fitness, st.fitness)
        return td

    def _individual(self, evaluation: Any) -> TensorDictBase | None:
        control, st = self.control, evaluation.state
        control.real_generations += 1
        # "best": the champion of the latest real evaluation, as in the authors' SERL-I.py
        base = st.champion if control.candidates != "rl" else control.rl_actor
        if not (control.warm() and st.champion is not None and base is not None):
            return self._real(evaluation)
        pop = evaluation.population
        elite = st.champion if control.elite_protection else None
        pre = control.preselect(pop, control.make_candidates(pop, base), elite, score_elite=control.track_accuracy)
        pop.assign(pre.population)  # parameters and, for PDERL, genetic memories
        st.metrics["sc/kept_candidates"] = control.last_kept_candidates
        # the RL actor's copy survives preselection only if its slot was kept
        if st.rl_slot is not None:
            hits = (pre.index == st.rl_slot).nonzero().flatten()
            st.rl_slot = int(hits[0]) if len(hits) else None
        td = self._real(evaluation)
        st.surrogate_fitness = pre.fitness
        if control.track_accuracy:
            st.metrics["sc/spearman"] = control.track(pre.fitness, st.fitness)
        return td

    def after_evolution(self, batch: TensorDictBase | None = None) -> None:
        """``batch_process`` (after the evolution step): GC's elite protection."""
        st = self.evaluation.state
        slot = self.control.protect_elite(self.evaluation.population, st)
        if slot is not None:
            st.protected_slot = slot

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return self.control.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.control.load_state_dict(state_dict)
