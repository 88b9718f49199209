from types import SimpleNamespace

import pytest
import torch

from torchrl_sc import (
    GenerationControl,
    IndividualControl,
    Population,
    RLSyncHook,
    backends,
    make_actor,
    make_cemrl_trainer,
    make_ddpg_trainer,
    make_erl_trainer,
    make_ga_trainer,
    make_pderl_trainer,
)
from torchrl_sc.control import population_td
from torchrl_sc.evolution.ga import GAResult

TINY = dict(
    env="Hopper-v5", pop_size=4, trials=1, batch_size=32, learning_starts=0, test_episodes=1, progress_bar=False
)


class _Recorder:
    def __init__(self, trainer):
        self.trainer = trainer
        self.rows = []
        self._frames = None
        trainer.register_op("pre_steps_log", self.pre)
        trainer.register_op("post_steps_log", self.post)

    def pre(self, batch):
        self._frames = batch.numel()

    def post(self, batch):
        t = self.trainer
        synced = t.rl_sync is not None and t.rl_sync.synced_at == t.generation
        self.rows.append(
            dict(
                frames=self._frames,
                updates=t.updates_this_generation,
                rl_slot=t.rl_sync.slot if synced else None,
                elites=list(t.evolution.result.elites) if t.evolution is not None and t.evolution.result else [],
                pop_size=len(self.trainer.population) if self.trainer.population is not None else None,
                buffer=len(self.trainer.replay_buffer) if self.trainer.replay_buffer is not None else None,
                collected=self.trainer.collected_frames,
            )
        )


def test_erl_generation_invariants():
    trainer = make_erl_trainer(frames=1200, seed=3, **TINY)
    rec = _Recorder(trainer)
    trainer.train()
    rows = rec.rows
    assert len(rows) == trainer.generation >= 2
    total = 0
    for row in rows:
        total += row["frames"]
        # one gradient update per frame collected in this generation (learning_starts=0)
        assert row["updates"] == row["frames"]
        assert row["pop_size"] == 4
        assert row["collected"] == total
        assert row["buffer"] == total
        # the RL actor never overwrites a new elite's slot
        if row["rl_slot"] is not None:
            assert row["rl_slot"] not in row["elites"]
    assert trainer.collected_frames == total >= 1200
    assert trainer.agent.stepper.num_updates == trainer.updates_done == total
    # test episodes ran but were neither counted nor stored
    assert trainer.test_frames > 0
    assert len(trainer.replay_buffer) == trainer.collected_frames
    assert trainer.log_hook.total_pop_frames + trainer.log_hook.total_rl_frames == trainer.collected_frames
    assert trainer.rl_sync.num_syncs >= 1
    assert "eval/champion_return" in trainer.test_hook.history[-1]


def test_no_updates_before_learning_starts():
    trainer = make_erl_trainer(frames=300, seed=0, **{**TINY, "learning_starts": 10**6})
    trainer.train()
    assert trainer.updates_done == 0
    assert trainer.rl_sync.num_syncs == 0  # ERL syncs only once the agent has learned


def test_rl_sync_skips_elites_and_surrogate_generations():
    pop = Population.from_factory(lambda: make_actor(3, 1), 5)
    actor = make_actor(3, 1)
    fitness = torch.tensor([0.0, 5.0, 3.0, 1.0, 4.0])
    ranking = SimpleNamespace(
        generation=1, td=population_td(pop, fitness=fitness, real=torch.ones(5, dtype=torch.bool))
    )
    # slot 0 is the worst but now holds an elite copy: the last refilled slot (3) is replaced
    evolution = SimpleNamespace(
        result=GAResult(elite_sources=[1], elites=[0], selected=[1, 4], discarded=[0, 2, 3], refilled=[2, 3])
    )
    hook = RLSyncHook(pop, actor, period=1)
    hook.ranking, hook.evolution = ranking, evolution  # what register() finds on a trainer
    before = pop.flat()
    hook()
    assert hook.slot is None  # ERL: no sync before the first gradient update
    hook._count_update()  # what its post_optim op does after each update
    hook()
    assert (hook.slot, hook.synced_at, hook.num_syncs) == (3, 1, 1)
    after = pop.flat()
    assert torch.equal(after[0], before[0])
    assert not torch.equal(after[3], before[3])
    # the next generation finds the copy where the ranking put it (IC: "pool_index")
    nxt = population_td(pop, fitness=fitness, real=torch.ones(5, dtype=torch.bool))
    assert hook.slot_in(nxt, 2) == 3 and hook.slot_in(nxt, 3) is None
    nxt.set("pool_index", torch.tensor([4, 3, 0, 1, -1]))
    assert hook.slot_in(nxt, 2) == 1
    nxt.set("pool_index", torch.tensor([4, 2, 0, 1, -1]))
    assert hook.slot_in(nxt, 2) is None  # preselection dropped it
    # after a surrogate-ranked generation nothing is synchronised
    ranking.generation, ranking.td = 2, population_td(pop, fitness=fitness, real=torch.zeros(5, dtype=torch.bool))
    hook()
    assert hook.num_syncs == 1
    # period: only every `period` generations
    ranking.generation, ranking.td = 3, population_td(pop, fitness=fitness, real=torch.ones(5, dtype=torch.bool))
    other = RLSyncHook(pop, actor, period=2, wait_for_learning=False)
    other.ranking, other.evolution = ranking, evolution
    other()
    assert other.slot is None and other.num_syncs == 0


