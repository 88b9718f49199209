import math

import pytest
import scipy.stats
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sc import (
    CriticFitness,
    GenerationControl,
    IndividualControl,
    Population,
    make_actor,
    make_critic,
    make_erl_trainer,
    population_td,
    spearman,
)
from torchrl_sc.fitness.critic import latest_indices


def _buffer(capacity, writes, obs_dim=1, chunk=7):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=4)
    value = 0
    while value < writes:
        m = min(chunk, writes - value)
        obs = torch.arange(value, value + m, dtype=torch.float32)[:, None].expand(m, obs_dim).clone()
        rb.extend(TensorDict(observation=obs, batch_size=[m]))
        value += m
    return rb


@pytest.mark.parametrize("writes", [5, 30, 50, 51, 64, 123, 150])
def test_evaluation_memory_holds_the_k_newest_states(writes):
    rb = _buffer(capacity=50, writes=writes)
    cf = CriticFitness(make_critic(1, 1), rb, k=20)
    mem = cf.evaluation_memory().flatten()
    m = min(20, writes)
    expected = torch.arange(writes - m, writes, dtype=torch.float32)
    assert torch.equal(mem, expected), (writes, mem)


def test_latest_indices_is_a_view_when_contiguous():
    index, m = latest_indices(write_count=40, size=40, capacity=50, k=20)
    assert index == slice(20, 40) and m == 20
    rb = _buffer(capacity=50, writes=40)
    mem = CriticFitness(make_critic(1, 1), rb, k=20).evaluation_memory()
    assert mem.untyped_storage().data_ptr() == rb.storage._storage["observation"].untyped_storage().data_ptr()


@pytest.mark.parametrize("twins, reduce", [(1, "min"), (2, "min"), (2, "mean")])
def test_critic_fitness_equals_a_per_actor_loop(twins, reduce):
    pop = Population.from_factory(lambda: make_actor(6, 2), 5)
    critics = [make_critic(6, 2) for _ in range(twins)]
    states = torch.randn(300, 6)
    cf = CriticFitness(critics if twins > 1 else critics[0], k=300, chunk_size=64, twin_reduce=reduce)
    fitness = cf.evaluate(pop, states=states)
    for i in range(5):
        actor = pop.individual(i)
        with torch.no_grad():
            td = actor(TensorDict(observation=states, batch_size=[300]))
            qs = torch.stack([c(td.clone())["state_action_value"] for c in critics])
        q = qs.amin(0) if reduce == "min" else qs.mean(0)
        assert abs(float(fitness[i]) - float(q.mean())) < 1e-5


def test_set_keys_renames_the_observation_key():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(TensorDict(pixels=torch.randn(4, 3), batch_size=[4]))
    cf = CriticFitness(make_critic(3, 1), rb, k=4).set_keys(observation="pixels")
    assert cf.evaluation_memory().shape == (4, 3)
    with pytest.raises(ValueError, match="not an accepted key"):
        cf.set_keys(foo="bar")


def test_spearman_matches_scipy_with_ties():
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        x = torch.randint(0, 5, (12,), generator=gen).float()
        y = torch.randn(12, generator=gen).round()
        ref = scipy.stats.spearmanr(x.numpy(), y.numpy()).statistic
        ours = spearman(x, y)
        assert (math.isnan(ref) and math.isnan(ours)) or abs(ours - ref) < 1e-12
    assert math.isnan(spearman(torch.ones(4), torch.arange(4.0)))


class _WarmGC(GenerationControl):
    def warm(self):
        return True


def test_gc_surrogate_rate_is_x():
    never = _WarmGC(x=0.0, seed=0)
    assert not any(never.use_surrogate() for _ in range(500))
    gc = _WarmGC(x=0.6, seed=1)
    draws = 4000
    rate = sum(gc.use_surrogate() for _ in range(draws)) / draws
    band = 4 * math.sqrt(0.6 * 0.4 / draws)
    assert abs(rate - 0.6) < band, rate
    with pytest.raises(ValueError, match=r"^sc\.x: must be a number in \[0, 1\), got 1\.0$"):
        GenerationControl(x=1.0)


def _analytic_critic(a_star):
    # Q(s, a) = -||a - a*||^2: the surrogate ranks actors by how close they act to a*
    def q(obs, act):
        return -((act - a_star) ** 2).sum(-1, keepdim=True)

    return TensorDictModule(q, in_keys=["observation", "action"], out_keys=["state_action_value"])


