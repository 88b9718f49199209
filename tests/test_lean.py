"""The fast backend's lean DDPG / TD3 update (torchrl_sc.fast.lean, torchrl_sc.fast.steppers)
against what it replaces: the TorchRL losses + torch Adam + SoftUpdate over many updates
(float64, where only rounding separates them, and float32), its hand-written passes against
autograd on the modules, the flat buffers' invariants and the TorchRL fallback when they
break, checkpoints, LeanSoftUpdate, clip_flat_, flat_adam_, TD3's policy backward and the
DDPG priority. Skipped where ``torchrl_sc/fast/`` is deleted (CI's core step)."""

from __future__ import annotations

import contextlib
import copy
import io

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SoftUpdate

fast = pytest.importorskip("torchrl_sc.fast")

from _helpers import logs_once, randomize_layer_norm, replay_batch

import torchrl_sc.fast.steppers as steppers
from torchrl_sc import DDPGAgent, TD3Agent
from torchrl_sc.actors import make_actor_net
from torchrl_sc.agents.ddpg import make_critic
from torchrl_sc.fast.lean import FlatLayout, LeanNet, _act_, _act_backward, clip_flat_, flat_adam_
from torchrl_sc.fast.steppers import LeanDDPGStepper, LeanSoftUpdate, LeanTD3Stepper
from torchrl_sc.population import make_actor

OBS, ACT = 11, 3


@pytest.fixture(autouse=True)
def _fast_on():
    from torchrl_sc.fast import _warn

    fast.enable(kernels=fast.kernels_enabled())  # conftest undoes it after each test
    _warn._SEEN.clear()  # each test sees its own one-time notices


@contextlib.contextmanager
def _default_dtype(dtype: torch.dtype):
    before = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


@pytest.fixture
def float64():
    """Agents, modules and batches built in the test are float64 (restored afterwards)."""
    with _default_dtype(torch.float64):
        yield


def _batch(n: int, seed: int) -> TensorDict:
    """A replay batch in the current default dtype."""
    return replay_batch(n, OBS, ACT, seed=seed, done_rate=0.1)


def _rel_close(ours: torch.Tensor, ref: torch.Tensor, rtol: float, what: str = "") -> None:
    """``max |ours - ref| <= rtol * max |ref|`` (the tensor's own scale)."""
    assert ours.shape == ref.shape, (what, ours.shape, ref.shape)
    diff = (ours.double() - ref.double()).abs().max().item() if ref.numel() else 0.0
    scale = ref.double().abs().max().item() if ref.numel() else 0.0
    assert diff <= rtol * scale or diff == 0.0, f"{what}: max abs diff {diff:.3e}, max abs value {scale:.3e}"


def _optim_states(agent) -> dict:
    """``{optimizer name: its state_dict}`` from ``agent.stepper.state_dict()`` (the DDPG and
    TD3 steppers name them differently)."""
    return {k: v for k, v in agent.stepper.state_dict().items() if isinstance(v, dict) and "state" in v}


def _assert_agents_close(ours, ref, rtol: float) -> None:
    """Every float tensor of the losses' state dicts and both Adam moments within ``rtol``
    (relative to each tensor's largest value), the Adam step counts equal."""
    sd_ours, sd_ref = ours.loss.state_dict(), ref.loss.state_dict()
    assert sd_ours.keys() == sd_ref.keys()
    for key, value in sd_ref.items():
        if value.is_floating_point():
            _rel_close(sd_ours[key], value, rtol, key)
    opt_ours, opt_ref = _optim_states(ours), _optim_states(ref)
    assert opt_ours.keys() == opt_ref.keys() and len(opt_ref) == 2
    for name, state in opt_ref.items():
        assert opt_ours[name]["state"].keys() == state["state"].keys(), name
        for i, entry in state["state"].items():
            for key in ("exp_avg", "exp_avg_sq"):
                _rel_close(opt_ours[name]["state"][i][key], entry[key], rtol, f"{name}[{i}].{key}")
            assert float(opt_ours[name]["state"][i]["step"]) == float(entry["step"]), (name, i)


def _no_torchrl_loss(monkeypatch, agent) -> None:
    """Make the TorchRL loss of ``agent`` raise if anything runs it."""

    def ran(*args, **kwargs):
        raise AssertionError("the TorchRL loss ran")

    for name in ("forward", "value_loss", "actor_loss"):
        if hasattr(agent.loss, name):
            monkeypatch.setattr(agent.loss, name, ran)


def _twins(make, seed: int = 0, **kwargs):
    """A core and a lean agent with the same initial weights."""
    torch.manual_seed(seed)
    core = make(OBS, ACT, backend="core", **kwargs)
    torch.manual_seed(seed)
    lean = make(OBS, ACT, backend="fast", **kwargs)
    assert lean.stepper.fused and not core.stepper.fused
    for key, value in core.loss.state_dict().items():
        assert torch.equal(lean.loss.state_dict()[key], value), key
    return core, lean


