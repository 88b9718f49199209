"""A user's plain TorchRL Trainer, built from TorchRL's own parts (Collector, DDPGLoss,
TensorDictReplayBuffer, ReplayBufferTrainer, SoftUpdate), becomes ERL / SERL-G / SERL-I by
registering torchrl_sc's hooks: no library collector, no attribute patching."""

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators
from torchrl.trainers import DefaultOptimizationStepper, ReplayBufferTrainer, Trainer

from torchrl_sc import (
    CriticFitness,
    EpisodeFitness,
    ERLGeneticAlgorithm,
    EvolutionHook,
    GenerationControl,
    IndividualControl,
    Population,
    PopulationCollector,
    RankHook,
    RLSyncHook,
    make_actor,
    make_critic,
)

FRAMES, N = 2_500, 4


def _plain_trainer():
    env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
    actor, critic = make_actor(11, 3), make_critic(11, 3)
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
    explore = TensorDictSequential(actor, AdditiveGaussianModule(spec=env.action_spec, sigma_init=0.1, sigma_end=0.1))
    collector = Collector(env, explore, frames_per_batch=100, total_frames=-1, auto_register_policy_transforms=True)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000))
    trainer = Trainer(
        collector=collector,
        total_frames=FRAMES,
        frame_skip=1,
        optim_steps_per_batch=8,
        loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), lr=1e-3),
        optimization_stepper=DefaultOptimizationStepper(),
        replay_buffer=buffer,
        progress_bar=False,
    )
    trainer.register_op("post_optim", SoftUpdate(loss, tau=0.005).step)
    return trainer, actor, critic, buffer


def _hybrid(control_cls=None):
    trainer, actor, critic, buffer = _plain_trainer()
    pop = Population.from_factory(lambda: make_actor(11, 3), N)
    # 1. the ranking: TensorDictSequential(control?, EpisodeFitness) over the population,
    #    registered before the replay buffer's extend so the population's transitions are stored
    ranking = RankHook(pop, EpisodeFitness(PopulationCollector("Hopper-v5", seed=0), pop))
    ranking.register(trainer)
    rb = ReplayBufferTrainer(buffer, batch_size=32)
    trainer.register_op("batch_process", rb.extend)
    trainer.register_op("process_optim_batch", rb.sample)
    # 2. evolution on the ranked population, 3. the RL actor into it after real evaluations
    EvolutionHook(pop, ERLGeneticAlgorithm(0.3)).register(trainer)
    sync = RLSyncHook(pop, actor, period=1)
    sync.register(trainer)
    # 3. SC
    control = None
    if control_cls is not None:
        kw = {"rl_actor": actor} if control_cls is IndividualControl else {"x": 0.7}
        control = control_cls(critic_fitness=CriticFitness(critic, buffer, k=500), min_real_buffer=300, seed=0, **kw)
        control.register(trainer)
    return trainer, ranking, pop, buffer, control, sync


def test_a_plain_trainer_becomes_erl():
    trainer, ranking, pop, buffer, _, sync = _hybrid()
    trainer.train()
    assert ranking.generation >= 2 and trainer._modules["evolution"].result is not None
    # every frame counted once: the RL actor's (TorchRL's collector) and the population's
    assert trainer.collected_frames == len(buffer) >= FRAMES
    assert trainer.collected_frames > 100 * ranking.generation  # the population's frames are in
    assert ranking.record.champion is not None and ranking.record.generation >= 1
    assert sync.num_syncs >= 1 and len(pop) == N


@pytest.mark.parametrize("control_cls", [GenerationControl, IndividualControl])
def test_a_plain_trainer_becomes_serl(control_cls):
    trainer, ranking, pop, buffer, control, _ = _hybrid(control_cls)
    trainer.train()
    assert trainer.collected_frames == len(buffer)
    if control_cls is GenerationControl:
        assert control.surrogate_generations >= 1 and control.real_generations >= 1
    else:
        assert control.preselections >= 1 and control.surrogate_generations == 0
    assert ranking.control is control and ranking.rank[0] is control and control.record is ranking.record
    assert len(pop) == N


