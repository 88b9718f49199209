import math

import pytest
import torch
from _helpers import replay_batch
from tensordict import TensorDict

from torchrl_sc import (
    GenerationControl,
    IndividualControl,
    SepCEM,
    TD3Agent,
    make_cemrl_trainer,
)
from torchrl_sc.faults import TrainingDivergedError
from torchrl_sc.population import Population, make_actor
from torchrl_sc.trainers.cemrl import CEMRLActorHook


def _batch(n=8, obs=11, act=3):
    return replay_batch(n, obs, act)


def test_sep_cem_update_matches_a_hand_computation():
    cem = SepCEM(torch.tensor([0.0, 1.0]), population_size=4, sigma_init=0.5, damp=1e-2, damp_limit=1e-4)
    x = torch.tensor([[1.0, 1.0], [2.0, 0.0], [-1.0, 3.0], [0.0, 2.0]], dtype=torch.float64)
    f = torch.tensor([3.0, 5.0, -2.0, 1.0])
    top = cem.tell(x, f)
    assert top.tolist() == [1, 0]  # the two best, best first
    w1, w2 = math.log(3 / 1), math.log(3 / 2)
    w1, w2 = w1 / (w1 + w2), w2 / (w1 + w2)
    mu = w1 * x[1] + w2 * x[0]
    damp = 0.95 * 1e-2 + 0.05 * 1e-4
    z1, z2 = x[1] - torch.tensor([0.0, 1.0]), x[0] - torch.tensor([0.0, 1.0])  # around the old mean
    cov = (w1 * z1**2 + w2 * z2**2) / 2 + damp
    torch.testing.assert_close(cem.mu, mu.double())
    torch.testing.assert_close(cem.cov, cov.double())
    assert cem.damp == pytest.approx(damp)
    torch.testing.assert_close(cem.elite, x[1])


def test_sep_cem_variance_never_falls_below_its_floor():
    cem = SepCEM(
        torch.zeros(3), population_size=6, damp=1e-3, damp_limit=1e-5, generator=torch.Generator().manual_seed(0)
    )
    for _ in range(300):
        x = cem.mu.expand(6, 3).clone()  # no spread at all: only the damping is left
        cem.tell(x, torch.arange(6.0))
        assert torch.all(cem.cov >= cem.damp_limit) and torch.all(cem.cov >= cem.damp)
    assert cem.damp == pytest.approx(1e-5, rel=1e-3)  # decayed towards the floor
    torch.testing.assert_close(cem.cov, torch.full((3,), cem.damp, dtype=torch.float64))


def test_sep_cem_antithetic_samples_and_step_on_a_population():
    pop = Population.from_factory(lambda: make_actor(3, 1), 4)
    cem = SepCEM(pop.flat()[0], population_size=4, gradient_slots=2, generator=torch.Generator().manual_seed(0))
    x = cem.ask()
    torch.testing.assert_close(x[:2] - cem.mu, -(x[2:] - cem.mu))
    res = cem.step(pop, torch.tensor([1.0, 2.0, 3.0, 4.0]))
    assert res.selected == [3, 2] and res.replace_order[:2] == [3, 2]  # non-gradient slots first
    assert not torch.allclose(pop.flat()[0], pop.flat()[1])


def _snap(td):
    return [v.detach().clone() for v in td.values(True, True)]


def _changed(old, td):
    return any(not torch.equal(a, b) for a, b in zip(old, td.values(True, True)))


def test_td3_delays_policy_and_target_updates():
    torch.manual_seed(0)
    agent = TD3Agent(11, 3, policy_delay=2)
    batch = _batch()
    loss = agent.loss
    for step in range(1, 7):
        actor, critic = _snap(loss.actor_network_params), _snap(loss.qvalue_network_params)
        t_actor, t_critic = _snap(loss.target_actor_network_params), _snap(loss.target_qvalue_network_params)
        agent.update(batch)
        assert _changed(critic, loss.qvalue_network_params)  # the critic learns every step
        delayed = step % 2 == 0
        assert _changed(actor, loss.actor_network_params) == delayed
        assert _changed(t_actor, loss.target_actor_network_params) == delayed
        assert _changed(t_critic, loss.target_qvalue_network_params) == delayed
    assert agent.stepper.num_updates == 6 and agent.stepper.actor_updates == 3


def test_td3_twin_critics_are_distinct_and_follow_training():
    torch.manual_seed(0)
    agent = TD3Agent(11, 3)
    td = _batch().select("observation", "action")
    q0 = agent.critics[0](td.clone())["state_action_value"].detach()
    q1 = agent.critics[1](td.clone())["state_action_value"].detach()
    assert not torch.allclose(q0, q1)
    agent.critic_update(_batch())
    assert not torch.allclose(agent.critics[0](td.clone())["state_action_value"].detach(), q0)


class _FixedBuffer:
    def __init__(self, obs):
        self.obs = obs

    def sample(self, batch_size):
        return TensorDict(observation=self.obs[:batch_size], batch_size=[batch_size])


def test_batched_actor_steps_equal_one_actor_at_a_time():
    torch.manual_seed(0)
    agent = TD3Agent(4, 2)
    pop = Population.from_factory(lambda: make_actor(4, 2), 4)
    obs = torch.randn(3 * 16, 4)
    hook = CEMRLActorHook(pop.clone(), agent, _FixedBuffer(obs), grad_actors=3, batch_size=16)
    hook.train_actors(5)
    # reference: each actor alone, its own Adam, on its own slice of the same batch
    for i in range(3):
        single = make_actor(4, 2)
        TensorDict.from_module(single.module).data.update_(pop.params[i])
        opt = torch.optim.Adam(single.parameters(), lr=agent.actor_lr)
        for _ in range(5):
            s = obs.reshape(3, 16, 4)[i]
            q = agent.critic(TensorDict(observation=s, action=single.module(s), batch_size=[16]))["state_action_value"]
            loss = -q.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        got = hook.population.params[i]
        for key, value in TensorDict.from_module(single.module).items(True, True):
            torch.testing.assert_close(got.get(key), value.detach(), rtol=1e-4, atol=1e-5)
    assert torch.equal(hook.population.params[3]["0", "weight"], pop.params[3]["0", "weight"])  # untouched
    assert all(v.grad is None for v in agent.loss.qvalue_network_params.values(True, True))  # critic not trained


