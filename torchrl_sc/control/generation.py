"""Generation-based control (Wang et al., 2022, Alg. 2)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.control.base import SurrogateControl
from torchrl_sc.fitness.critic import CriticFitness

__all__ = ["GenerationControl"]


class GenerationControl(SurrogateControl):
    """Generation-based control (Alg. 2): with probability ``x`` a warm generation is
    ranked by the surrogate instead of the environment.

    As a TensorDict module it decides one generation: on a surrogate generation it writes
    the population's surrogate ``"fitness"`` (Eq. 5) and ``"real" = False``; on a real one
    it writes ``"real" = True`` and leaves ``"fitness"`` (NaN where absent) to the real
    evaluation that follows. In a trainer (:meth:`register`), the real evaluation runs
    when it says so; with ``track_accuracy`` (the default) the population of a warm real
    generation is also scored by the surrogate, so that its accuracy (``sc/spearman``,
    Eq. 6) is tracked over training, as in Fig. 3: tracking alone adds ``(1 - x) / x``
    times the control's own surrogate work (0.67x at ``x = 0.6``; SC plus tracking is
    ``1 / x``), timed apart. After an evolution step driven by surrogate fitness, the
    recorded elite (best actor of the latest real evaluation) replaces the worst
    individual that is not a new elite (elite protection: the evolution hook passes it as
    the step's ``protect=``, :func:`~torchrl_sc.evolution.ga.protect_elite`). The RL actor
    is synchronised only after real evaluations.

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
        >>> from torchrl_sc import CriticFitness, Population, make_actor, make_critic, population_td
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
        ...                            updates_per_frame=0.25, progress_bar=False)
        >>> _ = GenerationControl(x=0.6).register(trainer)
        >>> trainer.train()
        >>> trainer.control is trainer.ranking.control  # the ranking module runs it
        True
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
        """Decide one generation for the population TensorDict ``[n]`` (see the class).

        A surrogate generation writes ``"fitness"`` = ``"surrogate_fitness"`` (Eq. 5) and
        ``"real" = False``. A real one writes ``"real" = True`` (``"fitness"`` NaN where
        absent, for the real evaluation that follows) and, warm and with
        ``track_accuracy``, the population's ``"surrogate_fitness"`` (timed as accuracy
        tracking; written only when finite), which the ranking compares with the real
        fitness (``sc/spearman``, Eq. 6).
        """
        keys = self.tensor_keys
        n = tensordict.batch_size[0]
        fell_back = False
        if self.use_surrogate():
            fitness = self.surrogate(self.population(tensordict))
            if not self.fell_back(fitness):  # a NaN / inf surrogate: rank this one for real
                tensordict.set(keys.fitness, fitness)
                tensordict.set("surrogate_fitness", fitness)
                tensordict.set(keys.real, torch.zeros(n, dtype=torch.bool))
                self.surrogate_generations += 1
                return tensordict
            fell_back = True
            tensordict.set(keys.fitness, torch.full((n,), float("nan")))
        if keys.fitness not in tensordict.keys(True):
            tensordict.set(keys.fitness, torch.full((n,), float("nan")))
        tensordict.set(keys.real, torch.ones(n, dtype=torch.bool))
        self.real_generations += 1
        if self.track_accuracy and self.warm() and not fell_back:
            surrogate = self.surrogate(self.population(tensordict), accuracy=True)
            if bool(torch.isfinite(surrogate).all()):
                tensordict.set("surrogate_fitness", surrogate)
        return tensordict
