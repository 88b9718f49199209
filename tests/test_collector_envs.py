"""PopulationCollector on TorchRL's batched envs (real MuJoCo / classic-control envs)."""

import multiprocessing as mp
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import (
    EnvBase,
    GymEnv,
    GymWrapper,
    ObservationNorm,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)

from torchrl_sc import Population, PopulationCollector, make_actor
from torchrl_sc.envs.batched import BatchedGymEnv

HOPPER = partial(GymEnv, "Hopper-v5")


@pytest.fixture
def fork():
    """torchrl sets the 'spawn' start method; GymEnv(num_envs=n)'s AsyncVectorEnv would
    then re-import torch in every worker (~8 s each here). Forked workers start at once."""
    old = mp.get_start_method(allow_none=True)
    mp.set_start_method("fork", force=True)
    yield
    mp.set_start_method(old, force=True)


def _sync_vector(num_envs: int, mode: str, **kwargs):
    return GymWrapper(
        gym.vector.SyncVectorEnv(
            [lambda: gym.make("Hopper-v5", **kwargs)] * num_envs, autoreset_mode=gym.vector.AutoresetMode[mode]
        )
    )


# name -> (factory num_envs -> env, kwargs of the gymnasium env that gives the same episodes)
BACKENDS = {
    "SerialEnv": (lambda b: SerialEnv(b, HOPPER), {}),
    "ParallelEnv": (lambda b: ParallelEnv(b, HOPPER, mp_start_method="fork"), {}),
    "GymEnv(num_envs)": (lambda b: GymEnv("Hopper-v5", num_envs=b), {}),
    "vector env, autoreset disabled": (lambda b: _sync_vector(b, "DISABLED"), {}),
    # a TorchRL transform that truncates episodes ends them like gymnasium's TimeLimit
    "ParallelEnv + StepCounter": (
        lambda b: TransformedEnv(ParallelEnv(b, HOPPER, mp_start_method="fork"), StepCounter(max_steps=15)),
        {"max_episode_steps": 15},
    ),
    "GymEnv(num_envs) + StepCounter": (
        lambda b: GymEnv("Hopper-v5", num_envs=b).append_transform(StepCounter(max_steps=15)),
        {"max_episode_steps": 15},
    ),
}


def _same_result(a, b):
    keys = set(a.transitions.keys(True, True))
    return (
        torch.equal(a.returns, b.returns)
        and torch.equal(a.lengths, b.lengths)
        and torch.equal(a.seeds, b.seeds)
        and keys == set(b.transitions.keys(True, True))
        and all(torch.equal(a.transitions[k], b.transitions[k]) for k in keys)
    )


def _gym_episode(net, seed, obs_scale=1.0, **make_kwargs):
    env = gym.make("Hopper-v5", **make_kwargs)
    obs, _ = env.reset(seed=int(seed))
    total, steps = 0.0, 0
    while True:
        with torch.no_grad():
            action = net(torch.as_tensor(obs * obs_scale, dtype=torch.float32)).numpy()
        obs, reward, terminated, truncated, _ = env.step(action)
        total, steps = total + float(np.float32(reward)), steps + 1
        if terminated or truncated:
            return total, steps


@pytest.mark.parametrize("backend", list(BACKENDS))
def test_every_backend_runs_the_seeded_episodes_of_the_default(backend, fork):
    """3 individuals x 2 trials on 4 sub-envs (slots reused): the same episodes, transitions
    (float32 observations: MuJoCo's are float64) and seeds as the in-process BatchedGymEnv;
    the same collector seed on the used env repeats them; a seed replays in gymnasium."""
    factory, gym_kwargs = BACKENDS[backend]
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    reference = PopulationCollector(
        lambda b: BatchedGymEnv("Hopper-v5", b, env_fn=lambda i: gym.make(i, **gym_kwargs)), seed=3, num_envs=4
    ).evaluate(pop, trials=2)
    collector = PopulationCollector(factory, seed=3, num_envs=4)
    state = collector.state_dict()
    res = collector.evaluate(pop, trials=2)
    assert res.transitions["observation"].dtype == torch.float32
    assert _same_result(res, reference)
    collector.load_state_dict(state)
    assert _same_result(collector.evaluate(pop, trials=2), res)  # same seeds, same episodes
    assert not torch.equal(collector.evaluate(pop, trials=2).seeds, res.seeds)
    total, steps = _gym_episode(pop.individual(2).module, res.seeds[2, 1], **gym_kwargs)
    assert steps == int(res.lengths[2, 1]) and abs(total - float(res.returns[2, 1])) < 1e-6 * max(1.0, abs(total))
    collector.shutdown()


def test_observation_norm_is_what_the_policy_sees():
    pop = Population.from_factory(lambda: make_actor(11, 3), 2)
    env = TransformedEnv(SerialEnv(2, HOPPER), ObservationNorm(loc=0.0, scale=0.5, in_keys=["observation"]))
    res = PopulationCollector(env, seed=1).evaluate(pop, trials=1)
    for i in range(2):
        total, steps = _gym_episode(pop.individual(i).module, res.seeds[i, 0], obs_scale=0.5)
        assert steps == int(res.lengths[i, 0]) and abs(total - float(res.returns[i, 0])) < 1e-6 * max(1.0, abs(total))
    first = gym.make("Hopper-v5").reset(seed=int(res.seeds[0, 0]))[0]
    torch.testing.assert_close(res.transitions["observation"][0], torch.as_tensor(0.5 * first, dtype=torch.float32))


