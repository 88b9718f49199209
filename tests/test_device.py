"""Issue 14, item 5: every tensor a trainer builds lives on the configured device (the envs
stay on the CPU, one observation / action transfer per env step).

Parametrised over the devices this machine has: ``cpu`` always, ``cuda`` (marked ``gpu``)
where ``torch.cuda.is_available()``.
"""

import pytest
import torch
from tensordict import TensorDictBase

from torchrl_sc import ConfigError, Population, PopulationCollector, SepCEM, TrainConfig, make_actor, make_trainer
from torchrl_sc.devices import rand, randint, randn, randperm, resolve_device
from torchrl_sc.evolution.operators import crossover_rows, ssne_mutate
from torchrl_sc.memory import GeneticMemory

DEVICES = [
    "cpu",
    pytest.param(
        "cuda",
        marks=[
            pytest.mark.gpu,
            pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
            # the fast backend's CPU-only paths say once that they fall back (by design)
            pytest.mark.filterwarnings(r"ignore:torchrl_sc\.fast. .*CPU only:RuntimeWarning"),
        ],
    ),
]

# a few hundred frames: the surrogate warms up (min_real_buffer), updates and evolution run
# (a tenth of an update per frame: the optimisers get state, the test stays fast)
TINY = dict(
    env="Hopper-v5",
    frames=300,
    updates_per_frame=0.1,
    pop_size=4,
    trials=1,
    batch_size=16,
    buffer_size=2_000,
    learning_starts=50,
    test_episodes=1,
    progress_bar=False,
    logger="none",
    sc=dict(min_real_buffer=20, k=200),
    pderl=dict(memory=64, distill_epochs=1, distill_batch=8, mutation_batch=8),
)


def _config(algo: str, device: str) -> TrainConfig:
    from torchrl_sc.configs.options import PDERLConfig, SCConfig

    opts = dict(TINY)
    opts["sc"] = SCConfig(**opts["sc"])
    opts["pderl"] = PDERLConfig(**opts["pderl"])
    return TrainConfig(algo=algo, device=device, **opts)


def _same(device: torch.device, expected: torch.device) -> bool:
    return device.type == expected.type and (expected.index is None or device.index in (None, expected.index))


def _tensors(obj) -> list[torch.Tensor]:
    """Every tensor in a (nested) state: TensorDicts, dicts, lists, tensors."""
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, TensorDictBase):
        return list(obj.values(True, True))
    if isinstance(obj, dict):
        return [t for v in obj.values() for t in _tensors(v)]
    if isinstance(obj, (list, tuple)):
        return [t for v in obj for t in _tensors(v)]
    return []


def _assert_on(what: str, tensors, device: torch.device) -> None:
    tensors = list(tensors)
    assert tensors, f"{what}: nothing to check"
    wrong = {str(t.device) for t in tensors if not _same(t.device, device)}
    assert not wrong, f"{what}: tensors on {wrong}, expected {device}"


def _assert_trainer_on(trainer, device: torch.device) -> None:
    if trainer.population is not None:
        _assert_on("population", trainer.population.params.values(True, True), device)
        evolution = trainer.evolution.algorithm
        assert _same(evolution.generator.device, device)
        if isinstance(evolution, SepCEM):
            _assert_on("sep-CEM", [evolution.mu, evolution.cov, evolution.weights, evolution.sample(2)], device)
        if trainer.population.memory is not None:
            _assert_on("genetic memory", [trainer.population.memory.states, trainer.population.memory.count], device)
    agent = trainer.agent
    if agent is not None:
        _assert_on("agent loss", list(agent.loss.parameters()) + list(agent.loss.buffers()), device)
        _assert_on("agent actor", agent.actor.parameters(), device)
        assert agent.critic_optim.state, "no critic optimiser state (no update ran)"
        # CEM-RL's actor steps use their own Adam over the gradient actors: its agent's
        # actor optimiser may never step
        for name in ("actor_optim", "critic_optim"):
            states = _tensors(list(getattr(agent, name).state.values()))
            if states:
                _assert_on(name, states, device)
        storage = trainer.replay_buffer.storage
        assert len(trainer.replay_buffer) > 0
        _assert_on("replay buffer", storage._storage.values(True, True), device)
        assert _same(trainer.replay_buffer.sample(batch_size=4).get("observation").device, device)
    control = trainer.control
    if control is not None:
        assert _same(control.generator.device, device)
        _assert_on("evaluation memory", [control.critic_fitness.evaluation_memory()], device)
        assert control.critic_fitness.evaluate(trainer.population).device.type == "cpu"  # host-side ranking
    assert _same(trainer.collector.collector.device, device)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("algo", ["erl", "serl-g", "serl-i", "pderl", "cemrl", "scemrl-i"])
