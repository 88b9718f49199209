"""RL update throughput of the DDPG and TD3 updates, every implementation in the same
process and the same repeats (updates/s):

* ``fast``: ``DDPGAgent`` / ``TD3Agent`` with the fast backend (``torchrl_sc.fast.enable()``:
  the lean steppers of :mod:`torchrl_sc.fast.steppers`: flat buffers, hand-written passes,
  one fused Adam call per network, one lerp for the targets);
* ``core``: the same agents with ``backend="core"``: TorchRL ``DDPGLoss`` / ``TD3Loss`` +
  OptimizationStepper + ``torch.optim.Adam(fused=True)`` + ``SoftUpdate``;
* ``compiled``: the core DDPG update through ``torch.compile`` (``compile=True``; the
  first update compiles, excluded from the timing); TD3 has no compiled path;
* ``hand``: the same architectures as plain ``nn.Module`` s with a CleanRL-style eager loop;
* ``--against COMMIT ...``: the default agents of each older commit (its own fast path, if
  any), in a child process that imports that commit's library from a git worktree and runs
  its updates on the same data whenever this process asks, alternating with the paths above
  (the ratios are within a repeat, as for the others).

DDPG has the critic of ``--critic`` (``authors``, the default: the two-stream critic with
LayerNorm of the authors' code; ``text``: the paper's ``concat(s, a)`` MLP); TD3 always has
CEM-RL's ``text`` critic. All sample their batch from the same pre-filled tensors. Each
repeat runs every path back to back, the order rotated per repeat, and the ratios are
medians over repeats of the ratio within a repeat (this shared VM's speed drifts up to 2x
within minutes, so rates from different moments do not compare). The headline ``ratio`` is
DDPG fast / core.

**The GEMM bound at the same shapes**: one fast update is replayed under a dispatch mode
that records every aten op; its matrix products (``mm`` / ``addmm`` / ``bmm`` /
``baddbmm``, with their shapes and strides) are then timed alone, each on its own inputs, in
the same process and repeat; their sum is the time the update would take if nothing but
its GEMMs cost anything. The JSON gives, per path, the share of that bound it reaches, the
number of aten ops one fast update dispatches (views included) and how many are GEMMs.
(``fp32_gemm_gflops``: one large 4096 x 400 x 300 product, for reference.)

``--device`` (default ``auto``: cuda when present) is where every network, optimizer state,
replay tensor and sampled batch lives; clocks are read after a GPU sync and the device (and
the GPU's name) is in the JSON's machine info. On CUDA, ``fast`` replays each lean update as
a CUDA graph (the lean steppers' default there) and ``fast_eager`` is the same update with
``cuda_graph = False``; the GEMM bound and the op count come from the eager one. On CUDA, ``--kernels`` is skipped (the fast
backend's C kernels run on CPU only; one printed line, listed under ``skipped``).

    python benchmarks/rl_update.py            # several minutes (compiles once)
    python benchmarks/rl_update.py --quick
    python benchmarks/rl_update.py --no-compile --against 5d0651e 9f07682 --critic text

Writes ``benchmarks/results/rl_update_<critic>[_kernels][_quick].json`` (``_kernels`` only
when the C kernels ran).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from _common import (
    CPU_ONLY_KERNELS,
    add_device_argument,
    gemm_gflops,
    on_cuda,
    skip_on_device,
    synchronize,
    use_device,
    write_result,
)
from tensordict import TensorDict
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

import torchrl_sc.fast
from torchrl_sc import DDPGAgent, TD3Agent
from torchrl_sc.agents.ddpg import make_critic
from torchrl_sc.flops import forward_flops
from torchrl_sc.population import make_actor_net

OBS, ACT = 11, 3  # Hopper-v5


def update_flops(batch: int, twin: bool, actor_step: float, critic: str) -> float:
    """Matmul FLOPs of one update (Appendix C's convention, :mod:`torchrl_sc.flops`).
    Critic step: target actor fwd, target critic fwd, critic fwd, critic bwd (2x fwd: input
    and weight grads), per critic. Actor step: actor fwd + critic fwd, critic bwd to the
    input (1x) + actor bwd (2x)."""
    c, a = forward_flops(make_critic(OBS, ACT, arch=critic)), forward_flops(make_actor_net(OBS, ACT))
    k = 2 if twin else 1
    critic_step = a + k * c + k * c + k * 2 * c
    actor = a + c + c + 2 * a
    return batch * (critic_step + actor_step * actor)


class HandCritic(nn.Module):
    """The text's ``concat(s, a) -> 400 -> 300 -> 1`` ELU critic."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(OBS + ACT, 400), nn.ELU(), nn.Linear(400, 300), nn.ELU(), nn.Linear(300, 1))

    def forward(self, s, a):
        return self.net(torch.cat([s, a], -1))


class HandAuthorsCritic(nn.Module):
    """The authors' critic as their code writes it (SERL core/ddpg.py), with nn.LayerNorm."""

    def __init__(self) -> None:
        super().__init__()
        self.w_state_l1, self.w_action_l1 = nn.Linear(OBS, 200), nn.Linear(ACT, 200)
        self.w_l2, self.lnorm2, self.w_out = nn.Linear(400, 300), nn.LayerNorm(300), nn.Linear(300, 1)

    def forward(self, s, a):
        out = torch.cat([F.elu(self.w_state_l1(s)), F.elu(self.w_action_l1(a))], -1)
        return self.w_out(F.elu(self.lnorm2(self.w_l2(out))))


class HandDDPG:
    """CleanRL-style DDPG update (ddpg_continuous_action.py), ERL's critic clipping."""

    def __init__(
        self, twin: bool = False, policy_delay: int = 1, tau: float = 0.001, critic: str = "text", device: str = "cpu"
    ) -> None:
        self.actor = make_actor_net(OBS, ACT).to(device)
        self.actor_t = copy.deepcopy(self.actor)
        make = HandAuthorsCritic if critic == "authors" else HandCritic
        self.qs = nn.ModuleList([make() for _ in range(2 if twin else 1)]).to(device)
        self.qs_t = copy.deepcopy(self.qs)
        self.a_opt = torch.optim.Adam(self.actor.parameters(), lr=5e-5)
        self.q_opt = torch.optim.Adam(self.qs.parameters(), lr=5e-4)
        self.twin, self.delay, self.tau, self.n = twin, policy_delay, tau, 0

    def update(self, s, a, r, s2, term):
        with torch.no_grad():
            a2 = self.actor_t(s2)
            if self.twin:
                a2 = (a2 + (torch.randn_like(a2) * 0.2).clamp(-0.5, 0.5)).clamp(-1, 1)
            q2 = torch.stack([q(s2, a2) for q in self.qs_t]).min(0).values
            y = r + 0.99 * (1 - term) * q2
        q_loss = sum(((q(s, a) - y) ** 2).mean() for q in self.qs)
        self.q_opt.zero_grad()
        q_loss.backward()
        if not self.twin:
            nn.utils.clip_grad_norm_(self.qs.parameters(), 10)
        self.q_opt.step()
        self.n += 1
        if self.n % self.delay == 0:
            a_loss = -self.qs[0](s, self.actor(s)).mean()
            self.a_opt.zero_grad()
            a_loss.backward()
            self.a_opt.step()
            with torch.no_grad():
                for p, tp in zip(self.actor.parameters(), self.actor_t.parameters()):
                    tp.data.copy_(self.tau * p.data + (1 - self.tau) * tp.data)
                for p, tp in zip(self.qs.parameters(), self.qs_t.parameters()):
                    tp.data.copy_(self.tau * p.data + (1 - self.tau) * tp.data)


def make_data(n: int = 20_000, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Pre-filled replay tensors on ``device`` (drawn on the CPU: the same data on any device)."""
    data = {
        "s": torch.randn(n, OBS),
        "a": torch.rand(n, ACT) * 2 - 1,
        "r": torch.randn(n, 1),
        "s2": torch.randn(n, OBS),
        "term": (torch.rand(n, 1) < 0.01).float(),
    }
    return {k: v.to(device) for k, v in data.items()}


def td_batch(data, idx) -> TensorDict:
    b = len(idx)
    return TensorDict(
        {
            "observation": data["s"][idx],
            "action": data["a"][idx],
            ("next", "observation"): data["s2"][idx],
            ("next", "reward"): data["r"][idx],
            ("next", "done"): data["term"][idx].bool(),
            ("next", "terminated"): data["term"][idx].bool(),
        },
        batch_size=[b],
    )


_GEMMS = ("aten.mm.", "aten.addmm.", "aten.addmm_.", "aten.bmm.", "aten.baddbmm.", "aten.baddbmm_.")


class _Record(TorchDispatchMode):
    """Every aten op dispatched, and the GEMMs with their arguments."""

    def __init__(self) -> None:
        super().__init__()
        self.ops, self.gemms = 0, []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        self.ops += 1
        if str(func).startswith(_GEMMS):
            self.gemms.append((func, args, kwargs))
        return func(*args, **kwargs)


def _gemm_flops(func, args) -> int:
    name = str(func)
    a, b = (args[1], args[2]) if name.startswith(("aten.addmm", "aten.baddbmm")) else (args[0], args[1])
    return 2 * a.shape[-2] * a.shape[-1] * b.shape[-1] * (a.shape[0] if a.ndim == 3 else 1)


def gemm_bound(step, updates: int, n: int = 100) -> dict:
    """Replay ``updates`` calls of ``step`` recording its aten ops, then time each recorded
    GEMM alone (its own inputs, same shapes and strides, ``n`` times): the GEMM-bound time
    of one update and what it is made of."""
    rec = _Record()
    with rec:
        for _ in range(updates):
            step()
    seconds = flops = 0.0
    shapes = []
    for func, args, kwargs in rec.gemms:
        # in-place / out= products write into their own copies: the timing does not touch the agent
        args = tuple(a.clone() if isinstance(a, torch.Tensor) and i == 0 else a for i, a in enumerate(args))
        kwargs = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()}
        for _ in range(5):
            func(*args, **kwargs)
        synchronize()
        t0 = time.perf_counter()
        for _ in range(n):
            func(*args, **kwargs)
        synchronize()
        dt = (time.perf_counter() - t0) / n
        seconds += dt
        flops += _gemm_flops(func, args)
        shapes.append([str(func), [list(a.shape) for a in args if isinstance(a, torch.Tensor)], dt * 1e6])
    return {
        "gemm_bound_ms": seconds / updates * 1e3,
        "gemm_mflop": flops / updates / 1e6,
        "gemm_gflops_at_these_shapes": flops / seconds / 1e9,
        "aten_ops_per_update": rec.ops / updates,
        "gemms_per_update": len(rec.gemms) / updates,
        "gemms_us": shapes,
    }


# the child of ``--against``: an older commit's default agents, timed when the parent asks
CHILD = r"""
import sys, time, json, torch
torch.set_num_threads(int(sys.argv[1]))
try:
    from torchrl_sc import backends
    backends.select("fast")
except (ImportError, AttributeError, ValueError):
    try:
        import torchrl_sc.fast
        torchrl_sc.fast.enable()
    except ImportError:
        pass
from tensordict import TensorDict
from torchrl_sc import DDPGAgent, TD3Agent
critic = sys.argv[2]
torch.manual_seed(0)
data = {"s": torch.randn(20000, 11), "a": torch.rand(20000, 3) * 2 - 1, "r": torch.randn(20000, 1),
        "s2": torch.randn(20000, 11), "term": (torch.rand(20000, 1) < 0.01).float()}
try:
    ddpg = DDPGAgent(11, 3, critic=critic)
except TypeError:  # before the critic choice: the text critic only
    ddpg = DDPGAgent(11, 3) if critic == "text" else None
agents = {"ddpg": ddpg, "td3": TD3Agent(11, 3)}
gen = torch.Generator().manual_seed(0)
def batch(b):
    idx = torch.randint(20000, (b,), generator=gen)
    return TensorDict({"observation": data["s"][idx], "action": data["a"][idx],
        ("next", "observation"): data["s2"][idx], ("next", "reward"): data["r"][idx],
        ("next", "done"): data["term"][idx].bool(), ("next", "terminated"): data["term"][idx].bool()}, batch_size=[b])
print(json.dumps({k: None if a is None else type(a.stepper).__name__ for k, a in agents.items()}), flush=True)
for line in sys.stdin:
    kind, n, b = line.split()
    agent = agents[kind]
    t0 = time.perf_counter()
    for _ in range(int(n)):
        agent.update(batch(int(b)))
    print(int(n) / (time.perf_counter() - t0), flush=True)
"""


class Against:
    """An older commit's library in a child process (a git worktree on ``PYTHONPATH``, this
    virtual environment), timing its default agents' updates on request."""

    def __init__(self, rev: str, critic: str, threads: int, tmp: Path) -> None:
        root = Path(__file__).resolve().parent.parent
        self.rev, self.tree = rev, tmp / rev
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(self.tree), rev], cwd=root, check=True)
        env = dict(os.environ, PYTHONPATH=str(self.tree), OMP_NUM_THREADS=str(threads))
        self.proc = subprocess.Popen(
            [sys.executable, "-c", CHILD, str(threads), critic],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=tmp,
        )
        self.steppers = json.loads(self.proc.stdout.readline())

    def rate(self, kind: str, n: int, batch: int) -> float:
        self.proc.stdin.write(f"{kind} {n} {batch}\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self, root: Path) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)
        subprocess.run(["git", "worktree", "remove", "--force", str(self.tree)], cwd=root, check=False)


def time_updates(step, n: int) -> float:
    synchronize()
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    synchronize()
    return n / (time.perf_counter() - t0)


def bench(
    kind: str,
    batch: int,
    n: int,
    repeats: int,
    data,
    critic: str,
    device: str = "cpu",
    *,
    compiled: bool = True,
    against: list[Against] = (),
) -> dict:
    gen = torch.Generator(device=device).manual_seed(0)  # batch indices drawn where the data lives
    size = data["s"].shape[0]
    if kind == "ddpg":
        agents = {
            "fast": DDPGAgent(OBS, ACT, critic=critic, backend="fast", device=device),
            "core": DDPGAgent(OBS, ACT, critic=critic, backend="core", device=device),
        }
        if compiled:
            agents["compiled"] = DDPGAgent(OBS, ACT, critic=critic, backend="core", compile=True, device=device)
        hand = HandDDPG(twin=False, policy_delay=1, tau=0.001, critic=critic, device=device)
    else:
        agents = {
            "fast": TD3Agent(OBS, ACT, backend="fast", device=device),
            "core": TD3Agent(OBS, ACT, backend="core", device=device),
        }
        hand = HandDDPG(twin=True, policy_delay=2, tau=0.005, device=device)
    assert agents["fast"].stepper.fused and not agents["core"].stepper.fused
    if on_cuda():  # "fast" replays the lean update as a CUDA graph; "fast_eager" launches its ops
        make = DDPGAgent if kind == "ddpg" else TD3Agent
        agents["fast_eager"] = make(
            OBS, ACT, **({"critic": critic} if kind == "ddpg" else {}), backend="fast", device=device
        )
        agents["fast_eager"].stepper.cuda_graph = False

    def agent_step(agent):
        def step():
            idx = torch.randint(size, (batch,), generator=gen, device=device)
            agent.update(td_batch(data, idx))

        return step

    def hand_step():
        idx = torch.randint(size, (batch,), generator=gen, device=device)
        hand.update(data["s"][idx], data["a"][idx], data["r"][idx], data["s2"][idx], data["term"][idx])

    steps = {name: agent_step(agent) for name, agent in agents.items()} | {"hand": hand_step}
    measures = {name: (lambda k, step=step: time_updates(step, k)) for name, step in steps.items()}
    for child in against:
        if child.steppers.get(kind) is not None:
            measures[child.rev] = lambda k, child=child: child.rate(kind, k, batch)
    synchronize()
    t0 = time.perf_counter()
    for measure in measures.values():  # warm-up; compiles the compiled path
        measure(20)
    synchronize()
    warmup_s = time.perf_counter() - t0
    names = list(measures)
    rates: dict[str, list[float]] = {name: [] for name in names}
    bounds: list[dict] = []
    for i in range(repeats):
        for name in names[i % len(names) :] + names[: i % len(names)]:  # rotated order
            rates[name].append(measure_rate := measures[name](n))
            del measure_rate
        # the ops of the eager lean update (a graph's replay dispatches none); TD3: an actor step every 2
        bounds.append(gemm_bound(steps["fast_eager" if "fast_eager" in steps else "fast"], 2 if kind == "td3" else 1))

    def paired(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(rates[a], rates[b]))

    bound_ms = [b["gemm_bound_ms"] for b in bounds]
    med = {name: statistics.median(r) for name, r in rates.items()}
    out = {
        "paired_ratios": {
            f"{a}/{b}": paired(a, b)
            for a, b in itertools.permutations(names, 2)
            if a != "hand" and (b in ("core", "hand") or a == "fast")
        },
        "updates_per_s": med,
        "ms_per_update": {name: 1e3 / rate for name, rate in med.items()},
        # per repeat: the bound measured in that repeat over the path's time in that repeat
        "share_of_gemm_bound": {
            name: statistics.median(b * r / 1e3 for b, r in zip(bound_ms, rates[name])) for name in names
        },
        "gemm_bound_ms": statistics.median(bound_ms),
        "gemm_bound_per_repeat_ms": bound_ms,
        **{k: v for k, v in bounds[-1].items() if k != "gemm_bound_ms"},
        "runs": rates,
        "warmup_s": warmup_s,
        "against_steppers": {child.rev: child.steppers.get(kind) for child in against},
    }
    out["ratio"] = out["paired_ratios"]["fast/core"]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--critic", choices=["authors", "text"], default="authors", help="DDPG's critic (TD3: always text)"
    )
    parser.add_argument(
        "--kernels", action="store_true", help="the fast path with the fast backend's C kernels (CPU only)"
    )
    parser.add_argument("--no-compile", action="store_true", help="leave out the compiled core DDPG path")
    parser.add_argument("--against", nargs="*", default=[], metavar="COMMIT", help="older commits' default agents")
    add_device_argument(parser)
    args = parser.parse_args(argv)
    device = use_device(args.device)  # a bad or unavailable device fails here, in one line, before any work
    skipped = []
    if args.kernels and on_cuda():
        skipped.append(skip_on_device("--kernels: the fast path with the C kernels", CPU_ONLY_KERNELS))
        args.kernels = False  # the fast path runs without them, on the GPU
    torchrl_sc.fast.enable(kernels=args.kernels)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    n, repeats = (30, 2) if args.quick else (100, 15)
    data = make_data(device=device)
    gemm = statistics.median(gemm_gflops() for _ in range(5))  # on ``device``
    out: dict = {}
    root = Path(__file__).resolve().parent.parent
    tmp = Path(tempfile.mkdtemp(prefix="rl_update_"))
    against = [Against(rev, args.critic, args.threads, tmp) for rev in args.against]
    try:
        for kind, batch, twin, actor_step in (("ddpg", 128, False, 1.0), ("td3", 100, True, 0.5)):
            critic = args.critic if kind == "ddpg" else "text"
            res = bench(kind, batch, n, repeats, data, critic, device, compiled=not args.no_compile, against=against)
            flops = update_flops(batch, twin, actor_step, critic) / 1e6
            res.update({"critic": critic, "batch": batch, "mflop_per_update_formula": flops})
            out[kind] = res
            ms = ", ".join(f"{name} {v:.2f} ms" for name, v in res["ms_per_update"].items())
            ratios = ", ".join(f"{k} {v:.2f}" for k, v in res["paired_ratios"].items())
            share = ", ".join(f"{k} {v:.2f}" for k, v in res["share_of_gemm_bound"].items())
            print(
                f"{kind} ({critic} critic, {device}): {ms}; paired {ratios}; GEMM bound at these shapes "
                f"{res['gemm_bound_ms']:.2f} ms ({res['gemms_per_update']:.0f} GEMMs, {res['gemm_mflop']:.1f} MFLOP), "
                f"share of it {share}; {res['aten_ops_per_update']:.0f} aten ops per fast update",
                flush=True,
            )
    finally:
        for child in against:
            child.close(root)
        shutil.rmtree(tmp, ignore_errors=True)  # the worktrees' parent folder
    payload = {
        "ratio": out["ddpg"]["ratio"],
        "ratio_definition": f"DDPG updates/s of the fast backend / of the core TorchRL update (same nets: the "
        f"{args.critic} critic; batch 128), median over repeats of the ratio within a repeat",
        "critic": args.critic,
        "device": device,
        "kernels": args.kernels,
        "skipped": skipped,
        "td3_ratio": out["td3"]["ratio"],
        "td3_ratio_definition": "TD3 updates/s fast / core (text critic, batch 100)",
        "against": args.against,
        "fp32_gemm_gflops_4096x400x300": gemm,
        "updates_per_repeat": n,
        "repeats": repeats,
        "threads": args.threads,
        **out,
    }
    name = f"rl_update_{args.critic}" + ("_kernels" if args.kernels else "") + ("_quick" if args.quick else "")
    path = write_result(name, payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
