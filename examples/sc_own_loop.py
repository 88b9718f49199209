"""SC in your own loop: IndividualControl as a transform, no torchrl_sc trainer.

The loop is yours (here: ERL's GA on the population, DDPG on the buffer); SC only needs the
critic, the replay buffer and a population TensorDict. Run with

    python examples/sc_own_loop.py        # a few generations on Hopper-v5, about a minute
"""

import torch
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sc import (
    CriticFitness,
    DDPGAgent,
    ERLGeneticAlgorithm,
    IndividualControl,
    Population,
    PopulationCollector,
    make_actor,
    population_td,
)
from torchrl_sc.collectors.noise import OUNoise

torch.manual_seed(0)
torch.set_num_threads(1)  # small networks: one thread is fastest
N, OBS, ACT = 6, 11, 3
pop = Population.from_factory(lambda: make_actor(OBS, ACT), N)
agent = DDPGAgent(OBS, ACT)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(100_000), batch_size=128)
collector = PopulationCollector("Hopper-v5", seed=0)
ga = ERLGeneticAlgorithm(0.3)
ic = IndividualControl(
    alpha=1.0,
    sigma=0.01,
    critic_fitness=CriticFitness(agent.critic, buffer, k=5_000),
    actor=pop,
    rl_actor=agent.actor,
    min_real_buffer=500,
)

elite = None  # the best actor of the latest real evaluation
for generation in range(6):
    if elite is not None and ic.warm():
        # Alg. 3: candidates around the RL actor, surrogate preselection, the elite kept
        td = ic(population_td(pop), elite=elite)  # a TensorDict module: population in, preselected out
        pop = pop.with_params(td["params"])
        print(
            f"  preselected: surrogate fitness {td['surrogate_fitness'].numpy().round(2)}, "
            f"{int(td['candidate'].sum())} of {len(ic.last_preselection.candidates)} candidates kept"
        )
    res = collector.evaluate(pop, trials=1)  # real fitness of the n individuals
    elite = pop[[int(res.fitness.argmax())]]
    buffer.extend(res.transitions)
    explore = collector.rollout(agent.actor, 1, noise=OUNoise(ACT))
    buffer.extend(explore.transitions)
    ga.step(pop, res.fitness)  # the GA, unchanged
    for _ in range(res.frames + explore.frames):  # ERL: one update per frame
        agent.update(buffer.sample())
    print(f"generation {generation}: best real fitness {float(res.fitness.max()):.1f}, buffer {len(buffer)}")