def test_ic_keeps_the_surrogates_top_n_minus_1_plus_the_elite():
    torch.manual_seed(0)
    n, obs_dim, act_dim = 6, 4, 2
    a_star = torch.tensor([0.3, -0.2])
    states = torch.randn(64, obs_dim)
    pop = Population.from_factory(lambda: make_actor(obs_dim, act_dim), n)
    rl_actor = make_actor(obs_dim, act_dim)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64))
    rb.extend(TensorDict(observation=states, batch_size=[64]))  # 64 > min_real_buffer: the surrogate is warm
    cf = CriticFitness(_analytic_critic(a_star), rb, k=64, backend="core")  # a hand-made critic: the core path
    cf.evaluation_memory = lambda replay_buffer=None: states  # fixed evaluation states
    ic = IndividualControl(
        alpha=1.0, sigma=0.5, critic_fitness=cf, rl_actor=rl_actor, actor=pop, min_real_buffer=10, seed=3
    )
    empty = TensorDictReplayBuffer(storage=LazyTensorStorage(64))
    cold = IndividualControl(
        critic_fitness=CriticFitness(_analytic_critic(a_star), empty, k=64), rl_actor=rl_actor, actor=pop
    )
    cold_out = cold(population_td(pop, fitness=torch.zeros(n), real=torch.ones(n, dtype=torch.bool)))
    # a cold surrogate (an empty buffer) preselects nothing: the population goes to a real evaluation as it is
    assert cold.last_preselection is None and cold_out["real"].all() and "candidate" not in cold_out.keys()
    real_fitness = torch.arange(n, dtype=torch.float32)  # individual n-1 is the elite
    td = population_td(pop, fitness=real_fitness, real=torch.ones(n, dtype=torch.bool))

    gen_state = ic.generator.get_state()
    out = ic(td)  # a TensorDict module: population TensorDict in, preselected one out
    pre = ic.last_preselection
    new = pre.population
    assert len(new) == n and out.batch_size == (n,)
    assert out["real"].all() and out["fitness"].isnan().all()  # to be evaluated for real (Alg. 3)
    assert len(pre.candidates) == n and pre.kept.shape == (2 * n,) and int(pre.kept.sum()) == n - 1
    torch.testing.assert_close(out["params"], new.params)
    # hand computation: rebuild the same candidates and rank the pool analytically
    ic.generator.set_state(gen_state)
    cands = ic.make_candidates(pop, rl_actor)
    pool = pop.cat(cands)
    acts = pool(states)
    f = -((acts - a_star) ** 2).sum(-1).mean(1)
    top = torch.argsort(f, descending=True)[: n - 1]
    torch.testing.assert_close(new.flat()[: n - 1], pool.flat()[top])
    torch.testing.assert_close(new.flat()[n - 1], pop.flat()[n - 1])  # the elite
    torch.testing.assert_close(out["surrogate_fitness"][: n - 1], f[top].float())
    torch.testing.assert_close(pre.pool_fitness, f.float())
    assert torch.equal(pre.kept.nonzero().flatten().sort().values, top.sort().values)
    torch.testing.assert_close(pre.candidates.flat(), cands.flat())
    assert torch.equal(out["pool_index"][: n - 1], top) and out["pool_index"][n - 1] == -1  # the elite
    assert torch.equal(out["candidate"], out["pool_index"] >= n)
    # without protection: the best n of the pool
    ic2 = IndividualControl(
        alpha=1.0,
        sigma=0.5,
        critic_fitness=cf,
        rl_actor=rl_actor,
        actor=pop,
        elite_protection=False,
        min_real_buffer=10,
        seed=3,
    )
    ic2(population_td(pop))
    new2 = ic2.last_preselection.population
    top_n = torch.argsort(f, descending=True)[:n]
    torch.testing.assert_close(new2.flat(), pool.flat()[top_n])


TINY = dict(
    env="Hopper-v5",
    pop_size=4,
    trials=1,
    batch_size=32,
    learning_starts=0,
    updates_per_frame=0.25,  # what these tests check needs updates, not many of them
    test_episodes=1,
    progress_bar=False,
)