def test_every_tensor_on_the_device(algo, device):
    trainer = make_trainer(_config(algo, device))
    trainer.train()
    assert trainer.collected_frames >= TINY["frames"]
    assert trainer.updates_done > 0
    if "-" in algo:  # the surrogate was used at least once (it warmed up)
        assert trainer.control.surrogate_calls > 0
    _assert_trainer_on(trainer, resolve_device(device))


def test_config_device_validation():
    assert TrainConfig(device="cpu").validate().device == "cpu"
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert TrainConfig(device="auto").validate().resolved().device == expected
    assert TrainConfig(device="auto").torch_device == torch.device(expected)
    for bad in ("gpu", "cuda:", "cuda:x", "CPU", "", 0, None, "mps"):
        with pytest.raises(ConfigError, match=r"^device: must be cpu, cuda, cuda:N or auto, got ") as err:
            TrainConfig(device=bad).validate()
        assert "\n" not in str(err.value)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error where CUDA is missing")
@pytest.mark.parametrize("device", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_cuda_is_a_config_error(device, tmp_path):
    from torchrl_sc.cli import main

    with pytest.raises(ConfigError, match=r"^device: 'cuda.*' asked for, but CUDA is not available here"):
        TrainConfig(device=device).validate()
    # the CLI: exit code 2, one line, nothing written
    assert main(["train", f"device={device}", f"log_dir={tmp_path / 'runs'}"]) == 2
    assert not (tmp_path / "runs").exists()


def test_help_lists_the_device_option():
    assert any(line.strip().startswith("device=cpu") and "cuda:N" in line for line in TrainConfig.help_lines())


@pytest.mark.parametrize("device", DEVICES)
def test_draws_follow_the_generator_and_land_on_the_device(device):
    dev = resolve_device(device)
    for gen_device in {"cpu", device}:
        g = torch.Generator(device=gen_device).manual_seed(0)
        for out in (
            rand(3, generator=g, device=dev),
            randn((2, 3), generator=g, device=dev),
            randint(5, (4,), generator=g, device=dev),
            randperm(4, generator=g, device=dev),
        ):
            assert _same(out.device, dev)
    # CPU generator, CPU output: the plain torch draws
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(randint(7, (5,), generator=g1, device="cpu"), torch.randint(7, (5,), generator=g2))


@pytest.mark.parametrize("device", DEVICES)
def test_operators_with_a_cpu_generator_on_any_device(device):
    """The public operators follow the tensors they are given, whatever the generator."""
    dev = resolve_device(device)
    pop = Population.from_factory(lambda: make_actor(5, 2), 4, device=dev)
    before = pop.flat()
    g = torch.Generator().manual_seed(0)
    ssne_mutate(pop.params, torch.ones(4, dtype=torch.bool), generator=g)
    a, b = pop.params[[0, 1]].clone(), pop.params[[2, 3]].clone()
    crossover_rows(a, b, generator=g)
    assert not torch.equal(pop.flat(), before)
    _assert_on("mutated population", pop.params.values(True, True), dev)
    cem = SepCEM(pop.flat()[0].cpu(), population_size=4, generator=g, device=dev)
    _assert_on("sep-CEM samples", [cem.ask(4), cem.mu], dev)
    mem = GeneticMemory(2, 8, 5, device=dev)
    mem.push(torch.tensor([0, 1, 0]), torch.randn(3, 5))  # CPU states from the env
    _assert_on("genetic memory", [mem.states, mem.sample(torch.tensor([0, 1]), 2, generator=g)], dev)


class _CountingPolicy:
    """An actor as a callable, counting its calls and where its inputs come from."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.calls = 0
        self.net = make_actor(11, 3).module.to(device)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        assert _same(obs.device, self.device)
        self.calls += 1
        return self.net(obs)


@pytest.mark.parametrize("device", DEVICES)
def test_one_transfer_per_env_step(device, monkeypatch):
    dev = resolve_device(device)
    collector = PopulationCollector("Hopper-v5", seed=0, device=dev)
    policy = _CountingPolicy(dev)
    moves = {"to": 0}
    original = torch.Tensor.to

    def counting_to(self, *args, **kwargs):
        target = args[0] if args else kwargs.get("device")
        if isinstance(target, (str, torch.device)) and torch.device(target).type != "cpu":
            moves["to"] += 1
        return original(self, *args, **kwargs)

    monkeypatch.setattr(torch.Tensor, "to", counting_to)
    res = collector.rollout(policy, 1)
    monkeypatch.undo()
    steps = int(res.lengths.sum())
    assert policy.calls == steps  # one batched policy call per env step
    assert moves["to"] == (steps if dev.type != "cpu" else 0)  # the observations, once per step
