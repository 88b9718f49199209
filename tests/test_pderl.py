import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sc import GenerationControl, IndividualControl, make_pderl_trainer
from torchrl_sc.configs.options import PDERLConfig
from torchrl_sc.evolution.distillation import distillation_crossover, q_filter_targets
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm, proximal_mutation, proximal_scale
from torchrl_sc.population import GeneticMemory, Population, make_actor

OBS, ACT = 5, 2


class PreferenceCritic(nn.Module):
    """Q(s, a) = -||a - pi_A(s)||^2 where s[0] > 0, else -||a - pi_B(s)||^2: the critic
    prefers parent A on half the states and parent B on the other half."""

    def __init__(self, pop: Population, a: int, b: int) -> None:
        super().__init__()
        self.pop, self.a, self.b = pop, a, b

    def forward(self, td):
        obs, act = td.get("observation"), td.get("action")
        flat = obs.reshape(-1, OBS)
        ref_a = self.pop(flat, index=[self.a], per_individual=False)[0].reshape(act.shape)
        ref_b = self.pop(flat, index=[self.b], per_individual=False)[0].reshape(act.shape)
        ref = torch.where(obs[..., :1] > 0, ref_a, ref_b)
        td.set("state_action_value", -((act - ref) ** 2).sum(-1, keepdim=True))
        return td


def _pop(n=4, capacity=400, seed=0, states=None):
    torch.manual_seed(seed)
    pop = Population.from_factory(lambda: make_actor(OBS, ACT), n)
    pop.memory = GeneticMemory(n, capacity, OBS)
    if states is None:
        states = torch.randn(n * capacity, OBS)
    pop.memory.push(torch.arange(states.shape[0]) % n, states)
    return pop


def test_genetic_memory_keeps_newest_states_right_aligned():
    mem = GeneticMemory(2, capacity=3, obs_dim=1)
    mem.push(torch.tensor([0, 0, 1, 0, 0]), torch.arange(5.0)[:, None])
    assert mem.count.tolist() == [3, 1]
    assert mem.valid(0).flatten().tolist() == [1.0, 3.0, 4.0]  # oldest first, newest last
    assert mem.valid(1).flatten().tolist() == [2.0]
    assert mem.latest([0], 2).valid(0).flatten().tolist() == [3.0, 4.0]
    draws = mem.sample([0, 1], 3, torch.Generator().manual_seed(0))
    assert sorted(draws[0].flatten().tolist()) == [1.0, 3.0, 4.0]  # without replacement
    assert draws[1].flatten().tolist() == [2.0, 2.0, 2.0]  # short row: with replacement


def test_memory_travels_with_every_copy_of_an_individual():
    pop = _pop(n=3, capacity=10)
    before = pop.memory.states.clone()
    pop.replace(0, pop[2])
    assert torch.equal(pop.memory.states[0], before[2])
    sub = pop[[1, 2]]
    assert torch.equal(sub.memory.states, pop.memory.states[[1, 2]])
    rl = make_actor(OBS, ACT)
    rl_mem = GeneticMemory(1, 10, OBS)
    rl_mem.push(torch.zeros(4, dtype=torch.long), torch.ones(4, OBS))
    pop.memory.register_source(rl, rl_mem)
    pop.replace(1, rl)  # RL sync: the RL actor brings its own states (PDERL's rl_to_evo)
    assert pop.memory.count[1] == 4 and torch.equal(pop.memory.valid(1), torch.ones(4, OBS))
    both = pop.cat(pop[[0]])
    assert len(both.memory) == 4 and torch.equal(both.memory.states[3], pop.memory.states[0])


def test_q_filter_targets_pick_the_critic_preferred_parent():
    pop = _pop()
    critic = PreferenceCritic(pop, 0, 1)
    states = torch.randn(1, 50, OBS)
    t = q_filter_targets(pop, pop.params[[0]], pop.params[[1]], states, critic)[0]
    expect = torch.where(
        states[0, :, :1] > 0,
        pop(states[0], index=[0], per_individual=False)[0],
        pop(states[0], index=[1], per_individual=False)[0],
    )
    torch.testing.assert_close(t, expect)


