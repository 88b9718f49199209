"""A run draws from its own generators, never from torch's (or NumPy's) global RNG: building
and training a library trainer leaves the global RNGs as they were, and draws from them in
between (another trainer, the user's code) do not change the run's numbers. The numbers
fixtures (``test_numbers_fixed.py``) show that the run's own stream is the one the global
RNG gave before: every seeded run kept its files byte for byte."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests._helpers import TINY_RUN
from torchrl_sc import DDPGAgent, TD3Agent
from torchrl_sc.checkpoint import CompactReplayBuffer
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.devices import TorchRNG, drawing_from
from torchrl_sc.population import Population, make_actor
from torchrl_sc.trainers.build import make_trainer
from torchrl_sc.trainers.checkpointing import trainer_components


def _train(algo: str, backend: str, *, disturb: bool) -> torch.Tensor:
    """Every parameter of a tiny seeded run after training, flattened; ``disturb``: the
    global RNGs are reseeded after the build and drawn from after every update."""
    cfg = parse_overrides([*TINY_RUN, f"algo={algo}", "frames=700", f"backend={backend}", "seed=4"]).validate()
    trainer = make_trainer(cfg)
    if disturb:
        torch.manual_seed(99)
        np.random.seed(99)

        def draw() -> None:
            torch.rand(13)
            np.random.rand(3)

        trainer.register_op("post_optim", draw)
    trainer.train()
    assert trainer.updates_done > 0, "the run must make updates for the test to mean anything"
    parts = [trainer.population.flat().flatten()] if trainer.population is not None else []
    parts += [p.detach().flatten() for p in trainer.agent.loss.parameters()]
    return torch.cat(parts)


@pytest.mark.parametrize(
    ("algo", "backend"),
    [
        ("serl-g", "fast"),
        ("cemrl", "fast"),
        ("td3", "core"),
        pytest.param("erl", "core", marks=pytest.mark.slow),
        pytest.param("scemrl-i", "core", marks=pytest.mark.slow),
    ],
)
def test_draws_from_the_global_rngs_do_not_change_a_run(algo, backend):
    # DDPG and TD3 (its target noise), sampling, initial weights, both backends; on the old
    # code (global RNG seeded by make_trainer) the disturbed run differed
    assert torch.equal(_train(algo, backend, disturb=False), _train(algo, backend, disturb=True))


def test_building_and_training_leave_the_global_rngs_as_they_were():
    torch.manual_seed(7)
    np.random.seed(7)
    torch_before, numpy_before = torch.get_rng_state(), np.random.get_state()[1].copy()
    cfg = parse_overrides([*TINY_RUN, "algo=scemrl-g", "frames=500", "seed=1"]).validate()
    trainer = make_trainer(cfg)
    trainer.train()
    assert trainer.updates_done > 0
    assert torch.equal(torch.get_rng_state(), torch_before)
    assert np.array_equal(np.random.get_state()[1], numpy_before)


def test_the_trainer_checkpoints_its_own_stream_and_the_buffer_keeps_it():
    cfg = parse_overrides([*TINY_RUN, "algo=cemrl", "frames=300", "seed=2"]).validate()
    trainer = make_trainer(cfg)
    rng = trainer.rng
    assert trainer_components(trainer)["rng"] is rng
    assert trainer.replay_buffer._rng is rng.device_generator  # TorchRL's sampler draws from it
    assert trainer.agent.stepper.generator is rng.device_generator  # TD3's target noise
    assert trainer.cem_actor_steps.generator is rng.cpu


def test_a_compact_buffer_restores_its_generator_in_place():
    g = torch.Generator().manual_seed(0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(50), generator=g)
    rb.extend(TensorDict(x=torch.arange(30.0), batch_size=[30]))
    state = CompactReplayBuffer(rb).state_dict()
    want = rb.sample(batch_size=8)["x"]
    fresh = TensorDictReplayBuffer(storage=LazyTensorStorage(50), generator=g)  # a resumed run's
    torch.rand(5, generator=g)  # the shared generator moves on
    CompactReplayBuffer(fresh).load_state_dict(state)
    assert fresh._rng is g  # the same object: what else holds it follows
    assert torch.equal(fresh.sample(batch_size=8)["x"], want)


def test_drawing_from_advances_the_generator_as_the_global_rng_would_and_restores_it():
    g = torch.Generator().manual_seed(3)
    torch.manual_seed(11)
    saved = torch.get_rng_state()
    with drawing_from(g):
        a = torch.rand(4)
    after_block = torch.rand(2, generator=g)
    assert torch.equal(torch.get_rng_state(), saved)
    torch.manual_seed(3)
    assert torch.equal(a, torch.rand(4)) and torch.equal(after_block, torch.rand(2))
    saved = torch.get_rng_state()
    with pytest.raises(ZeroDivisionError), drawing_from(g):
        torch.rand(1)
        raise ZeroDivisionError
    assert torch.equal(torch.get_rng_state(), saved)  # restored on the way out of an error too


def test_parts_built_with_a_generator_are_reproducible_and_leave_the_global_rng():
    torch.manual_seed(0)
    saved = torch.get_rng_state()
    a = DDPGAgent(5, 2, generator=torch.Generator().manual_seed(8), backend="core")
    b = TD3Agent(5, 2, generator=torch.Generator().manual_seed(8), backend="core")
    pop = Population.from_factory(lambda: make_actor(5, 2), 3, generator=torch.Generator().manual_seed(8))
    assert torch.equal(torch.get_rng_state(), saved)
    a2 = DDPGAgent(5, 2, generator=torch.Generator().manual_seed(8), backend="core")
    b2 = TD3Agent(5, 2, generator=torch.Generator().manual_seed(8), backend="core")
    for x, y in ((a, a2), (b, b2)):
        for p, q in zip(x.loss.parameters(), y.loss.parameters(), strict=True):
            assert torch.equal(p, q)
    assert torch.equal(
        pop.flat(),
        Population.from_factory(lambda: make_actor(5, 2), 3, generator=torch.Generator().manual_seed(8)).flat(),
    )
    assert not torch.equal(pop.flat()[0], pop.flat()[1])  # individuals drawn one after another


def test_bad_generators_are_refused_by_name():
    with pytest.raises(ValueError, match=r"^generator: must be a CPU torch\.Generator"):
        DDPGAgent(5, 2, generator=np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^generator: must be a CPU torch\.Generator"):
        TD3Agent(5, 2, generator=0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^generator: must be a CPU torch\.Generator"):
        Population.from_factory(lambda: make_actor(5, 2), 2, generator="seed")  # type: ignore[arg-type]


def test_torch_rng_state_round_trip_and_device_mismatch():
    rng = TorchRNG(5)
    state = rng.state_dict()
    a = torch.rand(3, generator=rng.cpu)
    rng.load_state_dict(state)
    assert torch.equal(a, torch.rand(3, generator=rng.cpu))
    with pytest.raises(ValueError, match="another kind of device"):
        rng.load_state_dict({**state, "device": state["cpu"]})