def test_hooks_that_cannot_work_raise_at_register():
    trainer, actor, critic, buffer = _plain_trainer()
    pop = Population.from_factory(lambda: make_actor(11, 3), N)
    ga = ERLGeneticAlgorithm(0.3)
    with pytest.raises(TypeError, match="register a RankHook"):
        EvolutionHook(pop, ga).register(trainer)  # TorchRL's collector does not rank it
    with pytest.raises(TypeError, match="register the RankHook and the EvolutionHook first"):
        RLSyncHook(pop, actor, period=1).register(trainer)
    with pytest.raises(TypeError, match="nothing on this trainer ranks a population"):
        GenerationControl(critic_fitness=CriticFitness(critic, buffer)).register(trainer)
    rb = ReplayBufferTrainer(buffer, batch_size=32)
    trainer.register_op("batch_process", rb.extend)
    with pytest.raises(RuntimeError, match="before the replay buffer's extend"):
        RankHook(pop, EpisodeFitness(PopulationCollector("Hopper-v5"), pop)).register(trainer)
    trainer2, *_ = _plain_trainer()
    trainer2.replay_buffer = None
    RankHook(pop, EpisodeFitness(PopulationCollector("Hopper-v5"), pop)).register(trainer2)
    with pytest.raises(RuntimeError, match="already ranks a population"):
        RankHook(pop, EpisodeFitness(PopulationCollector("Hopper-v5"), pop)).register(trainer2)
    with pytest.raises(ValueError, match="ranks another population"):
        EvolutionHook(Population.from_factory(lambda: make_actor(11, 3), N), ga).register(trainer2)
    with pytest.raises(TypeError, match=r"needs an RL agent .* and a replay buffer"):
        IndividualControl(rl_actor=actor).register(trainer2)


def _with_evolution():
    trainer, actor, critic, buffer = _plain_trainer()
    pop = Population.from_factory(lambda: make_actor(11, 3), N)
    RankHook(pop, EpisodeFitness(PopulationCollector("Hopper-v5", seed=0), pop)).register(trainer)
    EvolutionHook(pop, ERLGeneticAlgorithm(0.3)).register(trainer)
    return trainer, actor, critic, buffer


def test_individual_control_without_an_rl_actor_raises_at_register():
    # a plain TorchRL trainer has no trainer.agent: IC would never preselect (0 preselections, no warning)
    trainer, _actor, critic, buffer = _with_evolution()
    with pytest.raises(TypeError, match=r"^IndividualControl.register: candidates='rl' .* give rl_actor=") as err:
        IndividualControl(critic_fitness=CriticFitness(critic, buffer)).register(trainer)
    assert "\n" not in str(err.value)
    IndividualControl(critic_fitness=CriticFitness(critic, buffer), candidates="best").register(
        trainer
    )  # no RL actor needed


def test_an_rl_actor_of_another_architecture_raises_at_register():
    trainer, _actor, critic, buffer = _with_evolution()
    other = make_actor(11, 3, hidden=(32, 32))
    with pytest.raises(ValueError, match=r"^IndividualControl.register: rl_actor: .*architecture") as err:
        IndividualControl(critic_fitness=CriticFitness(critic, buffer), rl_actor=other).register(trainer)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"rl_actor: .*architecture"):
        IndividualControl(critic_fitness=CriticFitness(critic, buffer), rl_actor=make_actor(11, 2)).register(trainer)


def test_a_control_without_a_seed_follows_torchs_seed_on_a_plain_trainer():
    # a plain TorchRL Trainer has no seed: the control takes torch.initial_seed() (+ 11) at register
    draws = []
    for seed in (5, 5, 6):
        trainer, _actor, critic, buffer = _with_evolution()
        torch.manual_seed(seed)
        control = GenerationControl(critic_fitness=CriticFitness(critic, buffer))
        control.register(trainer)
        draws.append((control.seed, float(control.rng.random()), torch.rand(2, generator=control.generator).tolist()))
    assert draws[0] == draws[1] != draws[2]
    assert [d[0] for d in draws] == [16, 16, 17]
