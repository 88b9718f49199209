"""Your own TorchRL Trainer becomes ERL, SERL-G or SERL-I by registering three hooks.

Everything RL here is TorchRL's: the env, the Collector running the (noisy) RL actor,
DDPGLoss, the replay buffer and ReplayBufferTrainer, SoftUpdate and the optimisation
stepper. torchrl_sc adds the population: RankHook ranks it each generation with
TensorDictSequential(control?, EpisodeFitness) (real episodes on its own batched env),
EvolutionHook evolves the ranked population, RLSyncHook copies the RL actor into it, and a
control (GenerationControl: SERL-G, IndividualControl: SERL-I) joins the ranking so the
critic ranks or preselects it. The library's own trainers are these same hooks. Run with

    python examples/sc_in_a_torchrl_trainer.py            # SERL-G, 5k frames on Hopper-v5
    python examples/sc_in_a_torchrl_trainer.py --erl      # the same trainer without SC
    python examples/sc_in_a_torchrl_trainer.py --ic       # SERL-I
"""

import sys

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

ENV, FRAMES, N = "Hopper-v5", 5_000, 6
torch.manual_seed(0)
torch.set_num_threads(1)

# --- a plain TorchRL DDPG trainer
env = TransformedEnv(GymEnv(ENV), DoubleToFloat())
actor, critic = make_actor(11, 3), make_critic(11, 3)  # any TensorDict actor / critic on observation, action
loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
explore = TensorDictSequential(actor, AdditiveGaussianModule(spec=env.action_spec, sigma_init=0.1, sigma_end=0.1))
collector = Collector(env, explore, frames_per_batch=200, total_frames=-1, auto_register_policy_transforms=True)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000_000))
trainer = Trainer(
    collector=collector,
    total_frames=FRAMES,
    frame_skip=1,
    optim_steps_per_batch=64,
    loss_module=loss,
    optimizer=torch.optim.Adam(loss.parameters(), lr=1e-3),
    optimization_stepper=DefaultOptimizationStepper(),
    replay_buffer=buffer,
    progress_bar=False,
)
trainer.register_op("post_optim", SoftUpdate(loss, tau=0.005).step)

# --- the hybrid: four hooks
population = Population.from_factory(lambda: make_actor(11, 3), N)
# 1. rank the population each generation: TensorDictSequential(control?, EpisodeFitness) over
#    its TensorDict; before the buffer's extend, so its episodes are stored
ranking = RankHook(population, EpisodeFitness(PopulationCollector(ENV, seed=0), population))
ranking.register(trainer)
rb = ReplayBufferTrainer(buffer, batch_size=128)
trainer.register_op("batch_process", rb.extend)
trainer.register_op("process_optim_batch", rb.sample)
# 2. evolve the ranked population, 3. the RL actor into it after real evaluations
EvolutionHook(population, ERLGeneticAlgorithm(0.3)).register(trainer)
RLSyncHook(population, actor, period=1).register(trainer)
# 4. SC: the critic ranks the population (GC) or preselects it (IC)
surrogate = CriticFitness(critic, buffer, k=50_000)
control = None
if "--erl" not in sys.argv:
    if "--ic" in sys.argv:
        # a plain Trainer has no agent to take the RL actor from: IC's register raises without
        # rl_actor= (or with an actor that is not the population's architecture)
        control = IndividualControl(alpha=1.0, sigma=0.01, critic_fitness=surrogate, rl_actor=actor, seed=0)
    else:
        control = GenerationControl(x=0.6, critic_fitness=surrogate, seed=0)
    control.register(trainer)

trainer.train()
summary = f"generations {ranking.generation}, frames {trainer.collected_frames}, best real fitness {ranking.record.fitness:.1f}"
if control is not None:
    summary += f", surrogate generations {control.surrogate_generations}, last Spearman {control.last_spearman:.2f}"
print(summary)
