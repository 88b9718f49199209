import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_sc import Population, PopulationCollector, make_actor
from torchrl_sc.collectors.noise import OUNoise
from torchrl_sc.envs.batched import BatchedGymEnv


def _gym_return(actor, env_id, seed, **make_kwargs):
    env = gym.make(env_id, **make_kwargs)
    obs, _ = env.reset(seed=int(seed))
    total, steps = 0.0, 0
    while True:
        with torch.no_grad():
            a = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        obs, r, term, trunc, _ = env.step(a)
        total += r
        steps += 1
        if term or trunc:
            return total, steps


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Swimmer-v5"])
def test_fitness_equals_plain_gymnasium_rollout(env_id):
    obs_dim = gym.make(env_id).observation_space.shape[0]
    act_dim = gym.make(env_id).action_space.shape[0]
    pop = Population.from_factory(lambda: make_actor(obs_dim, act_dim), 3)
    # Swimmer never terminates: cap its episodes (TimeLimit truncation) to keep this short
    kwargs = {"max_episode_steps": 60} if env_id == "Swimmer-v5" else {}
    collector = PopulationCollector(lambda b: BatchedGymEnv(env_id, b, env_fn=lambda i: gym.make(i, **kwargs)), seed=11)
    res = collector.evaluate(pop, trials=2)
    for i in range(3):
        net = pop.individual(i).module
        for k in range(2):
            total, steps = _gym_return(net, env_id, res.seeds[i, k], **kwargs)
            assert steps == int(res.lengths[i, k])
            assert abs(total - float(res.returns[i, k])) < 1e-4 * max(1.0, abs(total))
        assert abs(float(res.fitness[i]) - float(res.returns[i].mean())) < 1e-9


def test_frames_are_counted_and_test_episodes_are_not():
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    collector = PopulationCollector("Hopper-v5", seed=0)
    res = collector.evaluate(pop, trials=2)
    assert res.frames == int(res.lengths.sum()) == res.transitions.numel() == collector.frames
    keys = set(res.transitions.keys(True, True))
    assert {
        "observation",
        "action",
        ("next", "observation"),
        ("next", "reward"),
        ("next", "terminated"),
        ("next", "truncated"),
        ("next", "done"),
    } <= keys
    # each episode ends with exactly one done transition
    assert int(res.transitions["next", "done"].sum()) == 6
    test = collector.evaluate(pop, trials=2, store=False)
    assert test.transitions is None
    assert collector.frames == res.frames, "test episodes were counted as training frames"


def test_limited_envs_run_in_waves_with_identical_results():
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    wide = PopulationCollector("Hopper-v5", seed=4).evaluate(pop, trials=2)
    narrow_collector = PopulationCollector("Hopper-v5", seed=4, num_envs=2)
    narrow = narrow_collector.evaluate(pop, trials=2)
    assert narrow_collector.env.batch_size[0] == 2
    torch.testing.assert_close(narrow.returns, wide.returns)
    assert torch.equal(narrow.lengths, wide.lengths)


def test_subset_and_rollout_with_noise_stay_in_bounds():
    pop = Population.from_factory(lambda: make_actor(11, 3), 4)
    collector = PopulationCollector("Hopper-v5", seed=1)
    res = collector.evaluate(pop, trials=1, index=[3, 0])
    assert res.fitness.shape == (2,)
    actor = make_actor(11, 3)
    out = collector.rollout(actor, 2, noise=OUNoise(3, scale=5.0))
    act = out.transitions["action"]
    assert act.abs().max() <= 1.0 + 1e-6 and act.abs().max() > 0.99  # big noise is clamped
    assert out.frames == int(out.lengths.sum())


def test_batched_env_specs_partial_steps_and_seeded_resets():
    env = BatchedGymEnv("Hopper-v5", 3)
    check_env_specs(env)
    td = env.reset(list_of_kwargs=[{"seed": 7}, {}, {"seed": 9}])
    for i, seed in ((0, 7), (2, 9)):  # TorchRL's batched-env convention for per-sub-env kwargs
        expected = gym.make("Hopper-v5").reset(seed=seed)[0].astype(np.float32)
        assert np.array_equal(td["observation"][i].numpy(), expected)
    td["action"] = env.action_spec.rand()
    td["_step"] = torch.tensor([True, False, True])
    out = env.step(td)["next"]
    assert out["reward"][1] == 0 and bool(out["done"][1]) and not bool(out["done"][0])
    td = out.clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    again = env.reset(td, list_of_kwargs=[{}, {"seed": 7}, {}])["observation"]
    assert np.array_equal(again[1].numpy(), gym.make("Hopper-v5").reset(seed=7)[0].astype(np.float32))
    assert torch.equal(again[0], out["observation"][0]), "a sub-env that was not reset changed"
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 2\]"):
        env.step_indices([0, 3])
    with pytest.raises(ValueError, match="one seed per index"):
        env.reset_indices(np.arange(3), np.arange(2))
    env.close()


def _same_result(a, b):
    return (
        torch.equal(a.returns, b.returns)
        and torch.equal(a.lengths, b.lengths)
        and torch.equal(a.seeds, b.seeds)
        and a.frames == b.frames
        and set(a.transitions.keys(True, True)) == set(b.transitions.keys(True, True))
        and all(torch.equal(a.transitions[k], b.transitions[k]) for k in a.transitions.keys(True, True))
    )


