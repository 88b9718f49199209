"""The lean update replayed as a CUDA graph (``torchrl_sc.fast.graphs``: each update of the
lean steppers through tensordict's ``CudaGraphModule`` where the networks live on a GPU).

On the CPU, always: a stand-in for ``CudaGraphModule`` that keeps its contract (the warmup
calls run the function; the capture call runs it once, on copies of the inputs; each later
call copies its inputs into the captured ones and runs the function on those, as a replay
runs the recorded kernels on them) and runs every call after the warmup under a dispatch
mode that fails on a host read of a tensor, which a capture refuses. The graphed agents
stay bit-identical to eager ones over many updates, through a learning-rate change and a
checkpoint load, with one capture per setting. With CUDA: the real ``CudaGraphModule``
against eager updates on the GPU. Skipped where ``torchrl_sc/fast/`` is deleted (CI's core
step)."""

from __future__ import annotations

import io
from typing import ClassVar

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_map

fast = pytest.importorskip("torchrl_sc.fast")

from _helpers import replay_batch

import torchrl_sc.fast.graphs as graphs
import torchrl_sc.fast.steppers as steppers
from torchrl_sc import DDPGAgent, TD3Agent
from torchrl_sc.fast.lean import clip_flat_

OBS, ACT = 11, 3
AGENTS = {"ddpg": DDPGAgent, "td3": TD3Agent}
#: what a CUDA-graph capture cannot contain: reads of a tensor's value on the host
HOST_READS = {torch.ops.aten._local_scalar_dense.default, torch.ops.aten.nonzero.default, torch.ops.aten.equal.default}


class _NoHostRead(TorchDispatchMode):
    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in HOST_READS:
            raise AssertionError(f"a host read inside the captured update: {func}")
        return func(*args, **(kwargs or {}))


class _CapturedOnCPU:
    """``CudaGraphModule``'s contract on the CPU (see the module's docstring)."""

    made: ClassVar[list[_CapturedOnCPU]] = []

    def __init__(self, module, warmup: int = 2, device=None) -> None:
        self.module, self.warmup, self.calls, self.inputs = module, warmup, 0, None
        _CapturedOnCPU.made.append(self)

    def __call__(self, *args):
        self.calls += 1
        if self.calls < self.warmup:
            return self.module(*args)
        with _NoHostRead():
            if self.inputs is None:  # the capture call: one real run, on copies
                self.inputs = tuple(a.clone() for a in args)
                return self.module(*(a.clone() for a in args))
            for captured, new in zip(self.inputs, args, strict=True):
                assert captured.shape == new.shape
                captured.copy_(new)
            out = self.module(*self.inputs)
        return tree_map(torch.clone, out)


@pytest.fixture
def graphs_on_cpu(monkeypatch):
    """CUDA-graph replay on the CPU layout through :class:`_CapturedOnCPU`; the clip in
    its sync-free form, as it runs on a GPU."""
    fast.enable(kernels=fast.kernels_enabled())  # conftest undoes it after each test
    _CapturedOnCPU.made = []
    monkeypatch.setattr(graphs, "CudaGraphModule", _CapturedOnCPU)
    monkeypatch.setattr(graphs.GraphedUpdates, "_graph_applies", lambda self: self.cuda_graph)
    monkeypatch.setattr(steppers, "clip_flat_", lambda g, n: clip_flat_(g, n, sync_free=True))
    return _CapturedOnCPU.made


def _twins(kind: str, seed: int = 0, device: str = "cpu"):
    """An eager and a graphed lean agent with the same initial weights."""
    agents = []
    for graphed in (False, True):
        torch.manual_seed(seed)
        agent = AGENTS[kind](OBS, ACT, backend="fast", device=device)
        assert agent.stepper.fused
        agent.stepper.cuda_graph = graphed
        agents.append(agent)
    return agents


def _train(agents, steps: int, *, first: int = 0, device: str = "cpu") -> None:
    """``steps`` updates of each agent on the same batches, TD3's smoothing noise from the
    same reseeded global stream; the updates' outputs equal across agents."""
    for i in range(first, first + steps):
        batch = replay_batch(32, OBS, ACT, seed=i, done_rate=0.1).to(device)
        outs = []
        for agent in agents:
            torch.manual_seed(1000 + i)
            outs.append(agent.update(batch.clone()))
        for out in outs[1:]:
            for key, value in outs[0].items():
                assert torch.equal(out[key], value), (key, i)


