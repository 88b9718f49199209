"""The fast backend (torchrl_sc.fast) against the core it replaces: the hand-written MLP
kernels against autograd, the fused DDPG / TD3 steppers against the TorchRL losses (same
parameters after N updates), LeanAdam against Adam, ForeachSoftUpdate against SoftUpdate,
the surrogate's kernel path against the core's module path (fitness and ranking), the
population's batched-matmul forward against vmap, and the one-time fallback INFO lines.
Skipped where ``torchrl_sc/fast/`` is deleted (CI's core step)."""

from __future__ import annotations

import contextlib
import copy
import logging
import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn

fast = pytest.importorskip("torchrl_sc.fast")

from _helpers import replay_batch

from torchrl_sc import DDPGAgent, TD3Agent
from torchrl_sc.agents.ddpg import make_critic
from torchrl_sc.fast._math import TANH_VIA_SIGMOID_MIN, tanh
from torchrl_sc.fast.functional import elu
from torchrl_sc.fast.kernel import MLPKernel
from torchrl_sc.fast.optim import ForeachSoftUpdate, LeanAdam, clip_grad_norm_, optimizer_step
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.population import Population, make_actor


@pytest.fixture(autouse=True)
def _fast_on():
    from torchrl_sc.fast import _warn

    fast.enable(kernels=fast.kernels_enabled())  # conftest undoes it after each test
    _warn._SEEN.clear()  # each test sees its own one-time warnings


OBS, ACT = 11, 3


@contextlib.contextmanager
def _logs_once(caplog, match: str):
    """One INFO line of ``torchrl_sc.fast`` matching ``match`` while the block runs."""
    with caplog.at_level(logging.INFO, logger="torchrl_sc.fast"):
        start = len(caplog.records)
        yield
    lines = [r.getMessage() for r in caplog.records[start:] if r.name == "torchrl_sc.fast"]
    assert len([m for m in lines if match in m]) == 1, lines
    assert all(r.levelno == logging.INFO for r in caplog.records[start:] if r.name == "torchrl_sc.fast")


def _batch(n: int, seed: int) -> TensorDict:
    return replay_batch(n, OBS, ACT, seed=seed, done_rate=0.1)


def test_elu_matches_torch_elu_and_its_gradient():
    z = torch.cat([torch.linspace(-20, 20, 10_001), torch.tensor([0.0, -1e-8, 1e-8, 30.0, -100.0])])
    assert (elu(z) - nn.functional.elu(z)).abs().max() < 2e-7
    assert torch.equal(elu(z)[z >= 0], z[z >= 0])
    zr = z.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(elu(zr).sum(), zr)
    zt = z.clone().requires_grad_(True)
    (gt,) = torch.autograd.grad(nn.functional.elu(zt).sum(), zt)
    assert (g - gt).abs().max() < 2e-7


def test_kernel_forward_and_backward_match_autograd_on_selected_rows():
    torch.manual_seed(0)
    critic = make_critic(OBS, ACT, arch="text")  # the authors' critic: tests/test_critic_arch.py
    kernel = MLPKernel.from_module(critic)
    weights = kernel.weights(TensorDict.from_module(critic))
    b = 7
    x = torch.randn(2 * b, OBS + ACT)
    grad_q = torch.randn(2 * b, 1)
    q, cache = kernel.forward(weights, x)
    grads, grad_x = kernel.backward(
        weights, cache, grad_q, weight_rows=b, input_rows=slice(b, None), input_cols=slice(OBS, None)
    )
    xr = x.clone().requires_grad_(True)
    qr = critic.module(xr)
    torch.testing.assert_close(q, qr, rtol=1e-5, atol=1e-6)
    # weight gradients only from the first b rows, input gradients only for the last b rows
    ref_w = torch.autograd.grad((qr[:b] * grad_q[:b]).sum(), list(critic.parameters()), retain_graph=True)
    ref_x = torch.autograd.grad((qr * grad_q).sum(), xr)[0][b:, OBS:]
    for ours, ref in zip(grads, ref_w):
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(grad_x, ref_x, rtol=1e-4, atol=1e-7)
    _, only_x = kernel.backward(
        weights, cache, grad_q, input_rows=slice(b, None), input_cols=slice(OBS, None), weight_grads=False
    )
    torch.testing.assert_close(only_x, ref_x, rtol=1e-4, atol=1e-7)