def _train(agents, steps: int, batch_size: int, *, critic_only: bool = False, first_seed: int = 0, rtol=None):
    """``steps`` updates of each agent on the same batches, the global seed reset before each
    update of each agent (TD3's target smoothing noise); with ``rtol`` the outputs of every
    update are compared with the first agent's."""
    for i in range(first_seed, first_seed + steps):
        batch = _batch(batch_size, seed=i)
        outs = []
        for agent in agents:
            torch.manual_seed(1000 + i)
            outs.append(agent.critic_update(batch.clone()) if critic_only else agent.update(batch.clone()))
        if rtol is not None:
            for out in outs[1:]:
                if critic_only:
                    _rel_close(out, outs[0], rtol, f"critic loss of update {i}")
                else:
                    assert out.keys() == outs[0].keys()
                    for key in outs[0].keys():
                        _rel_close(out[key], outs[0][key], rtol, f"{key} of update {i}")


# ---------------------------------------------------------------------------- equivalence
CASES = {
    "ddpg_authors": (DDPGAgent, {}),
    "ddpg_text": (DDPGAgent, {"critic": "text"}),
    "ddpg_clipped": (DDPGAgent, {"actor_grad_clip": 0.01, "critic_grad_clip": 0.5}),
    "td3": (TD3Agent, {}),
    "td3_critic_update": (TD3Agent, {}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_lean_update_is_the_torchrl_update_over_many_steps_in_float64(case, float64, monkeypatch):
    """100 lean updates end where 100 TorchRL-loss + Adam + SoftUpdate updates do (float64:
    parameters, targets, Adam moments to 1e-6 of each tensor's scale, every output too)."""
    make, kwargs = CASES[case]
    core, lean = _twins(make, **kwargs)
    assert lean.loss.actor_network_params.get(("module", "0", "weight")).dtype == torch.float64
    _no_torchrl_loss(monkeypatch, lean)  # every update through the lean path
    norms = {"actor": [], "critic": []}
    real_clip = steppers.clip_flat_

    def spy(grads, max_norm):
        name = "critic" if grads.data_ptr() == lean.stepper.layout.groups["critic"][1].data_ptr() else "actor"
        norms[name].append((float(torch.linalg.vector_norm(grads)), max_norm))
        real_clip(grads, max_norm)

    monkeypatch.setattr(steppers, "clip_flat_", spy)
    initial = {k: v.clone() for k, v in core.loss.state_dict().items()}
    critic_only = case == "td3_critic_update"
    _train([core, lean], 100, 32, critic_only=critic_only, rtol=1e-6)
    _assert_agents_close(lean, core, 1e-6)
    moved = [k for k in initial if "weight" in k and (not critic_only or "qvalue" in k)]
    assert moved and all(not torch.equal(lean.loss.state_dict()[k], initial[k]) for k in moved)
    if case == "ddpg_clipped":  # the clips really cut: most updates' norms are above them
        for name, clip in (("actor", 0.01), ("critic", 0.5)):
            assert len(norms[name]) == 100 and all(m == clip for _, m in norms[name])
            assert sum(n > clip for n, _ in norms[name]) >= 90, (name, norms[name][:5])
    elif case.startswith("ddpg"):
        assert len(norms["critic"]) == 100 and not norms["actor"]  # ERL: the critic's clip at 10 only
    if case == "td3":
        assert lean.stepper.actor_updates == core.stepper.actor_updates == 50
        assert lean.stepper.num_updates == core.stepper.num_updates == 100


@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_lean_update_stays_near_the_torchrl_update_in_float32(kind):
    """The same in float32 at 1e-3 (Adam turns rounding of near-zero gradients into steps
    of up to lr: ~1e-5 .. 7e-5 after 100-200 updates)."""
    core, lean = _twins(DDPGAgent if kind == "ddpg" else TD3Agent, seed=3)
    assert lean.loss.actor_network_params.get(("module", "0", "weight")).dtype == torch.float32
    _train([core, lean], 60, 32)
    _assert_agents_close(lean, core, 1e-3)


@pytest.mark.parametrize("critic", ["authors", "text"])
def test_ddpg_lean_gradients_are_the_ddpgloss_gradients(critic):
    """One update's gradients (before clipping and Adam) are those of DDPGLoss' summed
    backward: the critic's from the replayed actions, the actor's through the critic."""
    torch.manual_seed(5)
    agent = DDPGAgent(OBS, ACT, critic=critic, backend="fast")
    randomize_layer_norm(agent.critic, 5)  # in place: the layout stays intact
    randomize_layer_norm(agent.actor, 6)
    layout = agent.stepper.layout
    batch = _batch(48, seed=7)
    parts = agent.stepper._unpack(batch)
    q, q_actor, diff = agent.stepper._gradients(parts)
    losses = agent.loss(batch.clone())
    params = [*agent.loss.actor_network_params.values(True, True), *agent.loss.value_network_params.values(True, True)]
    ref = torch.autograd.grad(losses["loss_actor"] + losses["loss_value"], params)
    for p, g in zip(params, ref, strict=True):
        torch.testing.assert_close(layout.grad(p), g, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(q.squeeze(-1), losses["pred_value"].detach(), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(-q_actor.mean(), losses["loss_actor"].detach(), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(diff.pow(2).mean(), losses["loss_value"].detach(), rtol=1e-5, atol=1e-7)


def test_ddpg_lean_step_writes_the_td_error_priority_like_ddpgloss():
    """The lean DDPG step writes DDPGLoss' per-sample squared TD error into the batch."""
    core, lean = _twins(DDPGAgent, seed=4)
    key = lean.loss.tensor_keys.priority
    batches = [_batch(16, seed=0) for _ in range(2)]
    core.update(batches[0])
    lean.update(batches[1])
    ours, ref = batches[1].get(key), batches[0].get(key)
    assert ours.shape == (16,) and bool((ours >= 0).all()) and ref.abs().max() > 0
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-8)


# ---------------------------------------------------------------------------- LeanNet
def _flat(module: nn.Module) -> tuple[TensorDict, list[torch.Tensor], FlatLayout]:
    """``module``'s parameter TensorDict, its tensors and a layout holding them (gradients)."""
    params = TensorDict.from_module(module)
    tensors = list(params.values(True, True))
    return params, tensors, FlatLayout({"net": (tensors, None)})


def _q(critic: nn.Module, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    td = TensorDict(observation=obs, action=action, batch_size=obs.shape[:-1])
    return critic(td).get("state_action_value")


NETS = {
    "authors": lambda: make_critic(OBS, ACT),
    "text": lambda: make_critic(OBS, ACT, arch="text"),
    "actor": lambda: make_actor_net(OBS, ACT),  # Linear -> LayerNorm -> Tanh groups
    "actor_module": lambda: make_actor(OBS, ACT),  # the same in a TensorDictModule
}
TOLERANCES = {torch.float32: dict(rtol=1e-4, atol=1e-6), torch.float64: dict(rtol=1e-9, atol=1e-12)}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", list(NETS))
def test_lean_net_matches_autograd_on_selected_rows_and_columns(name, dtype):
    """Forward = the module; weight gradients from the first B rows only, written into the
    layout for every parameter; input gradients of the requested rows / columns."""
    tol = TOLERANCES[dtype]
    with _default_dtype(dtype):
        torch.manual_seed(1)
        module = NETS[name]()
        randomize_layer_norm(module, 1)
        params, tensors, layout = _flat(module)
        net = LeanNet.from_module(module, params, layout)
        is_critic = name in ("authors", "text")
        width = OBS + ACT if is_critic else OBS
        b = 9
        x = torch.randn(2 * b, width) * 2
        xr = x.clone().requires_grad_(True)
        if is_critic:
            out_ref = _q(module, xr[:, :OBS], xr[:, OBS:])
        elif name == "actor":
            out_ref = module(xr)
        else:
            out_ref = module(TensorDict(observation=xr, batch_size=[2 * b])).get("action")
        g = torch.randn_like(out_ref)
        layout.grads.fill_(float("nan"))  # every gradient must be written
        cols = slice(OBS, None) if is_critic else slice(2, 7)
        with torch.no_grad():
            out, saved = net.forward(x)
            grad_x = net.backward(saved, g, weight_rows=slice(0, b), input_rows=slice(b, None), input_cols=cols)
        torch.testing.assert_close(out, out_ref.detach(), **tol)
        ref_w = torch.autograd.grad((out_ref[:b] * g[:b]).sum(), tensors, retain_graph=True)
        assert not layout.grads.isnan().any()
        for p, ref in zip(tensors, ref_w, strict=True):
            torch.testing.assert_close(layout.grad(p), ref, **tol)
        ref_x = torch.autograd.grad((out_ref * g).sum(), xr, retain_graph=True)[0]
        torch.testing.assert_close(grad_x, ref_x[b:, cols], **tol)
        with torch.no_grad():  # input gradients only: the weight gradients stay as they are
            before = layout.grads.clone()
            _, saved = net.forward(x)
            all_rows = net.backward(saved, g, weight_rows=None, input_rows=slice(None), input_cols=None)
            assert torch.equal(layout.grads, before)
            torch.testing.assert_close(all_rows, ref_x, **tol)  # both streams' columns
            # every row's weight gradients (the actor's in the update), nothing returned
            _, saved = net.forward(x)
            assert net.backward(saved, g) is None
        ref_all = torch.autograd.grad((out_ref * g).sum(), tensors)
        for p, ref in zip(tensors, ref_all, strict=True):
            torch.testing.assert_close(layout.grad(p), ref, **tol)


@pytest.mark.parametrize("arch", ["authors", "text"])
def test_lean_net_paired_pass_is_the_critic_on_both_halves(arch):
    """The DDPG pass: ``[obs, cat(action, action2)]`` with ``shared_rows=B`` (the state
    stream on B rows, shared) is the critic on (obs, action) and (obs, action2); weight
    gradients of the first half, the action gradient of the second."""
    torch.manual_seed(2)
    critic = make_critic(OBS, ACT, arch=arch)
    randomize_layer_norm(critic, 2)
    params, tensors, layout = _flat(critic)
    net = LeanNet.from_module(critic, params, layout, shared_cols=OBS)
    assert len(net.streams) == (2 if arch == "authors" else 1)
    b = 8
    obs, action = torch.randn(b, OBS), torch.rand(b, ACT) * 2 - 1
    action2 = (torch.rand(b, ACT) * 2 - 1).requires_grad_(True)
    g = torch.randn(2 * b, 1)
    q1, q2 = _q(critic, obs, action), _q(critic, obs, action2)
    ref_w = torch.autograd.grad((q1 * g[:b]).sum(), tensors)
    ref_a = torch.autograd.grad((q2 * g[b:]).sum(), action2)[0]
    whole = torch.cat([torch.cat([obs, obs]), torch.cat([action, action2.detach()])], -1)
    inputs = {"tensor": whole}
    if arch == "authors":
        inputs["per_stream"] = [obs, torch.cat([action, action2.detach()])]
    for form, x in inputs.items():
        layout.grads.zero_()
        with torch.no_grad():
            q, saved = net.forward(x, shared_rows=b)
            grad_a = net.backward(
                saved, g, weight_rows=slice(0, b), input_rows=slice(b, None), input_cols=slice(OBS, None)
            )
        torch.testing.assert_close(q, torch.cat([q1, q2]).detach(), rtol=1e-5, atol=1e-6, msg=form)
        for p, ref in zip(tensors, ref_w, strict=True):
            torch.testing.assert_close(layout.grad(p), ref, rtol=1e-4, atol=1e-6, msg=form)
        torch.testing.assert_close(grad_a, ref_a, rtol=1e-4, atol=1e-7, msg=form)
    if arch == "authors":  # the shared stream's input gradient is not computed: refused
        with torch.no_grad(), pytest.raises(ValueError, match="shared stream"):
            _, saved = net.forward(inputs["per_stream"], shared_rows=b)
            net.backward(saved, g, weight_rows=slice(0, b), input_rows=slice(b, None), input_cols=slice(0, None))


def test_lean_net_runs_td3s_stacked_critics_like_each_critic_alone():
    """TD3's twin critics (``qvalue_network_params`` ``[2, ...]``) as one stacked LeanNet:
    each network's output, weight gradients and input gradient are that critic's alone, for
    a shared ``[N, in]`` and a per-network ``[2, N, in]`` input; ``first()`` is critic 0."""
    torch.manual_seed(3)
    agent = TD3Agent(OBS, ACT, backend="fast")
    loss = agent.loss
    stacked = loss.qvalue_network_params
    with torch.no_grad():  # the twins apart for sure (in place: the layout stays intact)
        for t in stacked.values(True, True):
            t[1].add_(0.05 * torch.randn_like(t[1]))
    layout = FlatLayout.of(loss)
    assert layout is agent.stepper.layout and layout.intact()
    net = LeanNet.from_module(loss.qvalue_network, stacked, layout)
    tensors = list(stacked.values(True, True))
    b = 10
    for shared in (True, False):
        x = torch.randn(b, OBS + ACT) if shared else torch.randn(2, b, OBS + ACT)
        g = torch.randn(2, b, 1)
        layout.grads.zero_()
        with torch.no_grad():
            q, saved = net.forward(x)
            grad_x = net.backward(
                saved, g, weight_rows=slice(0, 6), input_rows=slice(None), input_cols=slice(OBS, None)
            )
        assert q.shape == (2, b, 1) and grad_x.shape == (2, b, ACT)
        for i in range(2):
            xi = (x if shared else x[i]).clone().requires_grad_(True)
            own = stacked[i].detach().clone().apply(lambda t: t.requires_grad_(True))
            with own.to_module(loss.qvalue_network):
                qi = _q(loss.qvalue_network, xi[:, :OBS], xi[:, OBS:])
            torch.testing.assert_close(q[i], qi.detach(), rtol=1e-5, atol=1e-6)
            ref_w = torch.autograd.grad((qi[:6] * g[i, :6]).sum(), list(own.values(True, True)), retain_graph=True)
            for t, ref in zip(tensors, ref_w, strict=True):
                torch.testing.assert_close(layout.grad(t)[i], ref, rtol=1e-4, atol=1e-6)
            ref_x = torch.autograd.grad((qi * g[i]).sum(), xi)[0]
            torch.testing.assert_close(grad_x[i], ref_x[:, OBS:], rtol=1e-4, atol=1e-7)
            if i == 0:
                first = net.first()
                with torch.no_grad():
                    q0, saved0 = first.forward(xi.detach())
                    g0 = first.backward(
                        saved0, g[0], weight_rows=None, input_rows=slice(None), input_cols=slice(OBS, None)
                    )
                torch.testing.assert_close(q0, qi.detach(), rtol=1e-5, atol=1e-6)
                torch.testing.assert_close(g0, ref_x[:, OBS:], rtol=1e-4, atol=1e-7)


def test_lean_net_refuses_unsupported_architectures():
    """Modules the passes do not cover give ``None`` (the stepper then runs TorchRL)."""
    for module in (
        nn.Sequential(nn.LayerNorm(3), nn.Linear(3, 4), nn.Linear(4, 1)),
        nn.Sequential(nn.Linear(3, 4), nn.ELU(alpha=0.5), nn.Linear(4, 1)),
        nn.Sequential(nn.Linear(3, 4), nn.GELU(), nn.Linear(4, 1)),
        nn.Linear(3, 4),
    ):
        assert LeanNet.from_module(module, TensorDict.from_module(module), None) is None


def test_lean_elu_is_torch_elu_and_its_gradient():
    """The passes' ELU (exp2 form) is F.elu within 2e-7, exact for z >= 0; its backward
    from the output is autograd's."""
    z = torch.cat([torch.linspace(-20, 20, 10_001), torch.tensor([0.0, -1e-8, 1e-8, 30.0, -100.0])])
    out = _act_(z.clone(), "elu")
    assert (out - F.elu(z)).abs().max() < 2e-7
    assert torch.equal(out[z >= 0], z[z >= 0])
    g = torch.randn_like(z)
    zr = z.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad((F.elu(zr) * g).sum(), zr)
    assert (_act_backward(g, out, "elu") - ref).abs().max() < 2e-7
    for act, f in (("tanh", torch.tanh), ("relu", torch.relu)):
        out = _act_(z.clone(), act)
        torch.testing.assert_close(out, f(z), rtol=0, atol=3e-7)
        zr = z.clone().requires_grad_(True)
        (ref,) = torch.autograd.grad((f(zr) * g).sum(), zr)
        torch.testing.assert_close(_act_backward(g, out, act), ref, rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------- FlatLayout
@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_flat_layout_moves_the_storage_and_keeps_the_parameters(kind):
    """``FlatLayout.of(loss)``: every parameter and target tensor a view of the layout's
    buffers, values unchanged, the same nn.Parameter objects everywhere (loss, modules,
    optimisers), one layout per loss."""
    torch.manual_seed(6)
    agent = (DDPGAgent if kind == "ddpg" else TD3Agent)(OBS, ACT, backend="core")
    critic_key = "value_network" if kind == "ddpg" else "qvalue_network"
    groups = {"actor": "actor_network", "critic": critic_key}
    params = {n: list(getattr(agent.loss, f"{k}_params").values(True, True)) for n, k in groups.items()}
    targets = {n: list(getattr(agent.loss, f"target_{k}_params").values(True, True)) for n, k in groups.items()}
    values = {n: [t.detach().clone() for t in ts] for n, ts in params.items()}
    target_values = {n: [t.detach().clone() for t in ts] for n, ts in targets.items()}
    obs = torch.randn(5, OBS)
    action_before = agent.actor(TensorDict(observation=obs, batch_size=[5])).get("action").detach()

    layout = FlatLayout.of(agent.loss)
    assert FlatLayout.of(agent.loss) is layout and layout.intact()
    total = sum(t.numel() for ts in params.values() for t in ts)
    assert all(buf.numel() == total for buf in (layout.params, layout.grads, layout.targets, layout.exp_avg))
    assert layout.ranges["actor"] == slice(0, sum(t.numel() for t in params["actor"]))
    assert layout.ranges["critic"] == slice(layout.ranges["actor"].stop, total)

    def base(t: torch.Tensor) -> int:
        return t.untyped_storage().data_ptr()

    for name in groups:
        now = list(getattr(agent.loss, f"{groups[name]}_params").values(True, True))
        assert all(a is b for a, b in zip(now, params[name], strict=True))
        offset = layout.ranges[name].start
        for p, t, v, tv in zip(params[name], targets[name], values[name], target_values[name], strict=True):
            assert base(p) == base(layout.params) and base(t) == base(layout.targets)
            # parameter i and its target at the same offset of their buffers
            assert p.data_ptr() - layout.params.data_ptr() == t.data_ptr() - layout.targets.data_ptr()
            assert p.data_ptr() == layout.params[offset:].data_ptr()
            assert torch.equal(p, v) and torch.equal(t, tv)
            assert base(layout.grad(p)) == base(layout.grads) and layout.grad(p).shape == p.shape
            offset += p.numel()
        group_params, grads, exp_avg, exp_avg_sq, steps, step = layout.groups[name]
        assert group_params.data_ptr() == layout.params[layout.ranges[name]].data_ptr()
        assert grads.numel() == exp_avg.numel() == exp_avg_sq.numel() == group_params.numel()
        assert steps.shape == (len(params[name]),) and step.data_ptr() == steps.data_ptr()
    # the same Parameter objects in the actor module, the critic module(s) and the optimisers
    assert all(a is b for a, b in zip(agent.actor.parameters(), params["actor"], strict=True))
    assert all(a is b for a, b in zip(agent.actor_optim.param_groups[0]["params"], params["actor"], strict=True))
    assert all(a is b for a, b in zip(agent.critic_optim.param_groups[0]["params"], params["critic"], strict=True))
    if kind == "ddpg":
        assert all(a is b for a, b in zip(agent.critic.parameters(), params["critic"], strict=True))
    assert all(isinstance(p, nn.Parameter) for ts in params.values() for p in ts)
    after = agent.actor(TensorDict(observation=obs, batch_size=[5])).get("action")
    assert torch.equal(after, action_before)
    with torch.no_grad():  # a write into the buffer is a write into the parameters
        layout.params[layout.ranges["actor"]].add_(1.0)
    assert torch.equal(params["actor"][0], values["actor"][0] + 1.0) and layout.intact()
    # the fast backend's stepper builds (and shares) the same kind of layout
    lean = (DDPGAgent if kind == "ddpg" else TD3Agent)(OBS, ACT, backend="fast")
    assert (
        lean.stepper.layout is FlatLayout.of(lean.loss)
        and lean.loss.__dict__["_torchrl_sc_flat"] is lean.stepper.layout
    )


@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_a_replaced_tensor_breaks_the_layout_and_the_torchrl_path_takes_over(kind, float64, caplog, monkeypatch):
    """``p.data = p.data.clone()`` leaves the layout not intact: the stepper says so once
    and runs the TorchRL loss (and SoftUpdate), which keeps training like the core's."""
    core, lean = _twins(DDPGAgent if kind == "ddpg" else TD3Agent, seed=8)
    _train([core, lean], 4, 32)
    layout = lean.stepper.layout
    for group in (
        lean.loss.actor_network_params,
        lean.loss.value_network_params if kind == "ddpg" else lean.loss.qvalue_network_params,
    ):
        p = next(iter(group.values(True, True)))
        p.data = p.data.clone()
    assert not layout.intact()
    calls = []
    method = "forward" if kind == "ddpg" else "value_loss"
    real = getattr(lean.loss, method)
    monkeypatch.setattr(lean.loss, method, lambda *a, **k: calls.append(1) or real(*a, **k))
    with logs_once(caplog, "a parameter tensor replaced"):
        _train([core, lean], 12, 32, first_seed=4)
    assert len(calls) == 12
    _assert_agents_close(lean, core, 1e-6)
    # the moved tensor is trained as well: not the value it had when it left the buffer
    assert not torch.equal(p.detach(), layout.params[layout.ranges["critic"]][: p.numel()].view(p.shape))


@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_prioritized_replay_weights_send_the_batch_to_the_torchrl_loss(kind, float64, caplog):
    """A batch with the loss's ``priority_weight`` entry (which the TorchRL losses weight
    by) runs the TorchRL loss, said once, and trains like the core's on the same batches."""
    core, lean = _twins(DDPGAgent if kind == "ddpg" else TD3Agent, seed=10)
    key = lean.loss.tensor_keys.priority_weight
    with logs_once(caplog, "prioritized-replay weights"):
        for i in range(6):
            batch = _batch(32, seed=100 + i)
            batch.set(key, torch.rand(32, generator=torch.Generator().manual_seed(i)) * 2)
            for agent in (core, lean):
                torch.manual_seed(i)
                agent.update(batch.clone())
    _assert_agents_close(lean, core, 1e-6)


# ---------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_checkpoint_round_trip_continues_bit_identically(kind):
    """state_dict -> torch.save / torch.load -> load_state_dict (into the agent itself and a
    fresh one): the layout stays intact, the loaded Adam state is re-bound to the flat
    buffers on the next step, and both continue bit-identically with a never-saved twin."""
    make = DDPGAgent if kind == "ddpg" else TD3Agent
    torch.manual_seed(9)
    saved = make(OBS, ACT, backend="fast")
    torch.manual_seed(9)
    twin = make(OBS, ACT, backend="fast")
    _train([saved, twin], 10, 32)
    buffer = io.BytesIO()
    torch.save(saved.state_dict(), buffer)
    torch.manual_seed(123)
    fresh = make(OBS, ACT, backend="fast")
    for agent in (saved, fresh):
        buffer.seek(0)
        agent.load_state_dict(torch.load(buffer, weights_only=False))
    for agent in (saved, fresh):
        layout = agent.stepper.layout
        assert layout.intact()  # values copied in, storage kept
        assert not layout.bound("critic", agent.critic_optim) and not layout.bound("actor", agent.actor_optim)
        for key, value in twin.loss.state_dict().items():
            assert torch.equal(agent.loss.state_dict()[key], value), key
    _train([saved, fresh, twin], 2, 32, first_seed=10)  # TD3: the actor's step on the 2nd
    for agent in (saved, fresh):
        assert agent.stepper.layout.bound("critic", agent.critic_optim)
        assert agent.stepper.layout.bound("actor", agent.actor_optim)
    _train([saved, fresh, twin], 19, 32, first_seed=12)
    for agent in (saved, fresh):
        _assert_agents_close(agent, twin, 0.0)  # bit-identical
        for key, value in twin.loss.state_dict().items():
            assert torch.equal(agent.loss.state_dict()[key], value), key
    steps = {float(s["step"]) for opt in _optim_states(fresh).values() for s in opt["state"].values()}
    assert steps == ({31.0} if kind == "ddpg" else {31.0, 15.0})  # TD3: actor every 2nd update


# ---------------------------------------------------------------------------- parts
@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_lean_soft_update_is_soft_update(kind, monkeypatch):
    """LeanSoftUpdate's one lerp_ over the flat buffers gives SoftUpdate's targets (and
    ``lerp(target, source, tau)``), step after step."""
    core, lean = _twins(DDPGAgent if kind == "ddpg" else TD3Agent, seed=10)
    assert type(core.target_updater) is SoftUpdate and isinstance(lean.target_updater, LeanSoftUpdate)

    def parents_step(*args):
        raise AssertionError("SoftUpdate's per-tensor step ran")

    monkeypatch.setattr(lean.target_updater, "_step", parents_step)  # the flat path only
    tau = 1 - lean.target_updater.eps
    sources = [k for k in lean.loss.state_dict() if k.split(".")[0].endswith("_params") and not k.startswith("target_")]
    for k in range(5):
        g = torch.Generator().manual_seed(k)
        with torch.no_grad():  # the sources move (in place), the same for both agents
            for key in sources:
                step = torch.randn(core.loss.state_dict()[key].shape, generator=g)
                core.loss.state_dict()[key].add_(step)
                lean.loss.state_dict()[key].add_(step)
        before = {key: v.clone() for key, v in lean.loss.state_dict().items()}
        core.target_updater.step()
        lean.target_updater.step()
        assert lean.stepper.layout.intact()
        for key, value in core.loss.state_dict().items():
            torch.testing.assert_close(lean.loss.state_dict()[key], value, rtol=1e-6, atol=1e-7, msg=key)
        for key in sources:
            expected = before[f"target_{key}"].lerp(before[key], tau)
            torch.testing.assert_close(lean.loss.state_dict()[f"target_{key}"], expected, rtol=1e-6, atol=1e-7)
            assert not torch.equal(lean.loss.state_dict()[f"target_{key}"], before[f"target_{key}"])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [0.01, 100.0])  # below and above max_norm
def test_clip_flat_is_clip_grad_norm_on_the_concatenated_tensors(scale, dtype):
    """clip_flat_ on one flat buffer = torch.nn.utils.clip_grad_norm_ on its pieces."""
    torch.manual_seed(5)
    shapes = [(200, 11), (200,), (200, 3), (300, 400), (300,), (1, 300), (1,)]
    params = [nn.Parameter(torch.zeros(s, dtype=dtype)) for s in shapes]
    for p in params:
        p.grad = torch.randn(p.shape, dtype=dtype) * scale
    flat = torch.cat([p.grad.flatten() for p in params])
    original = flat.clone()
    clip_flat_(flat, 10.0)
    norm = torch.nn.utils.clip_grad_norm_(params, 10.0)
    ref = torch.cat([p.grad.flatten() for p in params])
    if scale < 1:  # no clipping: untouched
        assert norm < 10.0 and torch.equal(flat, original) and torch.equal(ref, original)
    else:
        assert norm > 10.0
        torch.testing.assert_close(flat, ref, rtol=1e-6, atol=0)
        torch.testing.assert_close(torch.linalg.vector_norm(flat), torch.tensor(10.0, dtype=dtype), rtol=1e-5, atol=0)


def test_flat_adam_is_torch_fused_adam():
    """flat_adam_ (one _fused_adam_ call over a flat group) steps like torch.optim.Adam
    (fused), with its lr / betas / eps read at each step, through a state_dict reload, and
    refuses what it does not implement."""
    torch.manual_seed(3)
    shapes = [(5, 4), (4,), (3, 7)]
    ours = [nn.Parameter(torch.randn(s)) for s in shapes]
    theirs = [nn.Parameter(p.detach().clone()) for p in ours]
    initial = [p.detach().clone() for p in ours]
    layout = FlatLayout({"g": (ours, None)})
    kw = dict(lr=1e-2, betas=(0.8, 0.99), eps=1e-6, fused=True)
    opt, ref = torch.optim.Adam(ours, **kw), torch.optim.Adam(theirs, **kw)
    for step in range(15):
        for p, q in zip(ours, theirs):
            g = torch.randn_like(p)
            layout.grad(p).copy_(g)
            q.grad = g.clone()
        if step == 6:  # a new learning rate (as a scheduler sets it)
            opt.param_groups[0]["lr"] = ref.param_groups[0]["lr"] = 3e-3
        if step == 9:  # state replaced by a reload: re-bound on the next step
            opt.load_state_dict(copy.deepcopy(opt.state_dict()))
            assert not layout.bound("g", opt)
        assert flat_adam_(layout, "g", opt)
        ref.step()
        assert layout.bound("g", opt)
        for p, q in zip(ours, theirs):
            torch.testing.assert_close(p.detach(), q.detach(), rtol=1e-6, atol=1e-7)
    for p, q in zip(ours, theirs):
        assert int(opt.state[p]["step"]) == 15
        for key in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(opt.state[p][key], ref.state[q][key], rtol=1e-6, atol=1e-9)
    assert all((p - p0).abs().min() > 0 for p, p0 in zip(ours, initial))  # every element moved
    before = layout.params.clone()
    for other in (
        torch.optim.Adam(ours, lr=1e-2, amsgrad=True),
        torch.optim.Adam(ours, lr=1e-2, weight_decay=0.1),
        torch.optim.Adam([{"params": ours[:1]}, {"params": ours[1:]}], lr=1e-2),
        torch.optim.AdamW(ours, lr=1e-2),
        torch.optim.SGD(ours, lr=1e-2),
    ):
        assert flat_adam_(layout, "g", other) is False
    assert torch.equal(layout.params, before)


def test_td3_policy_backward_is_the_core_ones():
    """The lean policy backward (CEM-RL's actor steps, ``[m, B, d]`` inputs) gives the core
    TD3Stepper's Q_1 and action gradient, and leaves the critics' gradients alone."""
    core, lean = _twins(TD3Agent, seed=11)
    _train([core, lean], 4, 32)
    obs = torch.randn(3, 8, OBS)
    raw = torch.randn(3, 8, ACT)
    results = []
    for agent in (core, lean):
        critic = list(agent.loss.qvalue_network_params.values(True, True))
        grads = [None if p.grad is None else p.grad.clone() for p in critic]
        flat = FlatLayout.of(agent.loss).grads.clone()
        leaf = raw.clone().requires_grad_(True)
        action = torch.tanh(leaf)  # a graph behind the action, as the actors' forward gives
        action.retain_grad()
        q = agent.stepper.policy_backward(obs, action)
        results.append((q, action.grad, leaf.grad))
        # the critics stay fixed: no gradient reaches them
        for p, before in zip(critic, grads, strict=True):
            assert (p.grad is None) if before is None else torch.equal(p.grad, before)
        assert torch.equal(FlatLayout.of(agent.loss).grads, flat)
    (q_core, a_core, l_core), (q_lean, a_lean, l_lean) = results
    assert q_lean.shape == (3, 8, 1) and a_lean.shape == (3, 8, ACT)
    torch.testing.assert_close(q_lean, q_core, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a_lean, a_core, rtol=1e-4, atol=1e-8)
    torch.testing.assert_close(l_lean, l_core, rtol=1e-4, atol=1e-8)
    assert a_core.abs().max() > 0


def test_steppers_are_the_core_steppers_subclasses_and_the_backend_registers_them():
    """The fast backend's DDPG / TD3 steppers subclass the core's and are what agents get."""
    from torchrl_sc.agents.ddpg import DDPGOptimizationStepper
    from torchrl_sc.agents.td3 import TD3Stepper

    assert issubclass(LeanDDPGStepper, DDPGOptimizationStepper) and issubclass(LeanTD3Stepper, TD3Stepper)
    assert type(DDPGAgent(OBS, ACT).stepper) is LeanDDPGStepper and type(TD3Agent(OBS, ACT).stepper) is LeanTD3Stepper
    assert DDPGAgent(OBS, ACT).backend == "fast" and DDPGAgent(OBS, ACT, backend="core").backend == "core"
    assert type(DDPGAgent(OBS, ACT, backend="core").stepper) is DDPGOptimizationStepper


class _CatGelu(nn.Module):
    """A critic on ``cat(obs, action)`` with a GELU: not what the lean passes cover."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(OBS + ACT, 32), nn.GELU(), nn.Linear(32, 1))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], -1))


def test_unsupported_networks_log_once_and_run_the_torchrl_loss(caplog, monkeypatch):
    """A DDPGLoss whose critic the lean passes do not cover: the lean stepper says so once
    (INFO) and its updates are the core stepper's (the TorchRL loss)."""
    from torchrl.modules import ValueOperator
    from torchrl.objectives import DDPGLoss, ValueEstimators

    from torchrl_sc.agents.ddpg import DDPGOptimizationStepper
    from torchrl_sc.optim import make_adam

    def build(stepper_cls):
        torch.manual_seed(12)
        actor = make_actor(OBS, ACT)
        critic = ValueOperator(_CatGelu(), in_keys=["observation", "action"])
        loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=0.99)
        updater = stepper_cls.make_target_updater(loss, 0.05)
        optims = [
            make_adam(getattr(loss, f"{k}_params").values(True, True), 1e-3) for k in ("actor_network", "value_network")
        ]
        return loss, stepper_cls(loss, *optims), updater

    ref_loss, ref, ref_updater = build(DDPGOptimizationStepper)
    with logs_once(caplog, "not a Linear / LayerNorm / ELU-ReLU-Tanh MLP or TwoStreamCritic"):
        loss, stepper, updater = build(LeanDDPGStepper)
        assert not stepper.fused and stepper.layout is None
        calls = []
        real = loss.forward
        monkeypatch.setattr(loss, "forward", lambda *a, **k: calls.append(1) or real(*a, **k))
        for i in range(3):
            batch = _batch(16, seed=i)
            out, out_ref = stepper.step(None, batch.clone()), ref.step(None, batch.clone())
            updater.step(), ref_updater.step()
            torch.testing.assert_close(out["loss_value"], out_ref["loss_value"])
    assert calls == [1, 1, 1]
    for key, value in ref_loss.state_dict().items():
        torch.testing.assert_close(loss.state_dict()[key], value, msg=key)