def test_distillation_moves_child_toward_q_preferred_parent():
    pop = _pop(n=4, capacity=512)
    critic = PreferenceCritic(pop, 0, 1)
    child, stats = distillation_crossover(
        pop, [0], [1], critic, epochs=12, batch_size=64, generator=torch.Generator().manual_seed(0)
    )
    # the child's training states: newest half of each parent's memory
    states = child.memory.valid(0)
    assert len(states) == 512
    targets = q_filter_targets(pop, pop.params[[0]], pop.params[[1]], states[None], critic)[0]
    start = pop(states, index=[1], per_individual=False)[0]  # the child starts as the weaker parent
    end = child(states, per_individual=False)[0]
    before = ((start - targets) ** 2).sum(-1)
    after = ((end - targets) ** 2).sum(-1)
    prefers_a = states[:, 0] > 0
    # where the critic prefers parent A, the child moved towards A's actions
    assert after[prefers_a].mean() < 0.3 * before[prefers_a].mean()
    assert stats.steps == 12 * (512 // 64) and stats.last_loss < stats.first_loss


def test_batched_distillation_equals_one_child_at_a_time():
    pop = _pop(n=4, capacity=256)
    critic = PreferenceCritic(pop, 0, 1)
    together, _ = distillation_crossover(
        pop, [0, 2], [1, 3], critic, epochs=2, batch_size=32, generator=torch.Generator().manual_seed(5)
    )
    # with one child the random order of its states differs; compare the loss reached instead
    alone, _ = distillation_crossover(
        pop, [2], [3], critic, epochs=2, batch_size=32, generator=torch.Generator().manual_seed(5)
    )
    states = alone.memory.valid(0)
    tgt = q_filter_targets(pop, pop.params[[2]], pop.params[[3]], states[None], critic)[0]
    err_t = ((together[[1]](states, per_individual=False)[0] - tgt) ** 2).mean()
    err_a = ((alone(states, per_individual=False)[0] - tgt) ** 2).mean()
    assert abs(float(err_t) - float(err_a)) < 0.25 * float(err_a) + 1e-3


def test_proximal_scale_is_the_summed_output_jacobian_norm():
    # linear actor: d o_i / d W_ij summed over the batch = sum_b x_bj (hand computation)
    pop = Population.from_factory(lambda: nn.Linear(3, 2), 2)
    states = torch.tensor([[[100.0, 0.5, 0.0], [0.0, 0.5, 0.0]]] * 2)
    scale = proximal_scale(pop, pop.params, states)
    assert list(scale.keys()) == ["weight"]  # biases are not perturbed
    expect = torch.tensor([100.0, 1.0, 1.0])  # column 2 has zero sensitivity: scale 1
    torch.testing.assert_close(scale["weight"], expect.expand(2, 2, 3))
    pop2 = Population.from_factory(lambda: nn.Linear(3, 2), 1)
    tiny = proximal_scale(pop2, pop2.params, torch.full((1, 1, 3), 1e-4))
    assert torch.all(tiny["weight"] == 0.01)  # clamped below at 0.01


def test_proximal_mutation_steps_are_smaller_for_more_sensitive_parameters():
    n = 200
    pop = Population.from_factory(lambda: nn.Linear(3, 2), n)
    pop.memory = GeneticMemory(n, 8, 3)
    states = torch.tensor([[10.0, 0.1, 1.0]]).expand(8 * n, 3)
    pop.memory.push(torch.arange(8 * n) % n, states)
    before = pop.params.clone()
    proximal_mutation(pop, list(range(n)), magnitude=0.05, batch_size=8, generator=torch.Generator().manual_seed(0))
    dw = (pop.params["weight"] - before["weight"]).abs().mean((0, 1))  # per input column
    # sensitivities 80, 0.8, 8: steps shrink in inverse proportion
    ratio = dw / (0.05 * (2 / torch.pi) ** 0.5)
    torch.testing.assert_close(ratio, 1 / torch.tensor([80.0, 0.8, 8.0]), rtol=0.15, atol=0)
    assert torch.equal(pop.params["bias"], before["bias"])


def test_proximal_scale_with_a_mask_equals_each_individual_alone():
    # padded rows, masked: the same sensitivities as each individual on its own states alone
    pop = _pop(n=3, capacity=64)
    own = [5, 17, 32]
    states = torch.randn(3, 32, OBS)
    mask = torch.arange(32) < torch.tensor(own)[:, None]
    garbage = torch.where(mask[..., None], states, torch.randn_like(states) * 100)
    batched = proximal_scale(pop, pop.params, garbage, mask)
    for i, b in enumerate(own):
        alone = proximal_scale(pop, pop.params[[i]], states[[i], :b])
        for key in alone.keys(True, True):
            torch.testing.assert_close(batched.get(key)[i], alone.get(key)[0])


def test_proximal_mutation_batch_is_each_individuals_own():
    # PDERL: min(batch_size, len(own memory)) states per individual. A linear actor on
    # constant states x has sensitivity b * |x_j| over b states: rows holding 4 states
    # take steps 8x those of rows holding 64 (batch 32), whatever the other rows hold
    n = 200
    pop = Population.from_factory(lambda: nn.Linear(3, 2), n)
    pop.memory = GeneticMemory(n, 64, 3)
    x = torch.tensor([1.0, 1.0, 1.0])
    small = torch.arange(n) % 2 == 0
    owner = torch.cat([torch.arange(n)[small].repeat(4), torch.arange(n)[~small].repeat(64)])
    pop.memory.push(owner, x.expand(len(owner), 3))
    before = pop.params.clone()
    proximal_mutation(pop, list(range(n)), magnitude=0.05, batch_size=32, generator=torch.Generator().manual_seed(0))
    dw = (pop.params["weight"] - before["weight"]).abs()
    half_normal = 0.05 * (2 / torch.pi) ** 0.5
    torch.testing.assert_close(dw[small].mean() / half_normal, torch.tensor(1 / 4), rtol=0.1, atol=0)
    torch.testing.assert_close(dw[~small].mean() / half_normal, torch.tensor(1 / 32), rtol=0.1, atol=0)


def test_pderl_step_invariants():
    pop = _pop(n=10, capacity=300)
    critic = PreferenceCritic(pop.clone(), 0, 1)
    ga = PDERLGeneticAlgorithm(0.2, critic, distillation_epochs=1, generator=torch.Generator().manual_seed(1))
    before = pop.clone()
    fitness = torch.arange(10.0)
    res = ga.step(pop, fitness)
    assert len(pop) == 10 and len(pop.memory) == 10
    assert res.elite_sources == [9, 8]
    for src, slot in zip(res.elite_sources, res.elites):
        # elites survive unchanged, with their memory, and are not mutated
        assert all(torch.equal(pop.params.get(k)[slot], before.params.get(k)[src]) for k in pop.params.keys(True, True))
        assert torch.equal(pop.memory.states[slot], before.memory.states[src])
        assert slot not in res.mutated
    refilled = [s for s in res.discarded if s not in res.elites]
    assert refilled and ga.last_distillation is not None and ga.last_distillation.steps > 0
    for slot in refilled:  # distillation children hold half of each parent's newest states
        assert pop.memory.count[slot] == 300


def test_fitness_pairs_rank_by_fitness_sum():
    pairs = PDERLGeneticAlgorithm.fitness_pairs([0, 1, 2], torch.tensor([1.0, 3.0, 2.0]))
    assert pairs == [(1, 2), (1, 0), (2, 0)]


def _reference_pairs(genomes, fitness):
    """PDERL's ``sort_groups_by_fitness`` and the swap before ``distilation_crossover``,
    restated from its code (``core/mod_neuro_evo.py``): ``(fitter, weaker)`` by decreasing sum."""
    groups = []
    for i, first in enumerate(genomes):
        for second in genomes[i + 1 :]:
            pair = (second, first) if fitness[first] < fitness[second] else (first, second)
            groups.append((*pair, fitness[first] + fitness[second]))
    groups.sort(key=lambda g: g[2], reverse=True)
    return [(a, b) if not fitness[a] < fitness[b] else (b, a) for a, b, _ in groups]


@pytest.mark.parametrize("pairing", ["actor", "reference"])
def test_pairing_ranks_a_new_elites_slot_by_its_rule(pairing, monkeypatch):
    # "reference" pairs as PDERL's SSNE.epoch: sort_groups_by_fitness(new_elitists +
    # offsprings, fitness_evals), a new elite's slot at the fitness of what it overwrote;
    # "actor" ranks that slot at the elite's own fitness, so when the best elite was also
    # selected its first pair is the elite and its own copy (a child of one actor)
    import torchrl_sc.evolution.pderl as pderl_module

    seen = []

    def spy(population, fitter, weaker, critic, **kw):
        seen.append(list(zip(fitter, weaker)))
        return distillation_crossover(population, fitter, weaker, critic, **kw)

    monkeypatch.setattr(pderl_module, "distillation_crossover", spy)
    fitness = [3.0, 9.0, 1.0, 7.0, 0.0, 5.0, 2.0, 8.0, 4.0, 6.0]
    both_selected = 0
    for seed in range(12):
        pop = _pop(n=10, capacity=40, seed=seed)
        ga = PDERLGeneticAlgorithm(
            0.2,
            PreferenceCritic(pop.clone(), 0, 1),
            distillation_epochs=1,
            pairing=pairing,
            generator=torch.Generator().manual_seed(seed),
        )
        seen.clear()
        res = ga.step(pop, torch.tensor(fitness))
        assert res.elite_sources == [1, 7] and len(seen) == 1
        genomes = res.elites + [s for s in res.selected if s not in res.elites]  # new elites + offspring
        slot_fitness = list(fitness)
        if pairing == "actor":
            for slot, elite in zip(res.elites, res.elite_sources):
                slot_fitness[slot] = fitness[elite]
        expected = _reference_pairs(genomes, slot_fitness)
        assert seen[0] == [expected[i % len(expected)] for i in range(len(seen[0]))]
        if 1 in res.selected and 7 in res.selected:
            both_selected += 1
            assert seen[0][0] == ((res.elites[0], 1) if pairing == "actor" else (1, 7))
    assert both_selected >= 3


def test_the_pairing_option_reaches_the_trainers_ga():
    assert make_pderl_trainer(**TINY, seed=0).evolution.algorithm.pairing == "actor"
    trainer = make_pderl_trainer(**TINY, seed=0, pderl=PDERLConfig(pairing="reference"))
    assert trainer.evolution.algorithm.pairing == "reference"


TINY = dict(
    env="Hopper-v5",
    frames=800,
    pop_size=4,
    trials=1,
    batch_size=32,
    learning_starts=0,
    test_episodes=1,
    progress_bar=False,
    updates_per_frame=0.25,
)


@pytest.mark.parametrize("control", ["generation", "individual"])
def test_sc_controls_attach_to_pderl_unchanged(control):
    trainer = make_pderl_trainer(**TINY, seed=2)
    ctrl = (
        GenerationControl(x=0.9, min_real_buffer=200, seed=0)
        if control == "generation"
        else IndividualControl(min_real_buffer=200, seed=0)
    )
    ctrl.register(trainer)
    trainer.train()
    assert ctrl.real_generations >= 1
    if control == "generation":
        assert ctrl.surrogate_generations >= 1
    else:
        assert ctrl.preselections >= 1
    mem = trainer.population.memory
    assert len(mem) == 4 and int(mem.count.min()) > 0  # every individual owns states
    # the recorded champion carries its own memory
    assert (
        trainer.ranking.record.champion.memory is not None and int(trainer.ranking.record.champion.memory.count[0]) > 0
    )


def test_pderl_rl_sync_brings_the_rl_actor_memory():
    trainer = make_pderl_trainer(**TINY, seed=4)
    trainer.train()
    sync = trainer.rl_sync
    assert sync.num_syncs >= 1
    rl_mem = trainer.population.memory.source_of(trainer.agent.actor)
    assert rl_mem is not None and int(rl_mem.count[0]) == min(
        trainer.config.pderl.memory, trainer.log_hook.total_rl_frames
    )
    if sync.synced_at == trainer.generation:  # the last generation's sync: its slot holds the RL actor's states
        assert torch.equal(trainer.population.memory.states[sync.slot], rl_mem.states[0])


def test_critic_is_a_module_usable_by_the_operators():
    pop = _pop()
    critic = PreferenceCritic(pop, 0, 1)
    td = TensorDict(observation=torch.randn(3, OBS), action=torch.randn(3, ACT), batch_size=[3])
    assert critic(td).get("state_action_value").shape == (3, 1)


def test_children_with_smaller_memories_run_their_own_schedule():
    # child 0's parents hold 6 states each (a 12-state child memory: one batch per epoch,
    # all its states, so its result does not depend on the order); child 1's 64 each. In
    # the batched crossover child 0 must end exactly where it ends trained alone: its 3
    # steps on its own states, not on padding, and no drift once they are over
    torch.manual_seed(0)
    pop = Population.from_factory(lambda: make_actor(OBS, ACT), 4)
    pop.memory = GeneticMemory(4, 128, OBS)
    small = torch.randn(12, OBS)
    pop.memory.push(torch.tensor([0, 1] * 6), small)
    pop.memory.push(torch.tensor([2, 3] * 64), torch.randn(128, OBS))
    critic = PreferenceCritic(pop, 0, 1)
    together, stats = distillation_crossover(
        pop, [0, 2], [1, 3], critic, epochs=3, batch_size=16, generator=torch.Generator().manual_seed(1)
    )
    alone, _ = distillation_crossover(
        pop, [0], [1], critic, epochs=3, batch_size=16, generator=torch.Generator().manual_seed(2)
    )
    assert stats.steps == 3 * (128 // 16)  # the larger child's schedule
    torch.testing.assert_close(together.flat()[0], alone.flat()[0], rtol=1e-5, atol=1e-6)
    assert not torch.equal(together.flat()[0], pop.flat()[1])  # it did train