def _assert_identical(ours, ref) -> None:
    for key, value in ref.loss.state_dict().items():
        assert torch.equal(ours.loss.state_dict()[key], value), key
    for name in ("actor_optim", "critic_optim"):
        a, b = getattr(ours, name).state_dict()["state"], getattr(ref, name).state_dict()["state"]
        for i, entry in b.items():
            for key in ("exp_avg", "exp_avg_sq", "step"):
                assert torch.equal(a[i][key], entry[key]), (name, i, key)


@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_graphed_updates_are_the_eager_updates_with_no_host_read(kind, graphs_on_cpu):
    """30 updates: bit-identical to eager ones (the clip in its sync-free form, DDPG's
    critic clipped at 10 as in ERL), one capture per update function (TD3: its critic and
    its delayed actor step), every update one call of the captured function."""
    eager, graphed = _twins(kind)
    _train([eager, graphed], 30)
    _assert_identical(graphed, eager)
    calls = sorted(g.calls for g in graphs_on_cpu)
    assert calls == ([30] if kind == "ddpg" else [15, 30])
    assert all(g.inputs is not None for g in graphs_on_cpu)  # captured, then replayed


@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_a_changed_learning_rate_or_a_loaded_checkpoint_reaches_the_graph(kind, graphs_on_cpu):
    """A new learning rate is baked into a new capture (the old graph would keep the old
    one); a checkpoint loaded between updates is re-bound to the flat buffers outside the
    graph, which then updates the loaded state: bit-identical to eager agents throughout."""
    eager, graphed = _twins(kind, seed=3)
    _train([eager, graphed], 8)
    before = len(graphs_on_cpu)
    for agent in (eager, graphed):
        agent.critic_optim.param_groups[0]["lr"] *= 0.5
    _train([eager, graphed], 8, first=8)
    assert len(graphs_on_cpu) == before + 1  # the critic's function, captured again
    _assert_identical(graphed, eager)

    torch.manual_seed(77)
    other = AGENTS[kind](OBS, ACT, backend="fast")
    _train([other], 6, first=100)
    buffer = io.BytesIO()
    torch.save(other.state_dict(), buffer)
    for agent in (eager, graphed):
        buffer.seek(0)
        agent.load_state_dict(torch.load(buffer, weights_only=False))
    _train([eager, graphed], 8, first=16)
    _assert_identical(graphed, eager)
    assert graphed.stepper.layout.bound("critic", graphed.critic_optim)
    assert graphed.stepper.layout.bound("actor", graphed.actor_optim)
    assert graphed.critic_optim.param_groups[0]["lr"] == other.critic_optim.param_groups[0]["lr"]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [0.01, 100.0])  # below and above max_norm
def test_the_sync_free_clip_is_the_host_clip(scale, dtype):
    torch.manual_seed(5)
    grads = torch.randn(5_000, dtype=dtype) * scale
    host, device = grads.clone(), grads.clone()
    clip_flat_(host, 10.0, sync_free=False)
    clip_flat_(device, 10.0, sync_free=True)
    assert torch.equal(host, device)
    assert torch.equal(host, grads) == (scale < 1)


def test_graphs_apply_only_to_cuda_layouts():
    """On the CPU the lean update runs eagerly, whatever ``cuda_graph`` says."""
    fast.enable(kernels=fast.kernels_enabled())
    agent = DDPGAgent(OBS, ACT, backend="fast")
    assert agent.stepper.cuda_graph and not agent.stepper._graph_applies()
    agent.update(replay_batch(32, OBS, ACT, seed=0))
    assert agent.stepper._graphs == {}


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("kind", ["ddpg", "td3"])
def test_cuda_graph_replay_is_the_eager_update_on_the_gpu(kind):
    """The real CudaGraphModule: 100 graphed updates on the GPU against eager ones, within
    1e-6 relative (the same kernels; any difference would be the libraries' choices)."""
    fast.enable(kernels=False)
    eager, graphed = _twins(kind, device="cuda")
    assert graphed.stepper._graph_applies()
    for i in range(100):
        batch = replay_batch(128, OBS, ACT, seed=i, done_rate=0.1).to("cuda")
        for agent in (eager, graphed):
            torch.manual_seed(1000 + i)
            agent.update(batch.clone())
    assert graphed.stepper._graphs
    for key, value in eager.loss.state_dict().items():
        torch.testing.assert_close(graphed.loss.state_dict()[key], value, rtol=1e-6, atol=1e-7, msg=key)