def test_kernel_backward_of_the_actor_is_autograds_on_all_rows():
    # the fused DDPG / TD3 updates run the actor (Linear -> LayerNorm -> Tanh groups) through
    # the kernel: its weight gradients from every row (aten's one LayerNorm backward pass)
    torch.manual_seed(3)
    actor = make_actor(OBS, ACT)
    kernel = MLPKernel.from_module(actor)
    assert kernel is not None and any(layer.norm for layer in kernel.layers)
    weights = kernel.weights(TensorDict.from_module(actor))
    obs = torch.randn(64, OBS) * 3
    grad_a = torch.randn(64, ACT)
    a, cache = kernel.forward(weights, obs)
    grads, grad_obs = kernel.backward(weights, cache, grad_a)
    ref = actor.module(obs)
    torch.testing.assert_close(a, ref, rtol=1e-5, atol=1e-6)
    ref_grads = torch.autograd.grad((ref * grad_a).sum(), list(actor.parameters()))
    assert grad_obs is None and len(grads) == len(ref_grads)
    for ours, theirs in zip(grads, ref_grads):
        torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-6)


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


@pytest.mark.parametrize("scale", [0.01, 100.0])  # below and above max_norm
def test_clip_grad_norm_gives_torchs_gradients(scale):
    torch.manual_seed(5)
    critic = make_critic(OBS, ACT)
    ours, theirs = list(critic.parameters()), [p.detach().clone().requires_grad_(True) for p in critic.parameters()]
    for p, q in zip(ours, theirs):
        p.grad = torch.randn_like(p) * scale
        q.grad = p.grad.clone()
    clip_grad_norm_(ours, 10.0)
    torch.nn.utils.clip_grad_norm_(theirs, 10.0)
    for p, q in zip(ours, theirs):
        assert torch.equal(p.grad, q.grad)
    assert (sum(p.grad.pow(2).sum() for p in ours).sqrt() <= 10.0 + 1e-3) or scale < 1


def test_kernel_runs_a_stack_of_critics_like_each_critic_alone():
    torch.manual_seed(1)
    critics = [make_critic(OBS, ACT, arch="text") for _ in range(2)]
    kernel = MLPKernel.from_module(critics[0])
    stacked = torch.stack([TensorDict.from_module(c) for c in critics]).contiguous()
    weights = kernel.weights(stacked)
    x = torch.randn(9, OBS + ACT)
    q, cache = kernel.forward(weights, x)
    grad_q = torch.randn(2, 9, 1)
    grads, _ = kernel.backward(weights, cache, grad_q)
    for i, critic in enumerate(critics):
        qi = critic.module(x)
        torch.testing.assert_close(q[i], qi, rtol=1e-5, atol=1e-6)
        ref = torch.autograd.grad((qi * grad_q[i]).sum(), list(critic.parameters()))
        for ours, r in zip(grads, ref):
            torch.testing.assert_close(ours[i], r, rtol=1e-4, atol=1e-6)


def test_kernel_refuses_unsupported_architectures():
    assert MLPKernel.from_module(nn.Sequential(nn.LayerNorm(3), nn.Linear(3, 4), nn.Linear(4, 1))) is None
    assert MLPKernel.from_module(nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4, elementwise_affine=False))) is None
    assert MLPKernel.from_module(nn.Sequential(nn.Linear(3, 4), nn.ELU(alpha=0.5), nn.Linear(4, 1))) is None
    assert MLPKernel.from_module(nn.Linear(3, 4)) is None


@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_fused_update_matches_the_torchrl_loss_update(kind):
    torch.manual_seed(2)
    make = DDPGAgent if kind == "ddpg" else TD3Agent
    ref, fused = make(OBS, ACT, backend="core"), make(OBS, ACT, backend="fast")
    assert fused.stepper.fused and not ref.stepper.fused
    assert isinstance(fused.stepper, type(ref.stepper))  # a subclass of the core's stepper
    fused.load_state_dict(ref.state_dict())
    initial = {k: v.clone() for k, v in ref.loss.state_dict().items()}
    for i in range(30):
        batch = _batch(64, seed=i)
        torch.manual_seed(100 + i)  # TD3's target smoothing noise: same draws on both paths
        out_ref = ref.update(batch.clone())
        torch.manual_seed(100 + i)
        out_fused = fused.update(batch.clone())
        for key in out_ref.keys():
            torch.testing.assert_close(out_fused[key], out_ref[key], rtol=1e-4, atol=1e-6)
    if kind == "td3":
        for i in range(5):  # CEM-RL's critic-only steps
            batch = _batch(64, seed=50 + i)
            torch.manual_seed(i)
            a = ref.critic_update(batch.clone())
            torch.manual_seed(i)
            b = fused.critic_update(batch.clone())
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
        assert fused.stepper.actor_updates == ref.stepper.actor_updates == 15
    sd_ref, sd_fused = ref.loss.state_dict(), fused.loss.state_dict()
    for key, value in sd_ref.items():
        # float rounding of near-zero gradients is amplified by Adam's normalisation: a few
        # elements differ by ~1e-6 after 30 steps at lr 1e-3
        torch.testing.assert_close(sd_fused[key], value, rtol=1e-4, atol=1e-5)
    # every actor, critic and target parameter moved (so the comparison is not vacuous)
    assert all(not torch.equal(sd_fused[key], value) for key, value in initial.items() if "weight" in key)


