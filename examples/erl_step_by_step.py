"""Build an ERL trainer from torchrl_sc's parts, hook by hook.

This is what ``make_erl_trainer`` does, written out so that a TorchRL user can see where
each piece plugs into TorchRL's ``Trainer`` and swap any of them. Run it with

    python examples/erl_step_by_step.py            # ~3k frames on Hopper-v5, a minute or two
"""

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.trainers import ReplayBufferTrainer

from torchrl_sc import (
    DDPGAgent,
    ERLGeneticAlgorithm,
    EvolutionHook,
    GenerationCollector,
    GenerationLogHook,
    GenerationState,
    HybridTrainer,
    OUNoise,
    Population,
    PopulationCollector,
    RLSyncHook,
    TestEpisodesHook,
    env_preset,
    make_actor,
)

ENV, FRAMES, SEED, N = "Hopper-v5", 3_000, 0, 10
torch.manual_seed(SEED)
preset = env_preset(ENV)  # Table 3: elite fraction, trials, sync period
obs_dim, act_dim = 11, 3

# 1. the population: n actors as one stacked-parameter TensorDict
population = Population.from_factory(lambda: make_actor(obs_dim, act_dim), N)

# 2. the RL agent (DDPG from torchrl.objectives) and its replay buffer
agent = DDPGAgent(obs_dim, act_dim)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000_000), batch_size=128)

# 3. the data source: one iteration = population evaluation + one noisy RL episode
state = GenerationState()
collector = GenerationCollector(
    state,
    PopulationCollector(ENV, seed=SEED),
    population=population,
    trials=preset.trials,
    rl_actor=agent.actor,
    noise=OUNoise(act_dim),
)

# 4. TorchRL's Trainer (updates per generation = frames of the generation)
trainer = HybridTrainer(
    collector=collector,
    total_frames=FRAMES,
    state=state,
    loss_module=agent.loss,
    optimization_stepper=agent.stepper,
    replay_buffer=buffer,
    learning_starts=5 * 128,
)

# 5. hooks: buffer, GA, target nets, RL -> population sync, tests, logging
rb = ReplayBufferTrainer(buffer, batch_size=128)
trainer.register_op("batch_process", rb.extend)
trainer.register_op("process_optim_batch", rb.sample)
trainer.register_op("post_optim", agent.target_updater.step)
EvolutionHook(state, population, ERLGeneticAlgorithm(N, preset.elite_fraction)).register(trainer)
RLSyncHook(state, population, agent.actor, preset.sync_period).register(trainer)
tests = TestEpisodesHook(state, PopulationCollector(ENV, seed=SEED + 1), rl_actor=agent.actor)
tests.register(trainer)
GenerationLogHook(state, test_hook=tests).register(trainer)

trainer.train()
print(f"generations {state.generation}, frames {trainer.collected_frames}, "
      f"best champion test return {tests.best_champion_return:.1f}")
