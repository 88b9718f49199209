"""Every fast path on the authors' two-stream critic (the lean DDPG update's hand-written
passes, its paired pass with the state stream shared, the surrogate's shared-prefix kernel
and the native last-layer pass) against autograd / the TorchRL loss / the core's module
path. Skipped without the fast backend."""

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
from torchrl_sc.fast.lean import FlatLayout, LeanNet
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


# ---------------------------------------------------------------------------- lean passes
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


def _flat(module: nn.Module) -> tuple[TensorDict, list[torch.Tensor], FlatLayout]:
    """``module``'s parameter TensorDict, its tensors and a flat layout holding them (the
    lean passes write their weight gradients there)."""
    params = TensorDict.from_module(module)
    tensors = list(params.values(True, True))
    return params, tensors, FlatLayout({"critic": (tensors, None)})


@pytest.mark.parametrize("name", list(CRITICS))
def test_lean_net_matches_autograd_on_selected_rows_and_columns(name):
    """The lean passes of each critic: forward = the module; weight gradients of every
    parameter from the first B rows; the action gradient of the last B rows; input
    gradients across both streams' columns."""
    torch.manual_seed(1)
    critic = CRITICS[name]()
    randomize_layer_norm(critic, 1)
    params, tensors, layout = _flat(critic)
    # every parameter, once, in the critic's description (all layers have biases)
    keys = [key for layer in MLPKernel.from_module(critic).layers for key in layer.param_keys()]
    assert sorted(keys) == sorted(params.keys(True, True))
    net = LeanNet.from_module(critic, params, layout)
    b = 9
    x = torch.randn(2 * b, OBS + ACT)
    grad_q = torch.randn(2 * b, 1)
    xr = x.clone().requires_grad_(True)
    qr = _q(critic, xr[:, :OBS], xr[:, OBS:])
    layout.grads.fill_(float("nan"))
    with torch.no_grad():
        q, saved = net.forward(x)
        grad_x = net.backward(
            saved, grad_q, weight_rows=slice(0, b), input_rows=slice(b, None), input_cols=slice(OBS, None)
        )
    torch.testing.assert_close(q, qr.detach(), rtol=1e-5, atol=1e-6)
    ref_w = torch.autograd.grad((qr[:b] * grad_q[:b]).sum(), tensors, retain_graph=True)
    for p, ref in zip(tensors, ref_w, strict=True):
        torch.testing.assert_close(layout.grad(p), ref, rtol=1e-4, atol=1e-6)
    # the action gradient (the actor loss's) from the last b rows
    ref_x = torch.autograd.grad((qr * grad_q).sum(), xr)[0]
    torch.testing.assert_close(grad_x, ref_x[b:, OBS:], rtol=1e-4, atol=1e-7)
    with torch.no_grad():
        before = layout.grads.clone()
        _, saved = net.forward(x)
        only_x = net.backward(saved, grad_q, weight_rows=None, input_rows=slice(b, None), input_cols=slice(OBS, None))
        _, saved = net.forward(x)
        across = net.backward(saved, grad_q, weight_rows=None, input_rows=slice(None), input_cols=slice(OBS - 2, None))
    assert torch.equal(layout.grads, before)  # weight_rows=None: no weight gradients written
    torch.testing.assert_close(only_x, ref_x[b:, OBS:], rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(across, ref_x[:, OBS - 2 :], rtol=1e-4, atol=1e-7)  # both streams' columns


def test_lean_net_runs_a_stack_of_authors_critics_like_each_alone():
    """Two authors' critics stacked (``[2, ...]`` parameters, the LayerNorm's affine by
    hand): each network's output, weight gradients (from the first rows) and action
    gradient are that critic's alone."""
    torch.manual_seed(2)
    critics = [make_critic(OBS, ACT) for _ in range(2)]
    for i, c in enumerate(critics):
        randomize_layer_norm(c, 10 + i)
    stacked = torch.stack([TensorDict.from_module(c) for c in critics]).contiguous()
    tensors = list(stacked.values(True, True))
    layout = FlatLayout({"critic": (tensors, None)})
    net = LeanNet.from_module(critics[0], stacked, layout)
    x = torch.randn(9, OBS + ACT)
    grad_q = torch.randn(2, 9, 1)
    with torch.no_grad():
        q, saved = net.forward(x)
        grad_x = net.backward(
            saved, grad_q, weight_rows=slice(0, 5), input_rows=slice(None), input_cols=slice(OBS, None)
        )
    for i, critic in enumerate(critics):
        xr = x.clone().requires_grad_(True)
        qi = _q(critic, xr[:, :OBS], xr[:, OBS:])
        torch.testing.assert_close(q[i], qi.detach(), rtol=1e-5, atol=1e-6)
        ref = torch.autograd.grad((qi[:5] * grad_q[i, :5]).sum(), list(critic.parameters()), retain_graph=True)
        for t, r in zip(tensors, ref, strict=True):
            torch.testing.assert_close(layout.grad(t)[i], r, rtol=1e-4, atol=1e-6)
        ref_x = torch.autograd.grad((qi * grad_q[i]).sum(), xr)[0]
        torch.testing.assert_close(grad_x[i], ref_x[:, OBS:], rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("name", ["authors", "authors_no_norm"])
def test_paired_pass_is_the_critic_on_both_halves_with_its_gradients(name):
    """The DDPG update's paired pass (the state stream on the B replayed observations,
    shared by both action sets): the critic on both halves, the weight gradients of the
    first, the action gradient of the second; the same as the unshared ``[2B]`` pass."""
    torch.manual_seed(4)
    critic = CRITICS[name]()
    randomize_layer_norm(critic, 4)
    params, tensors, layout = _flat(critic)
    net = LeanNet.from_module(critic, params, layout, shared_cols=OBS)
    b = 7
    obs, action = torch.randn(b, OBS), torch.randn(b, ACT)
    actor_action = torch.randn(b, ACT)
    grad_q = torch.randn(2 * b, 1)
    kw = dict(weight_rows=slice(0, b), input_rows=slice(b, None), input_cols=slice(OBS, None))
    with torch.no_grad():
        q, saved = net.forward([obs, torch.cat([action, actor_action])], shared_rows=b)
        grad_a = net.backward(saved, grad_q, **kw)
    grads = layout.grads.clone()
    x = torch.cat([torch.cat([obs, action], -1), torch.cat([obs, actor_action], -1)])
    q_ref = _q(critic, x[:, :OBS], x[:, OBS:])
    torch.testing.assert_close(q, q_ref.detach(), rtol=1e-5, atol=1e-6)
    ref_w = torch.autograd.grad((q_ref[:b] * grad_q[:b]).sum(), tensors)
    for p, ref in zip(tensors, ref_w, strict=True):
        torch.testing.assert_close(layout.grad(p), ref, rtol=1e-4, atol=1e-6)
    a_req = actor_action.clone().requires_grad_(True)
    ref_a = torch.autograd.grad((_q(critic, obs, a_req) * grad_q[b:]).sum(), a_req)[0]
    torch.testing.assert_close(grad_a, ref_a, rtol=1e-4, atol=1e-7)
    # and the unshared [2B] pass gives the same
    layout.grads.zero_()
    with torch.no_grad():
        q2, saved = net.forward(x)
        grad_a2 = net.backward(saved, grad_q, **kw)
    torch.testing.assert_close(q2, q, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(layout.grads, grads, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(grad_a2, grad_a, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("arch", ["authors", "text"])
def test_the_ddpg_update_shares_the_state_stream_of_two_stream_critics_only(arch, monkeypatch):
    """One critic pass per DDPG update on ``[2B]`` rows: the authors' critic gets its
    state stream's B observations once (per-stream inputs), the text critic the whole
    ``[2B, obs + act]`` input."""
    agent = DDPGAgent(OBS, ACT, critic=arch)
    net = agent.stepper._nets["critic"]
    assert len(net.streams) == (2 if arch == "authors" else 1)
    calls = []
    real = net.forward
    monkeypatch.setattr(net, "forward", lambda x, **kw: calls.append((x, kw)) or real(x, **kw))
    agent.update(_batch(16, seed=1))
    assert len(calls) == 1 and calls[0][1]["shared_rows"] == 16
    x = calls[0][0]
    if arch == "authors":
        assert [tuple(t.shape) for t in x] == [(16, OBS), (32, ACT)]
    else:
        assert isinstance(x, torch.Tensor) and x.shape == (32, OBS + ACT)


# ---------------------------------------------------------------------------- lean update
def test_default_ddpg_agent_runs_the_lean_update_on_the_authors_critic(monkeypatch):
    """The default DDPG agent (authors' critic) updates through the lean path: the
    TorchRL loss never runs."""
    agent = DDPGAgent(OBS, ACT)
    assert agent.stepper.fused is True
    assert isinstance(agent.critic.module, TwoStreamCritic)

    def no_loss(*args, **kwargs):
        raise AssertionError("the TorchRL loss ran")

    monkeypatch.setattr(agent.loss, "forward", no_loss)
    out = agent.update(_batch(32, seed=0))
    assert torch.isfinite(out["loss_value"]) and out["pred_value"].shape == (32,)


def test_lean_update_matches_the_torchrl_loss_update_for_the_authors_critic():
    """20 lean updates on the authors' critic (its LayerNorm included) give the TorchRL
    loss update's outputs and parameters (float32)."""
    torch.manual_seed(3)
    ref, lean = DDPGAgent(OBS, ACT, backend="core"), DDPGAgent(OBS, ACT, backend="fast")
    assert lean.stepper.fused and not ref.stepper.fused
    lean.load_state_dict(ref.state_dict())
    initial = {k: v.clone() for k, v in ref.loss.state_dict().items()}
    for i in range(20):
        batch = _batch(64, seed=i)
        out_ref, out_lean = ref.update(batch.clone()), lean.update(batch.clone())
        for key in out_ref.keys(True, True):
            torch.testing.assert_close(out_lean[key], out_ref[key], rtol=1e-5, atol=1e-6)
    sd_ref, sd_lean = ref.loss.state_dict(), lean.loss.state_dict()
    assert {k for k in sd_ref if "norm" in k}  # the LayerNorm's gamma / beta (and their targets) are in there
    # Adam turns float rounding of near-zero gradients into steps of up to lr: after 20
    # float32 updates a few elements end up to ~1e-5 (abs.) away from the TorchRL loss's,
    # depending on the seed; one update's gradients are compared at 1e-4 rel. in
    # test_paired_pass_is_the_critic_on_both_halves_with_its_gradients, and the float64
    # run (rounding only) at 1e-6 in tests/test_lean.py
    for key, value in sd_ref.items():
        torch.testing.assert_close(sd_lean[key], value, rtol=1e-5, atol=2e-5)
    # every actor, critic, LayerNorm and target parameter moved (the comparison is not vacuous)
    assert all(not torch.equal(sd_lean[key], value) for key, value in initial.items() if "params" in key)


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