def test_fused_ddpg_writes_the_td_error_priority_like_ddpgloss():
    agent = DDPGAgent(OBS, ACT)
    batch = _batch(16, seed=0)
    agent.update(batch)
    assert batch.get("td_error").shape == (16,) and bool((batch.get("td_error") >= 0).all())


@pytest.mark.parametrize("via", ["step", "optimizer_step"])
def test_lean_adam_is_adam(via):
    torch.manual_seed(3)
    a = [torch.randn(5, 4, requires_grad=True), torch.randn(4, requires_grad=True)]
    b = [p.detach().clone().requires_grad_(True) for p in a]
    lean, ref = LeanAdam(a, lr=1e-2, fused=True), torch.optim.Adam(b, lr=1e-2)
    step_fn = lean.step if via == "step" else (lambda: optimizer_step(lean))
    for step in range(12):
        for p, q in zip(a, b):
            g = torch.randn_like(p)
            p.grad, q.grad = g.clone(), g.clone()
        step_fn()
        ref.step()
        if step == 5:  # state replaced from a state_dict: still the same optimiser
            lean.load_state_dict(lean.state_dict())
    for p, q in zip(a, b):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    # every parameter's own step count, also after the counts became views of one tensor
    assert [int(lean.state[p]["step"]) for p in a] == [12, 12]
    # a fresh optimiser loaded from the state dict continues identically
    c = [p.detach().clone().requires_grad_(True) for p in a]
    other = LeanAdam(c, lr=1e-2, fused=True)
    other.load_state_dict(copy.deepcopy(lean.state_dict()))  # as from torch.save / torch.load
    for _ in range(3):
        for p, q, r in zip(a, b, c):
            g = torch.randn_like(p)
            p.grad, q.grad, r.grad = g.clone(), g.clone(), g.clone()
        step_fn()
        ref.step()
        optimizer_step(other)
    for p, q, r in zip(a, b, c):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(r, p, rtol=0, atol=0)
    assert [int(other.state[p]["step"]) for p in c] == [15, 15]


def test_optimizer_step_keeps_step_hooks_and_lr_schedulers():
    p = torch.zeros(3, requires_grad=True)
    opt = LeanAdam([p], lr=0.1, fused=True)
    p.grad = torch.ones(3)
    opt.step()  # the first step builds the cache (the parent's step)
    calls = []
    handle = opt.register_step_pre_hook(lambda *args: calls.append("pre"))
    for _ in range(3):
        p.grad = torch.ones(3)
        optimizer_step(opt)
    assert calls == ["pre"] * 3  # with a hook it goes through torch.optim's wrapper
    handle.remove()
    scheduler = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "lr_scheduler.step() before optimizer.step()" would be an error
        p.grad = torch.ones(3)
        optimizer_step(opt)
        scheduler.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(0.05)
    assert int(opt.state[p]["step"]) == 5