def test_a_diverged_actor_phase_raises_and_leaves_the_population_alone():
    """A NaN in the critic's output makes the gradient actors' steps NaN: the hook raises
    TrainingDivergedError (the trainer's 'diverged' status) before writing them back."""
    torch.manual_seed(0)
    agent = TD3Agent(4, 2)
    pop = Population.from_factory(lambda: make_actor(4, 2), 4)
    before = pop.params.clone()
    hook = CEMRLActorHook(pop, agent, _FixedBuffer(torch.randn(2 * 8, 4)), grad_actors=2, batch_size=8)
    hook.train_actors(3)  # finite: no error, the actors moved
    assert not torch.equal(pop.params[0]["0", "weight"], before[0]["0", "weight"])
    moved = pop.params.clone()
    with torch.no_grad():
        last = [v for v in agent.loss.qvalue_network_params[0].values(True, True)][-1]
        last.fill_(float("nan"))
    with pytest.raises(
        TrainingDivergedError, match=r"CEM-RL actor loss is NaN at actor step 6: gradient actor\(s\) \[0, 1\]"
    ):
        hook.train_actors(3)
    assert (pop.params == moved).all()  # not written back
    assert hook.actor_steps == 3


# few updates per frame keep these end-to-end runs short: a good Hopper generation is long
TINY = dict(
    env="Hopper-v5",
    frames=800,
    pop_size=4,
    batch_size=32,
    learning_starts=0,
    test_episodes=1,
    progress_bar=False,
    updates_per_frame=0.25,
)


def test_cemrl_generation_schedule():
    trainer = make_cemrl_trainer(**TINY, seed=1)
    rows = []
    trainer.register_op(
        "post_steps_log",
        lambda batch: rows.append(
            (batch.numel(), trainer.updates_this_generation, list(trainer.optimization_stepper.target_switches))
        ),
    )
    trainer.train()
    assert trainer.cem_actor_steps.actor_steps == trainer.updates_done
    for frames, updates, switches in rows:
        assert updates == round(0.25 * frames)  # critic updates follow the generation's frames
        assert switches == [0, 1]  # the TD target policy visits each gradient actor in turn
    assert "eval/mu_return" in trainer.test_hook.last


@pytest.mark.parametrize("control", ["generation", "individual"])
def test_sc_controls_attach_to_cemrl_unchanged(control):
    trainer = make_cemrl_trainer(**TINY, seed=3)
    if control == "generation":
        ctrl = GenerationControl(x=0.9, min_real_buffer=200, seed=0)
    else:
        ctrl = IndividualControl(candidates="distribution", min_real_buffer=200, seed=0)
    ctrl.register(trainer)
    rows = []
    trainer.register_op(
        "post_steps_log",
        lambda batch: rows.append(
            (bool(trainer.ranking.td.get("real").all()), batch.batch_size.numel(), trainer.updates_this_generation)
        ),
    )
    trainer.train()
    assert ctrl.real_generations >= 1
    assert len(trainer.population) == 4
    if control == "generation":
        assert ctrl.surrogate_generations >= 1
        # surrogate generations collect no frames and train nothing (no phantom frame or
        # update from a 0-row TensorDict's numel() of 1), and the frame count is exact
        assert [(f, u) for real, f, u in rows if not real] == [(0, 0)] * ctrl.surrogate_generations
        assert trainer.collected_frames == sum(f for _, f, _ in rows)
        assert all(u == round(0.25 * f) for real, f, u in rows if real)
    else:
        assert ctrl.preselections >= 1
    # the surrogate of the TD3 trainer reads both critics (min)
    assert len(ctrl.critic_fitness.critics) == 2


def test_ic_distribution_candidates_come_from_the_cem():
    trainer = make_cemrl_trainer(**TINY, seed=5)
    ctrl = IndividualControl(candidates="distribution", seed=0)
    ctrl.register(trainer)
    cem = trainer.evolution.algorithm
    cands = ctrl.make_candidates(trainer.population, None)
    assert len(cands) == 4
    z = (cands.flat().double() - cem.mu) / cem.cov.sqrt()
    assert z.abs().max() < 6 and z.std() == pytest.approx(1.0, rel=0.1)


def test_the_td3_actor_mirrors_the_first_gradient_actor():
    trainer = make_cemrl_trainer(**TINY, seed=7)
    seen = []
    # runs right after the actor phase (same stage, registered later)
    trainer.register_op("post_steps", lambda: seen.append(trainer.population.params[0].clone()))
    trainer.train()
    assert trainer.cem_actor_steps.actor_steps > 0
    actor = TensorDict.from_module(trainer.agent.actor.module)
    for key, value in seen[-1].items(True, True):
        torch.testing.assert_close(actor.get(key), value)  # the latest trained gradient actor
    rl = IndividualControl(candidates="rl", sigma=0.01, seed=0)
    cands = rl.make_candidates(trainer.population, trainer.agent.actor)
    base = trainer.population[[0]]
    base.replace(0, trainer.agent.actor)
    assert 0 < (cands.flat() - base.flat()).abs().max() < 0.1  # small perturbations of it
