"""The fast backend (torchrl_sc.fast) against the core it replaces: the lean DDPG / TD3
steppers against the TorchRL losses (same outputs and parameters after N updates; the
thorough checks of the lean update are ``tests/test_lean.py``), the surrogate's kernel path
against the core's module path (fitness and ranking), the population's batched-matmul
forward against vmap, ``_math.tanh``, the critic description's refusals, and the one-time
fallback INFO lines. Skipped where ``torchrl_sc/fast/`` is deleted (CI's core step)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

fast = pytest.importorskip("torchrl_sc.fast")

from _helpers import logs_once, replay_batch

from torchrl_sc import DDPGAgent, TD3Agent
from torchrl_sc.agents.ddpg import make_critic
from torchrl_sc.fast._math import TANH_VIA_SIGMOID_MIN, tanh
from torchrl_sc.fast.kernel import MLPKernel
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.population import Population, make_actor


@pytest.fixture(autouse=True)
def _fast_on():
    from torchrl_sc.fast import _warn

    fast.enable(kernels=fast.kernels_enabled())  # conftest undoes it after each test
    _warn._SEEN.clear()  # each test sees its own one-time warnings


OBS, ACT = 11, 3


def _batch(n: int, seed: int) -> TensorDict:
    return replay_batch(n, OBS, ACT, seed=seed, done_rate=0.1)


def test_tanh_is_torch_tanh_on_both_sides_of_its_size_threshold():
    torch.manual_seed(4)
    big = torch.randn(TANH_VIA_SIGMOID_MIN // 64 + 1, 64) * 4
    small = big[:2]
    assert big.numel() >= TANH_VIA_SIGMOID_MIN > small.numel()
    torch.testing.assert_close(tanh(big), torch.tanh(big), rtol=0, atol=3e-7)
    assert torch.equal(tanh(small), torch.tanh(small))
    assert torch.equal(
        tanh(torch.tensor([-50.0, 50.0]).repeat(TANH_VIA_SIGMOID_MIN)).abs(), torch.ones(2 * TANH_VIA_SIGMOID_MIN)
    )
    z = big.clone().requires_grad_(True)  # with autograd: torch.tanh and its gradient
    tanh(z).sum().backward()
    torch.testing.assert_close(z.grad, 1 - torch.tanh(big) ** 2)


def test_kernel_refuses_unsupported_architectures():
    assert MLPKernel.from_module(nn.Sequential(nn.LayerNorm(3), nn.Linear(3, 4), nn.Linear(4, 1))) is None
    assert MLPKernel.from_module(nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4, elementwise_affine=False))) is None
    assert MLPKernel.from_module(nn.Sequential(nn.Linear(3, 4), nn.ELU(alpha=0.5), nn.Linear(4, 1))) is None
    assert MLPKernel.from_module(nn.Linear(3, 4)) is None


@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_lean_update_matches_the_torchrl_loss_update(kind):
    """The lean DDPG / TD3 stepper (a subclass of the core's) gives the TorchRL loss update's
    outputs and parameters over 30 updates (and 5 of TD3's critic-only steps) in float32."""
    torch.manual_seed(2)
    make = DDPGAgent if kind == "ddpg" else TD3Agent
    ref, lean = make(OBS, ACT, backend="core"), make(OBS, ACT, backend="fast")
    assert lean.stepper.fused and not ref.stepper.fused
    assert isinstance(lean.stepper, type(ref.stepper))  # a subclass of the core's stepper
    lean.load_state_dict(ref.state_dict())
    initial = {k: v.clone() for k, v in ref.loss.state_dict().items()}
    for i in range(30):
        batch = _batch(64, seed=i)
        torch.manual_seed(100 + i)  # TD3's target smoothing noise: same draws on both paths
        out_ref = ref.update(batch.clone())
        torch.manual_seed(100 + i)
        out_lean = lean.update(batch.clone())
        assert out_lean.keys() == out_ref.keys()
        for key in out_ref.keys():
            torch.testing.assert_close(out_lean[key], out_ref[key], rtol=1e-4, atol=1e-6)
    if kind == "td3":
        for i in range(5):  # CEM-RL's critic-only steps
            batch = _batch(64, seed=50 + i)
            torch.manual_seed(i)
            a = ref.critic_update(batch.clone())
            torch.manual_seed(i)
            b = lean.critic_update(batch.clone())
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
        assert lean.stepper.actor_updates == ref.stepper.actor_updates == 15
    sd_ref, sd_lean = ref.loss.state_dict(), lean.loss.state_dict()
    for key, value in sd_ref.items():
        # float rounding of near-zero gradients is amplified by Adam's normalisation: a few
        # elements differ by ~1e-6 after 30 steps at lr 1e-3
        torch.testing.assert_close(sd_lean[key], value, rtol=1e-4, atol=1e-5)
    # every actor, critic and target parameter moved (so the comparison is not vacuous)
    assert all(not torch.equal(sd_lean[key], value) for key, value in initial.items() if "weight" in key)


@pytest.mark.parametrize("twin", [False, True])
def test_critic_fitness_kernel_path_matches_the_module_path(twin):
    torch.manual_seed(5)
    pop = Population.from_factory(lambda: make_actor(OBS, ACT), 6)
    critic = TD3Agent(OBS, ACT).critics if twin else DDPGAgent(OBS, ACT).critic
    states = torch.randn(300, OBS)
    kernel = CriticFitness(critic, k=300, chunk_size=64, backend="fast")
    core = CriticFitness(critic, k=300, chunk_size=64, backend="core")
    fitness = kernel.evaluate(pop, states)
    expected = core.evaluate(pop, states)
    torch.testing.assert_close(fitness, expected, rtol=1e-5, atol=1e-6)
    assert torch.equal(fitness.argsort(), expected.argsort()) and spearman(fitness, expected) == 1.0
    # a hand computation for one actor: mean_s Q(s, pi(s)) (min over the twins)
    actions = pop(states, per_individual=False)[2]
    td = TensorDict(observation=states, action=actions, batch_size=[300])
    critics = critic if twin else [critic]
    q = torch.stack([c(td.clone()).get("state_action_value") for c in critics]).amin(0)
    torch.testing.assert_close(fitness[2], q.mean(), rtol=1e-5, atol=1e-6)


def test_uncovered_networks_log_once_and_run_the_core(caplog):
    class Odd(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(OBS, ACT)

        def forward(self, x):
            return self.lin(x).sin()

    with logs_once(caplog, "compile=True"):
        agent = DDPGAgent(OBS, ACT, compile=True)
    assert not agent.stepper.fused and agent.backend == "core"
    pop = Population.from_factory(Odd, 3)
    with logs_once(caplog, "torch.vmap"):
        out = pop(torch.randn(OBS))
        pop(torch.randn(OBS))  # once per process
    assert out.shape == (3, ACT) and pop.backend == "core"
    assert Population.from_factory(lambda: make_actor(OBS, ACT), 3).backend == "fast"
    from tensordict.nn import TensorDictModule

    odd_critic = TensorDictModule(
        lambda o, a: o.sum(-1, keepdim=True) + a.sum(-1, keepdim=True),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )
    actors = Population.from_factory(lambda: make_actor(OBS, ACT), 3)
    states = torch.randn(20, OBS)
    odd = CriticFitness(odd_critic, k=20)
    with logs_once(caplog, "module path"):
        got = odd.evaluate(actors, states)
    assert odd.backend == "core" and CriticFitness(make_critic(OBS, ACT), k=20).backend == "fast"
    torch.testing.assert_close(got, CriticFitness(odd_critic, k=20, backend="core").evaluate(actors, states))


@pytest.mark.parametrize("layer_norm", [True, False])
def test_batched_matmul_population_equals_vmap_forward_and_gradients(layer_norm):
    pop = Population.from_factory(lambda: make_actor(7, 2, layer_norm=layer_norm), 5)
    from torchrl_sc import backends

    for obs in (torch.randn(7), torch.randn(4, 7), torch.randn(5, 4, 7), torch.randn(5, 2, 3, 7)):
        got = pop(obs)
        backends.unregister("population")
        torch.testing.assert_close(got, pop(obs))
        fast.enable(kernels=fast.kernels_enabled())
    # gradients through Population.apply (used by distillation and CEM-RL actor steps)
    obs = torch.randn(5, 6, 7)
    grads = []
    for on in (True, False):
        if not on:
            backends.unregister("population")
        params = pop.params.clone().apply(lambda t: t.requires_grad_(True))
        pop.apply(params, obs).pow(2).sum().backward()
        grads.append(params.apply(lambda t: t.grad))
    for key in grads[0].keys(True, True):
        torch.testing.assert_close(grads[0].get(key), grads[1].get(key))


def test_lean_path_follows_a_replaced_value_estimator(caplog, monkeypatch):
    """A TD(0) estimator replaced after construction (new discount) is followed by the lean
    path; one it does not implement (TD(lambda)) sends the batch to the TorchRL loss, said
    once."""
    from torchrl.objectives import ValueEstimators

    torch.manual_seed(7)
    ref, lean = DDPGAgent(OBS, ACT, backend="core"), DDPGAgent(OBS, ACT)
    lean.load_state_dict(ref.state_dict())
    calls = []
    real = lean.loss.forward
    monkeypatch.setattr(lean.loss, "forward", lambda *a, **k: calls.append(1) or real(*a, **k))
    for agent in (ref, lean):  # a new discount after construction
        agent.loss.make_value_estimator(ValueEstimators.TD0, gamma=0.5)
    batch = _batch(32, seed=0)
    torch.testing.assert_close(lean.update(batch.clone())["loss_value"], ref.update(batch.clone())["loss_value"])
    assert calls == []  # the lean path ran, with gamma 0.5
    # an estimator the lean path does not implement: the TorchRL loss runs instead
    lean.loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.9, lmbda=0.9)
    ref.loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.9, lmbda=0.9)
    with logs_once(caplog, "this batch"):
        assert lean.stepper._unpack(batch) is None
        got = lean.update(batch.clone())
    assert calls == [1]
    torch.testing.assert_close(got["loss_value"], ref.update(batch.clone())["loss_value"])


def test_native_elu_backward_is_atens_and_works_in_place():
    from torchrl_sc.fast import native

    grad, out = torch.randn(5, 37), torch.nn.functional.elu(torch.randn(5, 37) * 3)
    expected = torch.ops.aten.elu_backward(grad, 1.0, 1, 1, True, out)
    result = native.elu_backward(grad.clone(), out)
    torch.testing.assert_close(result, expected)
    g = grad.clone()
    assert (native.elu_backward(g, out).data_ptr() == g.data_ptr()) == native.available()
