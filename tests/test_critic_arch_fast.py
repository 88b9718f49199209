"""Every fast path on the authors' two-stream critic (the fused DDPG update's hand-written
kernel, the surrogate's shared-prefix kernel and the native last-layer pass) against
autograd / the TorchRL loss / the core's module path. Skipped without the fast backend."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.modules import ValueOperator

fast = pytest.importorskip("torchrl_sc.fast")

from _helpers import randomize_layer_norm, replay_batch

from torchrl_sc.agents.ddpg import DDPGAgent, TwoStreamCritic, make_critic
from torchrl_sc.fast import _native_lib as native_lib
from torchrl_sc.fast import native
from torchrl_sc.fast.kernel import MLPKernel
from torchrl_sc.fast.paired import PairedCriticPass
from torchrl_sc.fast.surrogate import shared_prefix_forward
from torchrl_sc.fitness.critic import CriticFitness
from torchrl_sc.fitness.rank import spearman
from torchrl_sc.population import Population, make_actor

OBS, ACT = 11, 3


@pytest.fixture(autouse=True)
def _fast_on():
    fast.enable(kernels=fast.kernels_enabled())  # conftest undoes it after each test


def _q(critic: nn.Module, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    td = TensorDict(observation=obs, action=action, batch_size=obs.shape[:-1])
    return critic(td).get("state_action_value")


# ---------------------------------------------------------------------------- update kernel
class _CatSequential(nn.Sequential):
    """A Sequential on ``cat(inputs)``: a text-style critic with LayerNorms."""

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return super().forward(torch.cat(inputs, -1))


def _ln_sequential_critic() -> ValueOperator:
    net = _CatSequential(
        nn.Linear(OBS + ACT, 40),
        nn.LayerNorm(40),
        nn.ELU(),
        nn.Linear(40, 24),
        nn.LayerNorm(24),
        nn.Tanh(),
        nn.Linear(24, 1),
    )
    return ValueOperator(net, in_keys=["observation", "action"])


CRITICS = {
    "authors": lambda: make_critic(OBS, ACT),
    "authors_no_norm": lambda: ValueOperator(
        TwoStreamCritic(OBS, ACT, layer_norm=False), in_keys=["observation", "action"]
    ),
    "sequential_norm": _ln_sequential_critic,
}


def _batch(n: int, seed: int) -> TensorDict:
    return replay_batch(n, OBS, ACT, seed=seed, done_rate=0.1)


@pytest.mark.parametrize("name", list(CRITICS))
def test_kernel_matches_autograd_on_selected_rows_and_columns(name):
    torch.manual_seed(1)
    critic = CRITICS[name]()
    randomize_layer_norm(critic, 1)
    kernel = MLPKernel.from_module(critic)
    params = TensorDict.from_module(critic)
    weights = kernel.weights(params)
    b = 9
    x = torch.randn(2 * b, OBS + ACT)
    grad_q = torch.randn(2 * b, 1)
    q, cache = kernel.forward(weights, x)
    xr = x.clone().requires_grad_(True)
    qr = _q(critic, xr[:, :OBS], xr[:, OBS:])
    torch.testing.assert_close(q, qr, rtol=1e-5, atol=1e-6)
    # weight gradients from the first b rows, for exactly the critic's own parameters
    keys = [key for layer in kernel.layers for key in layer.param_keys()]
    assert sorted(keys) == sorted(params.keys(True, True))  # every parameter, once (all have biases)
    grads, grad_x = kernel.backward(
        weights, cache, grad_q, weight_rows=b, input_rows=slice(b, None), input_cols=slice(OBS, None)
    )
    ref_w = torch.autograd.grad((qr[:b] * grad_q[:b]).sum(), [params.get(k) for k in keys], retain_graph=True)
    for ours, ref in zip(grads, ref_w, strict=True):
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-6)
    # the action gradient (the actor loss's) from the last b rows
    ref_x = torch.autograd.grad((qr * grad_q).sum(), xr)[0]
    torch.testing.assert_close(grad_x, ref_x[b:, OBS:], rtol=1e-4, atol=1e-7)
    _, only_x = kernel.backward(
        weights, cache, grad_q, input_rows=slice(b, None), input_cols=slice(OBS, None), weight_grads=False
    )
    torch.testing.assert_close(only_x, ref_x[b:, OBS:], rtol=1e-4, atol=1e-7)
    _, across = kernel.backward(weights, cache, grad_q, input_rows=slice(None), input_cols=slice(OBS - 2, None))
    torch.testing.assert_close(across, ref_x[:, OBS - 2 :], rtol=1e-4, atol=1e-7)  # both streams' columns


def test_kernel_runs_a_stack_of_authors_critics_like_each_alone():
    torch.manual_seed(2)
    critics = [make_critic(OBS, ACT) for _ in range(2)]
    for i, c in enumerate(critics):
        randomize_layer_norm(c, 10 + i)
    kernel = MLPKernel.from_module(critics[0])
    weights = kernel.weights(torch.stack([TensorDict.from_module(c) for c in critics]).contiguous())
    x = torch.randn(9, OBS + ACT)
    q, cache = kernel.forward(weights, x)
    grad_q = torch.randn(2, 9, 1)
    grads, grad_x = kernel.backward(weights, cache, grad_q, input_rows=slice(None), input_cols=slice(OBS, None))
    for i, critic in enumerate(critics):
        xr = x.clone().requires_grad_(True)
        qi = _q(critic, xr[:, :OBS], xr[:, OBS:])
        torch.testing.assert_close(q[i], qi, rtol=1e-5, atol=1e-6)
        ref = torch.autograd.grad((qi * grad_q[i]).sum(), [*critic.parameters(), xr])
        for ours, r in zip(grads, ref[:-1]):
            torch.testing.assert_close(ours[i], r, rtol=1e-4, atol=1e-6)
    ref_x = sum(
        torch.autograd.grad((_q(c, xr[:, :OBS], xr[:, OBS:]) * grad_q[i]).sum(), xr)[0]
        for i, c in enumerate(critics)
        for xr in [x.clone().requires_grad_(True)]
    )
    torch.testing.assert_close(grad_x.sum(0), ref_x[:, OBS:], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("name", ["authors", "authors_no_norm"])
@pytest.mark.parametrize("use_native", [False, True])
def test_paired_pass_is_the_critic_on_both_halves_with_its_gradients(name, use_native, monkeypatch):
    native.set_enabled(True)  # conftest restores the session's setting
    if use_native and not native.available():
        pytest.skip("no C compiler on this machine")
    if not use_native:
        monkeypatch.setitem(native_lib._state, "lib", None)
    torch.manual_seed(4)
    critic = CRITICS[name]()
    randomize_layer_norm(critic, 4)
    kernel = MLPKernel.from_module(critic)
    paired = PairedCriticPass.from_kernel(kernel)
    params = TensorDict.from_module(critic)
    weights = kernel.weights(params)
    b = 7
    obs, action = torch.randn(b, OBS), torch.randn(b, ACT)
    actor_action = torch.randn(b, ACT, requires_grad=True)
    grad_q = torch.randn(2 * b, 1)
    q, cache = paired.forward(weights, obs, action, actor_action)
    x = torch.cat([torch.cat([obs, action], -1), torch.cat([obs, actor_action.detach()], -1)])
    q_ref = _q(critic, x[:, :OBS], x[:, OBS:].clone().requires_grad_(True))
    torch.testing.assert_close(q, q_ref, rtol=1e-5, atol=1e-6)
    grads, grad_a = paired.backward(weights, cache, grad_q)
    keys = [key for layer in kernel.layers for key in layer.param_keys()]
    ref_w = torch.autograd.grad((q_ref[:b] * grad_q[:b]).sum(), [params.get(k) for k in keys])
    for ours, ref in zip(grads, ref_w, strict=True):
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-6)
    a_req = actor_action.detach().clone().requires_grad_(True)
    ref_a = torch.autograd.grad((_q(critic, obs, a_req) * grad_q[b:]).sum(), a_req)[0]
    torch.testing.assert_close(grad_a, ref_a, rtol=1e-4, atol=1e-7)
    # and the kernel's one [2B] call gives the same (what the fused update ran before)
    _, kernel_cache = kernel.forward(weights, x)
    kernel_grads, kernel_a = kernel.backward(
        weights, kernel_cache, grad_q, weight_rows=b, input_rows=slice(b, None), input_cols=slice(OBS, None)
    )
    for ours, ref in zip(grads, kernel_grads, strict=True):
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(grad_a, kernel_a, rtol=1e-4, atol=1e-7)


def test_paired_pass_only_for_two_stream_critics_and_the_ddpg_update_uses_it(monkeypatch):
    assert PairedCriticPass.from_kernel(MLPKernel.from_module(_ln_sequential_critic())) is None
    assert DDPGAgent(OBS, ACT, critic="text").stepper.fused_actor_critic.paired is None
    agent = DDPGAgent(OBS, ACT)
    fused = agent.stepper.fused_actor_critic
    assert fused.paired is not None
    calls = []
    monkeypatch.setattr(
        fused.paired, "backward", lambda *a: calls.append(1) or PairedCriticPass.backward(fused.paired, *a)
    )
    agent.update(_batch(16, seed=1))
    assert calls == [1]


# ---------------------------------------------------------------------------- fused update
def test_default_ddpg_agent_runs_the_fused_update_on_the_authors_critic(monkeypatch):
    agent = DDPGAgent(OBS, ACT)
    assert agent.stepper.fused is True
    assert isinstance(agent.critic.module, TwoStreamCritic)

    def no_loss(*args, **kwargs):
        raise AssertionError("the TorchRL loss ran")

    monkeypatch.setattr(agent.loss, "forward", no_loss)
    out = agent.update(_batch(32, seed=0))
    assert torch.isfinite(out["loss_value"]) and out["pred_value"].shape == (32,)


def test_fused_update_matches_the_torchrl_loss_update_for_the_authors_critic():
    torch.manual_seed(3)
    ref, fused = DDPGAgent(OBS, ACT, backend="core"), DDPGAgent(OBS, ACT, backend="fast")
    assert fused.stepper.fused and not ref.stepper.fused
    fused.load_state_dict(ref.state_dict())
    initial = {k: v.clone() for k, v in ref.loss.state_dict().items()}
    for i in range(20):
        batch = _batch(64, seed=i)
        out_ref, out_fused = ref.update(batch.clone()), fused.update(batch.clone())
        for key in out_ref.keys(True, True):
            torch.testing.assert_close(out_fused[key], out_ref[key], rtol=1e-5, atol=1e-6)
    sd_ref, sd_fused = ref.loss.state_dict(), fused.loss.state_dict()
    assert {k for k in sd_ref if "norm" in k}  # the LayerNorm's gamma / beta (and their targets) are in there
    # Adam turns float rounding of near-zero gradients into steps of up to lr: after 20
    # updates the [2B] kernel call and the paired pass both end 0.4-9e-6 (abs.) away from
    # the TorchRL loss depending on the seed (seeds 0-3, with and without the C kernels),
    # so 1e-6 passed by the seed's luck; one update's gradients are compared at 1e-4 rel.
    # in test_paired_pass_is_the_critic_on_both_halves_with_its_gradients
    for key, value in sd_ref.items():
        torch.testing.assert_close(sd_fused[key], value, rtol=1e-5, atol=2e-5)
    # every actor, critic, LayerNorm and target parameter moved (the comparison is not vacuous)
    assert all(not torch.equal(sd_fused[key], value) for key, value in initial.items() if "params" in key)


# ---------------------------------------------------------------------------- surrogate
@pytest.mark.parametrize("twin", [False, True])
def test_critic_fitness_kernel_path_matches_the_module_path(twin, monkeypatch):
    torch.manual_seed(4)
    pop = Population.from_factory(lambda: make_actor(OBS, ACT), 7)
    critics = [make_critic(OBS, ACT) for _ in range(2 if twin else 1)]
    for i, c in enumerate(critics):
        randomize_layer_norm(c, 20 + i)
    critic = critics if twin else critics[0]
    states = torch.randn(300, OBS)
    slow = {dt: CriticFitness(critic, k=300, chunk_size=64, dtype=dt, backend="core") for dt in (None, torch.bfloat16)}
    expected = {dt: f.evaluate(pop, states) for dt, f in slow.items()}

    def no_modules(*args, **kwargs):
        raise AssertionError("the module path ran")

    for c in critics:  # the kernel path never calls the critic modules
        monkeypatch.setattr(c, "forward", no_modules)
    f32 = CriticFitness(critic, k=300, chunk_size=64, backend="fast").evaluate(pop, states)
    bf16 = CriticFitness(critic, k=300, chunk_size=64, dtype=torch.bfloat16, backend="fast").evaluate(pop, states)
    monkeypatch.undo()
    torch.testing.assert_close(f32, expected[None], rtol=1e-5, atol=1e-6)
    spread = float(f32.max() - f32.min())
    assert (bf16 - expected[torch.bfloat16]).abs().max() < 0.05 * spread
    assert (bf16 - f32).abs().max() < 0.05 * spread
    assert torch.equal(bf16.argsort(), f32.argsort()) or spearman(bf16, f32) > 0.95
    # a hand computation for one actor: mean_s Q(s, pi(s)) (min over the twins)
    with torch.no_grad():
        actions = pop(states, per_individual=False)[3]
        q = torch.stack([_q(c, states, actions) for c in critics]).amin(0)
    torch.testing.assert_close(f32[3], q.mean(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", list(CRITICS))
@pytest.mark.parametrize("dtype", [None, torch.bfloat16])
def test_shared_prefix_forward_is_the_module_for_each_actor(name, dtype):
    torch.manual_seed(5)
    critic = CRITICS[name]()
    randomize_layer_norm(critic, 5)
    kernel = MLPKernel.from_module(critic)
    weights = kernel.compute_weights(kernel.weights(TensorDict.from_module(critic).detach()), dtype)
    obs, actions = torch.randn(37, OBS), torch.rand(4, 37, ACT) * 2 - 1
    workspace: dict = {}
    for _ in range(2):  # the second call reuses the workspace's buffers
        q = shared_prefix_forward(kernel, weights, obs, actions, workspace=workspace).clone()
    with torch.no_grad():
        expected = torch.stack([_q(critic, obs, actions[i]) for i in range(4)])
    assert q.shape == (4, 37, 1) and q.dtype == torch.float32
    tol = 2e-6 if dtype is None else 3e-2 * float(expected.abs().max())
    assert (q - expected).abs().max() <= tol


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("use_native", [True, False])
def test_bias_elu_linear_with_a_layer_norm_and_a_repeated_bias(dtype, use_native, monkeypatch):
    if use_native and not native.available():
        pytest.skip("no C compiler on this machine")
    if not use_native:
        monkeypatch.setitem(native_lib._state, "lib", None)
    h = (torch.randn(3 * 13, 300) * 2 + 0.5).to(dtype)  # 300 = 18 * 16 + 12: the remainder loop too
    base = torch.randn(13, 300)  # one row per state, repeated over 3 actors
    norm = (torch.randn(300), torch.randn(300), 1e-5)
    weight, out_bias = torch.randn(1, 300), torch.randn(1)
    out = native.bias_elu_linear(h, base, weight, out_bias, layer_norm=norm)
    z = (h.double().view(3, 13, 300) + base.double()).view(-1, 300)
    z = F.layer_norm(z, (300,), norm[0].double(), norm[1].double(), norm[2])
    expected = F.elu(z) @ weight.double().t() + out_bias.double()
    assert out.dtype == torch.float32 and out.shape == (39, 1)
    assert (out.double() - expected).abs().max() < (1e-4 if dtype == torch.float32 else 2e-2)
    with pytest.raises(ValueError, match="bias must be \\[C\\] or \\[P, C\\] with P dividing h's rows"):
        native.bias_elu_linear(h, base[:5], weight, out_bias)