class _Recorder(gym.Wrapper):
    """Records the actions the gymnasium env receives."""

    def __init__(self, env: gym.Env, log: list) -> None:
        super().__init__(env)
        self.log = log

    def step(self, action):
        self.log.append(np.array(action, dtype=np.float32, copy=True))
        return super().step(action)


@pytest.mark.parametrize("torchrl_path", [False, True])
def test_actions_are_mapped_onto_the_env_bounds(torchrl_path):
    """Pendulum's bounds are [-2, 2]: the actor's [-1, 1] is scaled onto them (the stored
    action stays the actor's); Hopper's are [-1, 1]: the env gets the actor's action as is."""
    for env_id, obs_dim, half in (("Pendulum-v1", 3, 2.0), ("Hopper-v5", 11, 1.0)):
        log: list = []

        def make(env_id=env_id, log=log):
            return _Recorder(gym.make(env_id), log)

        env = (
            SerialEnv(1, lambda: GymWrapper(make()))
            if torchrl_path
            else BatchedGymEnv(env_id, 1, env_fn=lambda i: make())
        )
        w = torch.randn(obs_dim, 1 if half == 2.0 else 3, generator=torch.Generator().manual_seed(0))
        out = PopulationCollector(env, seed=0).rollout(lambda obs, w=w: torch.tanh(5 * obs @ w), 1)
        stored = out.transitions["action"].numpy()
        sent = np.stack(log)
        assert np.abs(stored).max() <= 1.0
        assert np.array_equal(sent, half * stored)
        if half == 2.0:
            assert np.abs(sent).max() > 1.5  # beyond the actor's own range
            replay = gym.make(env_id)
            replay.reset(seed=int(out.seeds[0, 0]))
            total = sum(float(np.float32(replay.step(a)[1])) for a in sent)
            assert abs(total - float(out.returns[0, 0])) < 1e-4 * abs(total)
        env.close()


def test_an_env_instance_is_used_as_given_and_not_closed():
    env = SerialEnv(2, HOPPER)
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    collector = PopulationCollector(env, seed=2)
    res = collector.evaluate(pop, trials=1)  # 3 episodes in waves on the 2 sub-envs
    assert collector.env is env and res.lengths.min() > 0
    collector.shutdown()
    assert not env.is_closed
    with pytest.raises(ValueError, match="num_envs must match the env's batch size 2"):
        PopulationCollector(env, num_envs=3)
    env.close()


class _Unseedable(EnvBase):
    """A batched continuous-control env whose reset takes no per-sub-env seeds."""

    def __init__(self) -> None:
        super().__init__(batch_size=[2])
        self.observation_spec = Composite(observation=Unbounded((2, 3)), shape=(2,))
        self.action_spec = Bounded(-1.0, 1.0, (2, 1))
        self.reward_spec = Unbounded((2, 1))

    def _reset(self, tensordict=None, **kwargs):
        return TensorDict(observation=torch.zeros(2, 3), batch_size=[2])

    def _step(self, tensordict):
        done = torch.ones(2, 1, dtype=torch.bool)
        return TensorDict(observation=torch.zeros(2, 3), reward=torch.zeros(2, 1), done=done, batch_size=[2])

    def _set_seed(self, seed):
        pass


@pytest.mark.parametrize(
    "make_env,problem",
    [
        (lambda: GymEnv("Hopper-v5"), r"its batch size is \[\]"),
        (lambda: SerialEnv(2, lambda: GymEnv("CartPole-v1")), "action spec is a OneHot"),
        (lambda: SerialEnv(2, lambda: BatchedGymEnv("Hopper-v5", 2)), r"batch size is \[2, 2\]"),
        (lambda: _Unseedable(), "cannot seed the sub-envs of a _Unseedable one by one"),
        (lambda: _sync_vector(2, "SAME_STEP"), "autoreset_mode=AutoresetMode.SAME_STEP"),
    ],
)
def test_an_unusable_env_gets_one_clear_error_at_construction(make_env, problem):
    env = make_env()
    with pytest.raises(ValueError, match=problem) as err:
        PopulationCollector(env)
    assert "PopulationCollector needs a batched TorchRL env" in str(err.value) and "\n" not in str(err.value)
    if not env.is_closed:
        env.close()


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="only continuous"):
        PopulationCollector("CartPole-v1")
    with pytest.raises(TypeError, match="env must be a gymnasium id"):
        PopulationCollector(3.5)
    with pytest.raises(TypeError, match="env: got a int, not a TorchRL EnvBase; PopulationCollector needs"):
        PopulationCollector(lambda b: 42)
    with pytest.raises(ValueError, match="actor must live on the collector's device cpu, got meta"):
        PopulationCollector("Hopper-v5").rollout(make_actor(11, 3).to("meta"))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_the_policy_runs_on_the_collector_device():
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    on_gpu = Population(make_actor(11, 3), pop.params.to("cuda"))
    res = PopulationCollector("Hopper-v5", seed=4, device="cuda").evaluate(on_gpu, trials=1)
    cpu = PopulationCollector("Hopper-v5", seed=4).evaluate(pop, trials=1)
    assert res.transitions["observation"].device.type == res.transitions["action"].device.type == "cpu"
    assert torch.equal(res.seeds, cpu.seeds)
    # the first step of each episode: the same observation, the same action up to GPU rounding
    torch.testing.assert_close(res.transitions["action"][:3], cpu.transitions["action"][:3], atol=1e-5, rtol=1e-4)
    actor = pop.individual(0).to("cuda")
    assert PopulationCollector("Hopper-v5", seed=4, device="cuda").rollout(actor, 1).frames > 0
    with pytest.raises(ValueError, match="population must live on the collector's device cpu"):
        PopulationCollector("Hopper-v5").evaluate(on_gpu)
