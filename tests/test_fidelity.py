"""Fidelity to the paper and the reference code (issue 13): logs that keep real and
surrogate fitness apart, unbiased test scores, and operators that follow the authors."""

import csv
import math

import pytest
import torch

from torchrl_sc import (
    CriticFitness,
    ERLGeneticAlgorithm,
    IndividualControl,
    Population,
    make_actor,
    make_critic,
    make_erl_trainer,
    make_pderl_trainer,
    population_td,
)
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.options import PDERLConfig, SCConfig
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.evolution.distillation import distillation_crossover
from torchrl_sc.evolution.ga import GAResult, rl_sync_slot
from torchrl_sc.population import GeneticMemory
from torchrl_sc.trainers.reporting import run_timings

TINY = dict(
    env="Hopper-v5",
    pop_size=4,
    trials=1,
    batch_size=32,
    learning_starts=0,
    updates_per_frame=0.25,  # what these tests check needs updates, not many of them
    test_episodes=1,
)


def _serl_g(tmp_path, **kw):
    trainer = make_erl_trainer(
        control="generation", frames=2500, seed=1, run_dir=tmp_path, progress_bar=True, **TINY, **kw
    )
    trainer.control.x = 0.7
    trainer.control.min_real_buffer = 200
    trainer.train()
    return trainer


