"""The SC controls and the real fitness as TensorDict modules, composed in a
TensorDictSequential: one generation's ranking (Alg. 2) and preselection (Alg. 3)."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sc import (
    CriticFitness,
    EpisodeFitness,
    GenerationControl,
    IndividualControl,
    Population,
    PopulationCollector,
    make_actor,
    make_critic,
    population_td,
)


def _warm_buffer(states=2_000):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10_000))
    rb.extend(TensorDict(observation=torch.randn(states, 11), batch_size=[states]))
    return rb


def test_gc_then_episodes_ranks_a_generation_either_way():
    pop = Population.from_factory(lambda: make_actor(11, 3), 4)
    gc = GenerationControl(
        0.5, CriticFitness(make_critic(11, 3), _warm_buffer(), k=500), actor=pop, min_real_buffer=100, seed=0
    )
    episodes = EpisodeFitness(PopulationCollector("Hopper-v5", seed=3), pop)
    rank = TensorDictSequential(gc, episodes)
    seen = set()
    for _ in range(8):
        td = rank(population_td(pop))
        real = bool(td["real"].all())
        assert td["real"].all() or not td["real"].any()  # GC decides for the whole generation
        if real:  # the real fitness: mean episode returns of the population's episodes
            assert episodes.last_result is not None and episodes.last_result.frames > 0
            assert torch.equal(td["fitness"], episodes.last_result.fitness)  # exact: float64 returns
        else:  # surrogate: no episode ran, the fitness is Eq. 5
            assert episodes.last_result is None
            torch.testing.assert_close(td["fitness"], gc.critic_fitness.evaluate(pop))
        seen.add(real)
    assert seen == {True, False}
    assert gc.surrogate_generations + gc.real_generations == 8


def test_ic_then_episodes_is_one_preselected_real_generation():
    pop = Population.from_factory(lambda: make_actor(11, 3), 4)
    ic = IndividualControl(
        1.0,
        0.05,
        CriticFitness(make_critic(11, 3), _warm_buffer(), k=500),
        actor=pop,
        rl_actor=make_actor(11, 3),
        min_real_buffer=100,
        seed=0,
    )
    episodes = EpisodeFitness(PopulationCollector("Hopper-v5", seed=3), pop, trials=2)
    td = population_td(pop, fitness=torch.arange(4.0), real=torch.ones(4, dtype=torch.bool))
    out = TensorDictSequential(ic, episodes)(td)
    assert out.batch_size == (4,) and out["real"].all() and torch.isfinite(out["fitness"]).all()
    assert torch.equal(out["fitness"], episodes.last_result.fitness)  # exact: float64 returns
    # the last member is the recorded elite: the best real individual of the input
    torch.testing.assert_close(Population(make_actor(11, 3), out["params"]).flat()[-1], pop.flat()[3])
    assert int(out["candidate"].sum()) == ic.last_kept_candidates


def test_keys_are_renamable_like_torchrl_objectives():
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    gc = GenerationControl(0.5, actor=pop).set_keys(params="theta", fitness="score")
    episodes = EpisodeFitness(PopulationCollector("Hopper-v5"), pop).set_keys(params="theta", fitness="score")
    assert gc.in_keys == ["theta"] and gc.out_keys == ["score", "real"]
    td = TensorDictSequential(gc, episodes)(TensorDict(theta=pop.params, batch_size=[3]))
    assert "score" in td.keys() and "fitness" not in td.keys()
    with pytest.raises(ValueError, match="not an accepted key"):
        gc.set_keys(bogus="x")


def test_genetic_memories_travel_with_the_individuals_through_preselection():
    # PDERL: each individual's memory is part of the population TensorDict ("memory"), so IC's
    # preselected population carries the memories of the individuals it kept
    from torchrl_sc.memory import GeneticMemory

    pop = Population.from_factory(lambda: make_actor(11, 3), 4)
    pop.memory = GeneticMemory(4, 8, 11)
    for i in range(4):  # individual i remembers the state filled with i
        pop.memory.push(torch.full((3,), i), torch.full((3, 11), float(i)))
    rl_actor = make_actor(11, 3)
    rl_memory = GeneticMemory(1, 8, 11)
    rl_memory.push(torch.zeros(2, dtype=torch.long), torch.full((2, 11), 9.0))
    pop.memory.register_source(rl_actor, rl_memory)
    ic = IndividualControl(
        1.0,
        0.05,
        CriticFitness(make_critic(11, 3), _warm_buffer(), k=500),
        actor=pop,
        rl_actor=rl_actor,
        min_real_buffer=100,
        seed=0,
    )
    td = population_td(pop, fitness=torch.arange(4.0), real=torch.ones(4, dtype=torch.bool))
    assert td["memory", "count"].tolist() == [3, 3, 3, 3]
    out = ic(td)
    for slot, source in enumerate(out["pool_index"].tolist()):
        want_state, want_count = (9.0, 2) if source >= 4 else (float(source if source >= 0 else 3), 3)
        assert int(out["memory", "count"][slot]) == want_count  # a candidate brings the RL actor's memory
        assert bool((out["memory", "states"][slot, -want_count:] == want_state).all())  # the newest rows
    assert ic.population(out).memory is not None