def test_torchrl_path_gives_the_same_transitions_as_the_array_path():
    """A bare BatchedGymEnv runs on its numpy buffers; wrapped in a TransformedEnv it goes
    through TorchRL's env.step / env.reset ("_step", "_reset", list_of_kwargs seeds). Same
    episodes, same transitions in the same order, for population evaluation with slots
    reused (num_envs < episodes) and for a noisy single-actor rollout."""
    pop = Population.from_factory(lambda: make_actor(11, 3), 4)
    actor = make_actor(11, 3)
    out = []
    for wrap in (False, True):
        factory = (lambda b: TransformedEnv(BatchedGymEnv("Hopper-v5", b), StepCounter())) if wrap else "Hopper-v5"
        collector = PopulationCollector(factory, seed=5, num_envs=3)
        res = collector.evaluate(pop, trials=2, index=[3, 0, 3])
        noisy = collector.rollout(actor, 2, noise=OUNoise(3, generator=torch.Generator().manual_seed(2)))
        test = collector.evaluate(pop, trials=1, store=False)
        out.append((res, noisy, test, collector.frames))
        assert isinstance(collector.env, TransformedEnv) == wrap
        collector.shutdown()
    (a, an, at, af), (b, bn, bt, bf) = out
    assert _same_result(a, b) and _same_result(an, bn)
    assert torch.equal(at.returns, bt.returns) and bt.transitions is None
    assert af == bf == a.frames + an.frames
    # individual 3 was asked for twice: both copies ran their own episodes
    assert set(b.transitions["individual"].tolist()) == {0, 1, 2}


def test_evaluate_rejects_bad_index_before_running():
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    collector = PopulationCollector("Hopper-v5", seed=0)
    with pytest.raises(ValueError, match=r"index must hold integer indices in \[0, 2\]"):
        collector.evaluate(pop, index=[0, 3])
    assert collector.frames == 0 and collector.env.num_envs == 1  # nothing ran, nothing grew


def test_the_policy_is_built_once_when_no_slot_changes_individual(monkeypatch):
    """One episode per slot: finished slots keep their individual, so the slot ->
    individual map never changes and the population's policy is gathered once (it was
    rebuilt every time an episode ended); with slots reused it is rebuilt per change."""
    pop = Population.from_factory(lambda: make_actor(11, 3), 5)
    builds = []
    real = Population.batched_policy
    monkeypatch.setattr(
        Population, "batched_policy", lambda self, index=None: builds.append(index) or real(self, index)
    )
    collector = PopulationCollector("Hopper-v5", seed=1)
    res = collector.evaluate(pop, trials=1)
    assert len(builds) == 1 and res.lengths.min() < res.lengths.max()  # episodes did end at different steps
    builds.clear()
    reused = PopulationCollector("Hopper-v5", seed=1, num_envs=2)
    again = reused.evaluate(pop, trials=1)
    torch.testing.assert_close(again.returns, res.returns)
    assert 1 < len(builds) <= 5  # a new individual in a slot: at most one build per episode


def test_as_a_context_manager_it_closes_the_env_it_built_and_not_a_given_one():
    from torchrl.envs import GymEnv, SerialEnv

    pop = Population.from_factory(lambda: make_actor(11, 3), 2)
    with PopulationCollector("Hopper-v5", seed=0) as collector:
        built = collector.env
        assert collector.evaluate(pop, trials=1).frames > 0
    assert collector.env is None and built.is_closed  # built here: closed at exit
    given = SerialEnv(2, lambda: GymEnv("Hopper-v5"))
    with PopulationCollector(given, seed=0) as collector:
        collector.evaluate(pop, trials=1)
    assert not given.is_closed and collector.env is given  # the creator closes it (or close_env=True)
    collector.shutdown(close_env=True)
    assert given.is_closed


# docs/python-api.md "The population collector over any batched env", as a script
PARALLEL_PATTERN = """
import sys, torch
from torchrl.envs import GymEnv, ParallelEnv
from torchrl_sc import Population, PopulationCollector, make_actor

if __name__ == "__main__":
    pop = Population.from_factory(lambda: make_actor(11, 3), n=2)
    env = ParallelEnv(2, lambda: GymEnv("Hopper-v5"))
    with PopulationCollector(env, seed=0) as collector:
        result = collector.evaluate(pop, trials=1)  # 2 episodes, one per sub-env, in 2 processes
    env.close()  # the collector closes only the envs it builds
    print("frames", result.frames, flush=True)
"""


@pytest.mark.slow  # a script with two ParallelEnv workers, each importing torch: ~20-35 s
def test_the_documented_parallel_env_pattern_exits(tmp_path):
    # without env.close() the ParallelEnv's workers keep the script from ever exiting
    script = tmp_path / "parallel_pattern.py"
    script.write_text(PARALLEL_PATTERN)
    done = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=240, check=False
    )
    assert done.returncode == 0 and done.stdout.startswith("frames "), done.stdout + done.stderr[-2000:]