@pytest.fixture(scope="module")
def serl_g_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serl_g")
    trainer = _serl_g(tmp)
    with open(tmp / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    return trainer, rows


def test_surrogate_generations_log_q_values_apart_from_real_fitness(serl_g_run):
    trainer, rows = serl_g_run
    real = [r for r in rows if r["real"] == "1"]
    surrogate = [r for r in rows if r["real"] == "0"]
    assert surrogate and real, "the run needs both kinds of generation"
    assert len(surrogate) == trainer.control.surrogate_generations
    # progress.csv: real returns only in real generations, surrogate values in their column
    assert all(r["best_fitness"] == "" and r["best_q"] != "" for r in surrogate)
    assert all(r["best_fitness"] != "" for r in real)
    # the scalars the logger received: pop/* once per real generation, sc/best_q apart
    log = trainer._log_dict
    assert len(log["pop/best_fitness"]) == len(real) == len(log["pop/mean_fitness"])
    assert [float(r["best_fitness"]) for r in real] == pytest.approx(log["pop/best_fitness"])
    assert len(log["sc/best_q"]) >= len(surrogate)
    assert log["train/real"] == [int(r["real"]) for r in rows]
    # the progress bar shows the latest real best and the surrogate share
    assert trainer._pbar_str["best"] == pytest.approx(float(real[-1]["best_fitness"]))
    assert trainer._pbar_str["sur"] == pytest.approx(trainer.control.surrogate_generations / len(rows))


def test_a_champion_is_tested_once_and_the_final_score_is_a_mean(serl_g_run):
    trainer, rows = serl_g_run
    tested = [r for r in rows if r["champion_return"] != ""]
    # one champion per real generation (the last generation is always due, but a
    # surrogate-ranked last generation re-tests nobody)
    assert [r["generation"] for r in tested] == [r["generation"] for r in rows if r["real"] == "1"]
    tests = trainer.test_hook.champion_tests
    assert len(tests) == len(tested)
    assert trainer.test_hook.final_score == pytest.approx(sum(tests[-10:]) / len(tests[-10:]))
    assert float(tested[-1]["final_score"]) == pytest.approx(trainer.test_hook.final_score)
    # the RL actor changes every generation: it is tested every generation
    assert all(r["rl_return"] != "" for r in rows)


def test_accuracy_tracking_is_timed_apart_and_can_be_switched_off(serl_g_run):
    trainer, _ = serl_g_run
    control = trainer.control
    # the control's own surrogate work: one call per surrogate generation
    assert control.surrogate_calls == control.surrogate_generations
    assert control.accuracy_time > 0 and run_timings(trainer)["accuracy"] == pytest.approx(control.accuracy_time)
    assert run_timings(trainer)["surrogate"] == pytest.approx(control.eval_time)
    assert not math.isnan(control.last_spearman)
    trainer_off = make_erl_trainer(
        control="generation", frames=2500, seed=1, progress_bar=False, **TINY, sc=SCConfig(track_accuracy=False)
    )
    trainer_off.control.x, trainer_off.control.min_real_buffer = 0.7, 200
    trainer_off.train()
    assert trainer_off.control.accuracy_time == 0.0 and run_timings(trainer_off).get("accuracy", 0.0) == 0.0
    assert math.isnan(trainer_off.control.last_spearman)
    assert "sc/spearman" not in trainer_off._log_dict
    # same seed, same decisions: switching the tracking off changes nothing else
    assert trainer_off.control.surrogate_generations == control.surrogate_generations


def _sync_slot(fitness, ga):
    return rl_sync_slot(torch.as_tensor(fitness, dtype=torch.float32), ga)


def test_rl_sync_falls_back_to_a_refilled_unselected_slot():
    # slot 0 was the worst before the GA, and now holds a new elite; slot 1 (second worst)
    # is a tournament survivor: the authors fall back to the last refilled slot, not to it
    ga = GAResult(elite_sources=[5, 4], elites=[0, 3], selected=[1, 4, 5], discarded=[0, 2, 3], refilled=[2])
    assert _sync_slot([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], ga) == 2
    # the worst slot is free: it is taken
    ga = GAResult(elite_sources=[5], elites=[3], selected=[1, 4, 5], discarded=[0, 2, 3], refilled=[0, 2])
    assert _sync_slot([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], ga) == 0
    # nothing was refilled: the last new elite (as the authors' scripts)
    ga = GAResult(elite_sources=[1], elites=[0], selected=[1], discarded=[0], refilled=[])
    assert _sync_slot([0.0, 1.0], ga) == 0


def test_rl_sync_slot_after_real_ga_steps_is_never_a_selected_survivor():
    fallbacks = 0
    for seed in range(60):
        gen = torch.Generator().manual_seed(seed)
        pop = Population.from_factory(lambda: make_actor(3, 1), 10)
        fitness = torch.randn(10, generator=gen)
        res = ERLGeneticAlgorithm(0.3, generator=gen).step(pop, fitness)
        slot = _sync_slot(fitness, res)
        worst = int(torch.argmin(fitness))
        assert set(res.refilled) <= set(res.discarded)
        if worst not in res.elites:
            assert slot == worst
        elif res.refilled:
            fallbacks += 1
            assert slot == res.refilled[-1] and slot not in res.elites and slot not in res.selected
        else:  # every unselected slot took an elite: the authors overwrite the last new elite
            assert slot == res.elites[-1]
    assert fallbacks > 0, "no seed exercised the fallback"


def test_pderl_syncs_from_the_first_generation_erl_after_learning_starts():
    common = dict(
        env="Hopper-v5", pop_size=4, trials=1, frames=200, learning_starts=10**6, test_episodes=1, progress_bar=False
    )
    pderl = make_pderl_trainer(**common, pderl=PDERLConfig(memory=64))
    erl = make_erl_trainer(**common)
    for trainer in (pderl, erl):
        trainer.train()
        assert trainer.updates_done == 0
    assert pderl.rl_sync.num_syncs == pderl.generation >= 1
    assert erl.rl_sync.num_syncs == 0


def _ic(**kw):
    return IndividualControl(critic_fitness=CriticFitness(make_critic(4, 2), k=32), seed=0, **kw)


def test_ic_candidates_perturb_weights_and_biases_only_by_default():
    pop = Population.from_factory(lambda: make_actor(4, 2, layer_norm=True), 10)
    base = make_actor(4, 2, layer_norm=True)
    with torch.no_grad():
        for m in base.modules():
            if isinstance(m, torch.nn.LayerNorm):
                m.weight.uniform_(0.5, 1.5)
    ref = Population.from_modules(base)
    linear = pop.parameter_keys(torch.nn.Linear)
    norm = pop.parameter_keys(torch.nn.LayerNorm)
    assert linear and norm
    for perturb, changed in (("linear", set(linear)), ("all", set(linear) | set(norm))):
        cands = _ic(sigma=0.1, perturb=perturb).make_candidates(pop, base)
        for key in pop.parameter_keys():
            same = torch.equal(cands.params.get(key), ref.params.get(key).expand_as(cands.params.get(key)))
            assert same != (key in changed), (perturb, key)


@pytest.mark.parametrize("alpha, expected", [(1.0, 10), (0.35, 3), (0.19, 1)])
def test_ic_makes_int_alpha_n_candidates(alpha, expected):
    pop = Population.from_factory(lambda: make_actor(4, 2), 10)
    assert len(_ic(alpha=alpha).make_candidates(pop, make_actor(4, 2))) == expected


def test_ic_with_too_few_candidates_or_no_actor_to_perturb_fails_clearly():
    pop = Population.from_factory(lambda: make_actor(4, 2), 10)
    with pytest.raises(
        ValueError, match=r"sc.alpha: must be a number with int\(alpha \* pop_size\) >= 1 \(pop_size=10\)"
    ):
        _ic(alpha=0.05).make_candidates(pop, make_actor(4, 2))
    with pytest.raises(ConfigError, match=r"sc\.alpha"):
        TrainConfig(algo="serl-i", sc=SCConfig(alpha=0.05)).validate()
    ic = _ic(actor=pop)  # candidates="rl" but no RL actor: it used to perturb member 0 silently
    with pytest.raises(ValueError, match=r"rl_actor= .* or center="):
        ic(population_td(pop))
    ic.critic_fitness.evaluation_memory = lambda replay_buffer=None: torch.randn(32, 4)
    # warm (no replay buffer) and an elite in the input (the last real fitness): it preselects
    out = ic(population_td(pop, fitness=torch.arange(10.0)), center=make_actor(4, 2))
    assert out.batch_size == (10,) and ic.last_preselection.kept.shape == (20,)


def test_pderl_child_memory_is_the_parents_halves_shuffled():
    torch.manual_seed(0)
    pop = Population.from_factory(lambda: make_actor(2, 1), 2)
    pop.memory = GeneticMemory(2, 8, 2)
    pop.memory.push(torch.zeros(8, dtype=torch.long), torch.arange(16.0).reshape(8, 2))  # parent 0: 0..7
    pop.memory.push(torch.ones(8, dtype=torch.long), 100 + torch.arange(16.0).reshape(8, 2))  # parent 1: 100..107
    children, _ = distillation_crossover(
        pop, [0], [1], make_critic(2, 1), epochs=1, batch_size=4, generator=torch.Generator().manual_seed(3)
    )
    child = children.memory.valid(0)
    parent_halves = torch.cat(
        [pop.memory.latest(torch.tensor([0]), 4).valid(0), pop.memory.latest(torch.tensor([1]), 4).valid(0)]
    )
    # the same states as [fitter half, weaker half], not in that order
    assert sorted(map(tuple, child.tolist())) == sorted(map(tuple, parent_halves.tolist()))
    assert not torch.equal(child, parent_halves)
    # the child's newest half (what its own children inherit) mixes both parents
    newest = child[4:, 0]
    assert (newest < 100).any() and (newest >= 100).any()
