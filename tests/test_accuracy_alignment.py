"""Spearman accuracy (Eq. 6) pairs each individual's surrogate fitness with its own real
fitness: with a surrogate and a "real" fitness that are the same function of the
parameters, every tracked generation must give exactly 1.0, whatever preselection,
evolution, elite protection or the RL sync did to the slots in between."""

import dataclasses

import pytest

from torchrl_sc import make_erl_trainer

TINY = dict(
    env="Hopper-v5",
    pop_size=5,
    trials=1,
    batch_size=32,
    learning_starts=0,
    updates_per_frame=0.1,  # the pairing, not the learning: few updates
    test_episodes=1,
    progress_bar=False,
)


def _score(population):
    flat = population.flat()
    return flat.sum(-1) + 0.5 * flat[:, 0]  # distinct for distinct individuals


@pytest.mark.parametrize("control", ["generation", "individual"])
def test_tracked_spearman_pairs_each_individual_with_itself(control):
    trainer = make_erl_trainer(control=control, frames=1800, seed=3, **TINY)
    trainer.control.min_real_buffer = 150
    fitness_module = trainer.control.critic_fitness
    fitness_module.evaluate = lambda population, states=None: _score(population)
    evaluator = trainer.ranking.collector
    real_evaluate = evaluator.evaluate

    def evaluate(population, trials, *args, **kwargs):
        res = real_evaluate(population, trials, *args, **kwargs)
        return dataclasses.replace(res, fitness=_score(population).to(res.fitness.dtype))

    evaluator.evaluate = evaluate
    tracked = []
    trainer.register_op("post_steps_log", lambda *a, **k: tracked.append(trainer.ranking.metrics.get("sc/spearman")))
    trainer.train()
    values = [v for v in tracked if v is not None]
    assert len(values) >= 2, tracked
    assert all(v == pytest.approx(1.0) for v in values), values