def test_foreach_soft_update_is_soft_update():
    from torchrl.objectives import SoftUpdate

    torch.manual_seed(4)
    ours_agent, ref_agent = DDPGAgent(OBS, ACT), DDPGAgent(OBS, ACT, backend="core")
    ref_agent.load_state_dict(ours_agent.state_dict())
    assert isinstance(ours_agent.target_updater, ForeachSoftUpdate)
    assert type(ref_agent.target_updater) is SoftUpdate
    ref_updater = SoftUpdate(ref_agent.loss, tau=0.3)
    ours_updater = ForeachSoftUpdate(ours_agent.loss, tau=0.3)
    for agent in (ours_agent, ref_agent):
        with torch.no_grad():
            for p in agent.loss.actor_network_params.values(True, True):
                p.add_(1.0)
    before = ours_agent.loss.target_actor_network_params.clone()
    ours_updater.step()
    ref_updater.step()
    target = ours_agent.loss.target_actor_network_params
    source = ours_agent.loss.actor_network_params
    for key, value in ref_agent.loss.target_actor_network_params.items(True, True):
        torch.testing.assert_close(target.get(key), value)
        # 0.3 of the way from the old target to the moved source
        torch.testing.assert_close(target.get(key), before.get(key).lerp(source.get(key).detach(), 0.3))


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

    with _logs_once(caplog, "compile=True"):
        agent = DDPGAgent(OBS, ACT, compile=True)
    assert not agent.stepper.fused and agent.backend == "core"
    pop = Population.from_factory(Odd, 3)
    with _logs_once(caplog, "torch.vmap"):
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
    with _logs_once(caplog, "module path"):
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


def test_fused_path_follows_a_replaced_value_estimator(caplog):
    from torchrl.objectives import ValueEstimators

    torch.manual_seed(7)
    ref, fused = DDPGAgent(OBS, ACT, backend="core"), DDPGAgent(OBS, ACT)
    fused.load_state_dict(ref.state_dict())
    for agent in (ref, fused):  # a new discount after construction
        agent.loss.make_value_estimator(ValueEstimators.TD0, gamma=0.5)
    batch = _batch(32, seed=0)
    torch.testing.assert_close(fused.update(batch.clone())["loss_value"], ref.update(batch.clone())["loss_value"])
    # an estimator the fused path does not implement: the TorchRL loss runs instead
    fused.loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.9, lmbda=0.9)
    assert fused.stepper.fused_actor_critic.unpack(batch) is None
    ref.loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.9, lmbda=0.9)
    with _logs_once(caplog, "this batch"):
        got = fused.update(batch.clone())
    torch.testing.assert_close(got["loss_value"], ref.update(batch.clone())["loss_value"])


def test_lean_adam_zero_grad_drops_or_zeroes_the_grads():
    p = torch.zeros(3, requires_grad=True)
    opt = LeanAdam([p], lr=0.1, fused=True)
    p.grad = torch.ones(3)
    opt.zero_grad(set_to_none=False)
    assert torch.equal(p.grad, torch.zeros(3))
    p.grad = torch.ones(3)
    opt.zero_grad()
    assert p.grad is None


def test_native_elu_backward_is_atens_and_works_in_place():
    from torchrl_sc.fast import native

    grad, out = torch.randn(5, 37), torch.nn.functional.elu(torch.randn(5, 37) * 3)
    expected = torch.ops.aten.elu_backward(grad, 1.0, 1, 1, True, out)
    result = native.elu_backward(grad.clone(), out)
    torch.testing.assert_close(result, expected)
    g = grad.clone()
    assert (native.elu_backward(g, out).data_ptr() == g.data_ptr()) == native.available()


def test_native_actor_function_is_the_autograd_one_and_reads_data_writes():
    from torchrl_sc.fast.functional import mlp_function, native_mlp_function

    agent = TD3Agent(OBS, ACT)
    f = agent.stepper.fused_actor_critic
    params = agent.loss.target_actor_network_params
    fast = native_mlp_function(f.actor_net, params, f.actor_prefix)
    slow = mlp_function(f.actor_net, params, f.actor_prefix)
    obs = torch.randn(37, OBS)
    if fast is None:
        pytest.skip("no native kernels on this machine")
    with torch.no_grad():
        torch.testing.assert_close(fast(obs), slow(obs), atol=2e-6, rtol=0)
        weight = params.get((*f.actor_prefix, "0", "weight"))
        weight.data.mul_(1.5)  # the way target updaters write: not seen by a version counter
        torch.testing.assert_close(fast(obs), slow(obs), atol=2e-6, rtol=0)
        assert fast(obs[0]).shape == (ACT,)


def test_fused_parameter_cache_is_cleared_by_load_state_dict():
    agent = DDPGAgent(OBS, ACT)
    agent.update(_batch(32, seed=0))
    f = agent.stepper.fused_actor_critic
    assert f._cache  # the lookups were cached
    agent.load_state_dict(agent.state_dict())
    assert not f._cache
    agent.update(_batch(32, seed=1))
    weights = f.critic_weights(agent.loss.value_network_params)
    assert all(a is b for a, b in zip(weights, f.critic.weights(agent.loss.value_network_params)))
