"""Generation-based control (Wang et al., 2022, Alg. 2)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.control.base import SurrogateControl, population_td
from torchrl_sc.evolution.ga import replacement_slot
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.population import Population
from torchrl_sc.registry import attached

__all__ = ["GenerationControl"]


class GenerationControl(SurrogateControl):
    """Generation-based control (Alg. 2): with probability ``x`` a warm generation is
    ranked by the surrogate instead of the environment.

    As a TensorDict module it decides one generation: on a surrogate generation it writes
    the population's surrogate ``"fitness"`` (Eq. 5) and ``"real" = False``; on a real one
    it writes ``"real" = True`` and leaves ``"fitness"`` (NaN where absent) to the real
    evaluation that follows. Attached to a trainer (:meth:`register`), the real evaluation
    runs when it says so; with ``track_accuracy`` (the default) the population of a warm
    real generation is also scored by the surrogate, so that its accuracy
    (``sc/spearman``, Eq. 6) is tracked over training, as in Fig. 3: tracking alone adds
    ``(1 - x) / x`` times the control's own surrogate work (0.67x at ``x = 0.6``; SC plus
    tracking is ``1 / x``), timed apart. After an evolution step
    driven by surrogate fitness, the recorded elite (best actor of the latest real
    evaluation) replaces the worst individual that is not a new elite (elite protection,
    :meth:`protect_elite`). The RL actor is synchronised only after real evaluations.

    A surrogate generation whose surrogate fitness holds a NaN or ``inf`` (a diverged
    critic) is ranked for real instead, counted in ``sc/fallback``; Spearman accuracy is
    logged only from finite values.

    Args:
        x: probability of a surrogate generation, in ``[0, 1)`` (Section 5.2: 0.6).
        critic_fitness: see :class:`~torchrl_sc.control.base.SurrogateControl`.

    Keyword Args:
        see :class:`~torchrl_sc.control.base.SurrogateControl`.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_sc import CriticFitness, make_actor, make_critic, population_td
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        >>> _ = rb.extend(TensorDict(observation=torch.randn(64, 4), batch_size=[64]))
        >>> pop = Population.from_factory(lambda: make_actor(4, 2), 5)
        >>> gc = GenerationControl(0.99, CriticFitness(make_critic(4, 2), rb, k=64), actor=pop,
        ...                        min_real_buffer=0, seed=0)
        >>> td = gc(population_td(pop))
        >>> td["real"].any().item(), td["fitness"].shape
        (False, torch.Size([5]))

        Attached to a trainer, it turns ERL into SERL-G:

        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=1_500, pop_size=3, trials=1,
        ...                            progress_bar=False)
        >>> _ = GenerationControl(x=0.6).register(trainer)
        >>> trainer.train()
    """

    def __init__(self, x: float = TABLE2.gc_x, critic_fitness: CriticFitness | None = None, **kwargs: Any) -> None:
        checks.check("sc.x", x)
        super().__init__(critic_fitness, **kwargs)
        self.x = float(x)

    def use_surrogate(self) -> bool:
        """Draw this generation's decision (``G_rand > x`` means real, Alg. 2 line 1). The
        draw is made every generation, warm or not, so the decision sequence does not
        depend on when warm-up ends."""
        draw = float(self.rng.random())
        return self.warm() and draw < self.x

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Decide one generation for the population TensorDict ``[n]`` (see the class)."""
        keys = self.tensor_keys
        n = tensordict.batch_size[0]
        if self.use_surrogate():
            fitness = self.surrogate(self.population(tensordict))
            if not self.fell_back(fitness):  # a NaN / inf surrogate: rank this one for real
                tensordict.set(keys.fitness, fitness)
                tensordict.set(keys.real, torch.zeros(n, dtype=torch.bool))
                self.surrogate_generations += 1
                return tensordict
            tensordict.set(keys.fitness, torch.full((n,), float("nan")))
        if keys.fitness not in tensordict.keys(True):
            tensordict.set(keys.fitness, torch.full((n,), float("nan")))
        tensordict.set(keys.real, torch.ones(n, dtype=torch.bool))
        self.real_generations += 1
        return tensordict

    def attach(self, trainer: Any, hook: Any) -> None:
        """Elite protection runs at ``batch_process`` after the evolution step, so the
        evolution hook must be registered first."""
        if attached(trainer, "evolution") is None:
            raise RuntimeError(
                "GenerationControl.register: register the evolution hook first (elite protection runs after it)"
            )
        evaluation = hook.evaluation

        def after_evolution(batch: TensorDictBase | None = None) -> None:
            slot = self.protect_elite(evaluation.population, evaluation.state)
            if slot is not None:
                evaluation.state.protected_slot = slot

        trainer.register_op("batch_process", after_evolution)

    def rank_generation(self, evaluation: Any) -> TensorDictBase | None:
        """Alg. 2 for one generation: the surrogate's ranking (no episodes) or a real
        evaluation, scored by the surrogate too with ``track_accuracy``."""
        st = evaluation.state
        fallbacks = self.fallbacks
        out = self(population_td(evaluation.population))
        if not bool(out.get(self.tensor_keys.real).all()):
            st.fitness = st.surrogate_fitness = out.get(self.tensor_keys.fitness)
            st.real = False
            st.pop_frames = 0
            if self.real_eval_frames:
                self.frames_saved += float(np.mean(self.real_eval_frames))
            return None
        td = self._real(evaluation)
        if self.track_accuracy and self.warm() and self.fallbacks == fallbacks:  # not after a fallback
            surrogate = self.surrogate(evaluation.population, accuracy=True)
            if bool(torch.isfinite(surrogate).all()):
                st.surrogate_fitness = surrogate
            self.track_into(st.metrics, surrogate, st.fitness)
        return td

    def protect_elite(self, population: Population, state: Any) -> int | None:
        """Elite protection after a surrogate-driven evolution step: put ``state.champion``
        back in place of the worst individual (by ``state.fitness``) that holds neither a
        new elite of ``state.ga`` nor ``state.protected_slot``. Returns the slot (``None``
        when nothing was done: a real generation, protection off, or no champion yet)."""
        if state.real or not self.elite_protection or state.champion is None:
            return None
        protected = [state.protected_slot] if state.protected_slot is not None else []
        slot = replacement_slot(state.fitness, state.ga, protected)
        population.replace(slot, state.champion)
        return slot
