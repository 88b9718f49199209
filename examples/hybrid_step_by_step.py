"""Build a hybrid (ERL) trainer from torchrl_sc's parts, hook by hook, then attach SC.

This is what ``make_erl_trainer(control="individual")`` does, written out so that a
TorchRL user can see where each piece plugs into TorchRL's ``Trainer`` and swap any of
them. Run it with

    python examples/hybrid_step_by_step.py          # SERL-I, ~3k frames on Hopper-v5
    python examples/hybrid_step_by_step.py --erl    # the same trainer without SC
"""

import sys

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.trainers import ReplayBufferTrainer

from torchrl_sc import (
    DDPGAgent,
    EpisodeFitness,
    ERLGeneticAlgorithm,
    EvolutionHook,
    ExplorationHook,
    GenerationLogHook,
    HybridTrainer,
    IndividualControl,
    Population,
    PopulationCollector,
    RankHook,
    RLSyncHook,
    TestEpisodesHook,
    make_actor,
)
from torchrl_sc.collectors.noise import OUNoise
from torchrl_sc.configs.presets import env_preset
from torchrl_sc.trainers.collector import GenerationClock

ENV, FRAMES, SEED, N = "Hopper-v5", 3_000, 0, 10
torch.manual_seed(SEED)
torch.set_num_threads(1)  # small networks: one thread is fastest, and avoids oversubscription
preset = env_preset(ENV)  # Table 3: elite fraction, trials, sync period
obs_dim, act_dim = 11, 3

# 1. the population: n actors as one stacked-parameter TensorDict
population = Population.from_factory(lambda: make_actor(obs_dim, act_dim), N)

# 2. the RL agent (DDPG from torchrl.objectives) and its replay buffer
agent = DDPGAgent(obs_dim, act_dim)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000_000), batch_size=128)

# 3. the episodes of a generation run on one batched env; TorchRL's collector is a clock
episodes = PopulationCollector(ENV, seed=SEED)

# 4. TorchRL's Trainer (updates per generation = frames of the generation)
trainer = HybridTrainer(
    collector=GenerationClock(episodes),
    total_frames=FRAMES,
    loss_module=agent.loss,
    optimization_stepper=agent.stepper,
    replay_buffer=buffer,
    population=population,
    agent=agent,  # the control finds the critic and the RL actor here
    learning_starts=5 * 128,
)

# 5. hooks, in the order they run: the ranking (TensorDictSequential(control?, EpisodeFitness)
#    over the population TensorDict), the RL actor's noisy episode, the buffer, the GA on the
#    ranked population, target nets, RL -> population sync, tests, logging
RankHook(population, EpisodeFitness(episodes, population, trials=preset.trials)).register(trainer)
ExplorationHook(episodes, agent.actor, noise=OUNoise(act_dim)).register(trainer)
rb = ReplayBufferTrainer(buffer, batch_size=128)
trainer.register_op("batch_process", rb.extend)
trainer.register_op("process_optim_batch", rb.sample)
trainer.register_op("post_optim", agent.target_updater.step)
EvolutionHook(population, ERLGeneticAlgorithm(preset.elite_fraction)).register(trainer)
RLSyncHook(population, agent.actor, preset.sync_period).register(trainer)
tests = TestEpisodesHook(PopulationCollector(ENV, seed=SEED + 1), rl_actor=agent.actor)
tests.register(trainer)
GenerationLogHook(test_hook=tests).register(trainer)

# 6. SC: one call puts IC into the ranking and turns ERL into SERL-I (Alg. 3);
#    GenerationControl(x=0.6) gives SERL-G
if "--erl" not in sys.argv:
    IndividualControl(alpha=1.0, sigma=0.01, k=50_000).register(trainer)

trainer.train()
print(
    f"generations {trainer.generation}, frames {trainer.collected_frames}, "
    f"final score {tests.final_score:.1f} (mean of the last champion tests)"
)