def test_ddpg_and_ga_baselines_run():
    ddpg = make_ddpg_trainer(frames=400, seed=1, **TINY)
    ddpg.train()
    assert ddpg.population is None and ddpg.updates_done == ddpg.collected_frames
    assert "eval/champion_return" in ddpg.test_hook.history[-1]
    ga = make_ga_trainer(frames=300, seed=1, **TINY)
    ga.train()
    assert ga.agent is None and ga.updates_done == 0 and ga.collected_frames >= 300
    assert "eval/rl_return" not in ga.test_hook.history[-1]


@pytest.mark.slow
def test_erl_learns_on_hopper_beyond_a_random_policy():
    # a random-action policy scores ~10-20 on Hopper-v5; 15k frames of ERL reach well past it
    trainer = make_erl_trainer(env="Hopper-v5", frames=15_000, seed=0, progress_bar=False)
    trainer.train()
    assert trainer.test_hook.final_score > 150


def test_the_algorithm_table_covers_every_algo_and_family():
    from torchrl_sc import ALGORITHMS, TrainConfig
    from torchrl_sc.trainers.families import FAMILIES

    assert len(ALGORITHMS) == 13
    for algo, spec in ALGORITHMS.items():
        assert spec.family in FAMILIES and TrainConfig(algo=algo).family == spec.family, algo
        assert spec.description, algo
        assert (spec.control is not None) == algo.endswith(("-g", "-i")), algo
    # an S-variant is its family's factory with control=: the same table entry
    for factory, family in ((make_erl_trainer, "erl"), (make_pderl_trainer, "pderl"), (make_cemrl_trainer, "cem")):
        for control, cls in (("generation", GenerationControl), ("individual", IndividualControl)):
            trainer = factory(env="Hopper-v5", frames=100, pop_size=4, progress_bar=False, control=control)
            spec = ALGORITHMS[trainer.config.algo]
            assert (spec.family, spec.control, spec.population, spec.rl) == (family, control, True, True)
            assert isinstance(trainer.control, cls) and trainer.ranking.control is trainer.control
            assert trainer.ranking.rank[0] is trainer.control  # TensorDictSequential(control, EpisodeFitness)
    with pytest.raises(ValueError, match="control: must be None, 'generation' or 'individual'"):
        make_erl_trainer(env="Hopper-v5", frames=100, control="both")


def test_a_trainer_declares_what_its_hooks_and_controls_need():
    trainer = make_pderl_trainer(env="Hopper-v5", frames=100, pop_size=4, progress_bar=False)
    # every hook is found in TorchRL's module table (register_module), nothing set on the trainer
    assert trainer.population is trainer.ranking.population
    assert trainer.agent is not None and trainer.replay_buffer is not None
    assert trainer.evolution.population is trainer.population
    assert trainer.rl_sync is not None and trainer.test_hook is not None and trainer.log_hook is not None
    assert trainer.genetic_memory is not None and trainer.cem_actor_steps is None and trainer.control is None


@pytest.mark.parametrize("critic, module", [(None, "TwoStreamCritic"), ("text", "MLP")])
def test_the_trainers_critic_follows_the_config(critic, module):
    trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=4, progress_bar=False, critic=critic)
    assert type(trainer.agent.critic.module).__name__ == module
    # with the fast backend on, its fused update covers both critics; without it, the core's
    assert trainer.agent.stepper.fused is (backends.registered("ddpg_stepper") is not None)