def _record(trainer):
    rows = []

    def after_gc(batch):
        record = trainer.ranking.record
        champ = record.champion.flat()[0] if record.champion is not None else None
        present = champ is not None and any(torch.equal(champ, row) for row in trainer.population.flat())
        real = bool(trainer.ranking.td["real"].all())
        rows.append(dict(real=real, elite_present=present, size=len(trainer.population)))

    def after_sync():
        rows[-1]["synced"] = trainer.rl_sync.synced_at == trainer.generation

    trainer.register_op("batch_process", after_gc)  # registered after the control's op
    trainer.register_op("post_steps", after_sync)  # after the RL sync hook
    return rows


def test_serl_g_protects_the_elite_and_syncs_only_after_real_generations():
    trainer = make_erl_trainer(control="generation", frames=2500, seed=1, **TINY)
    trainer.control.x = 0.7
    trainer.control.min_real_buffer = 200
    rows = _record(trainer)
    trainer.train()
    surrogate = [r for r in rows if not r["real"]]
    assert surrogate, "no surrogate generation happened"
    assert all(r["elite_present"] for r in surrogate)
    assert not any(r["synced"] for r in surrogate)
    assert any(r["synced"] for r in rows if r["real"])
    assert all(r["size"] == 4 for r in rows)
    assert trainer.control.surrogate_generations == len(surrogate)
    assert trainer.log_hook.total_pop_frames < trainer.collected_frames
    assert not math.isnan(trainer.control.last_spearman)


def test_serl_i_keeps_n_and_evaluates_every_generation_for_real():
    trainer = make_erl_trainer(control="individual", frames=2000, seed=2, **TINY)
    trainer.control.min_real_buffer = 100
    rows = _record(trainer)
    trainer.train()
    assert all(r["real"] and r["size"] == 4 for r in rows)
    assert trainer.control.real_generations == len(rows)
    assert trainer.control.preselections >= 1
    assert trainer.control.preselections <= trainer.control.real_generations - 1  # first generation is real only
    assert not math.isnan(trainer.control.last_spearman)


def test_control_attaches_once_and_needs_a_population():
    trainer = make_erl_trainer(control="generation", frames=100, **TINY)
    with pytest.raises(RuntimeError, match="already has a surrogate control"):
        IndividualControl().register(trainer)
    from torchrl_sc import make_ddpg_trainer

    with pytest.raises(TypeError, match="population"):
        GenerationControl().register(make_ddpg_trainer(frames=100, **TINY))


def test_critic_fitness_rejects_bad_arguments_and_picks_the_chunk_by_dtype():
    critic = make_critic(4, 2)
    with pytest.raises(ValueError, match=r"^sc\.k: must be an integer >= 1, got 0$"):
        CriticFitness(critic, k=0)
    with pytest.raises(ValueError, match="chunk_size must be None or an integer >= 1"):
        CriticFitness(critic, chunk_size=0)
    with pytest.raises(ValueError, match="twin_reduce must be 'min' or 'mean'"):
        CriticFitness(critic, twin_reduce="max")
    assert CriticFitness(critic).chunk_size == 128
    assert CriticFitness(critic, dtype=torch.bfloat16).chunk_size == 512
    assert CriticFitness(critic, chunk_size=32, dtype=torch.bfloat16).chunk_size == 32


def _stream(control):
    """What a control draws next: its decision stream and its noise generator."""
    return float(control.rng.random()), torch.rand(3, generator=control.generator).tolist()


@pytest.mark.parametrize("cls", [GenerationControl, IndividualControl])
def test_a_control_without_a_seed_takes_the_runs_seed(cls):
    # the README's snippet: no seed= given, so the control must follow the trainer's seed
    controls = []
    for seed in (3, 3, 4):
        trainer = make_erl_trainer(frames=100, seed=seed, **TINY)
        controls.append(cls())
        controls[-1].register(trainer)
    draws = [_stream(c) for c in controls]
    assert draws[0] == draws[1] != draws[2]
    assert [c.seed for c in controls] == [14, 14, 15]  # the run's seed + 11, as the library's builder
    built = make_erl_trainer(
        frames=100, seed=3, control="generation" if cls is GenerationControl else "individual", **TINY
    )
    assert _stream(built.control) == draws[0]  # the same stream as make_erl_trainer(control=...)
    trainer = make_erl_trainer(frames=100, seed=3, **TINY)
    control = cls(seed=7)  # a seed given wins
    control.register(trainer)
    assert control.seed == 7 and _stream(control) == _stream(cls(seed=7))
