"""RL update throughput of the DDPG and TD3 updates, every implementation in the same
process and the same repeats (updates/s):

* ``fast``: ``DDPGAgent`` / ``TD3Agent`` with the fast backend (``torchrl_sc.fast.enable()``:
  the fused steppers, LeanAdam, ForeachSoftUpdate; ``--kernels`` adds the C kernels);
* ``core``: the same agents with ``backend="core"``: TorchRL ``DDPGLoss`` / ``TD3Loss`` +
  OptimizationStepper + ``torch.optim.Adam(fused=True)`` + ``SoftUpdate``;
* ``compiled``: the core DDPG update through ``torch.compile`` (``compile=True``; the
  first update compiles, excluded from the timing); TD3 has no compiled path;
* ``hand``: the same architectures as plain ``nn.Module`` s with a CleanRL-style eager loop.

DDPG has the critic of ``--critic`` (``authors``, the default: the two-stream critic with
LayerNorm of the authors' code; ``text``: the paper's ``concat(s, a)`` MLP); TD3 always has
CEM-RL's ``text`` critic. All sample their batch from the same pre-filled tensors. Each
repeat runs every path back to back, the order rotated per repeat, and the ratios are
medians over repeats of the ratio within a repeat (this shared VM's speed drifts up to 2x
within minutes, so rates from different moments do not compare). The headline ``ratio`` is
DDPG fast / compiled. Each rate is also given as a fraction of the GEMM-bound rate (the
update's matmul FLOPs over this machine's fp32 GEMM throughput, 4096 x 400 x 300, measured
on the same device).

``--device`` (default ``auto``: cuda when present) is where every network, optimizer state,
replay tensor and sampled batch lives; clocks are read after a GPU sync and the device (and
the GPU's name) is in the JSON's machine info. On CUDA, ``--kernels`` is skipped (the fast
backend's C kernels run on CPU only; one printed line, listed under ``skipped``) and the
fast path runs without them; the fast path's LeanAdam step is CPU only too, so there it
takes torch's fused Adam step (the library warns once).

    python benchmarks/rl_update.py            # several minutes (compiles once)
    python benchmarks/rl_update.py --quick
    python benchmarks/rl_update.py --quick --device cpu
    python benchmarks/rl_update.py --critic text --kernels --device cpu

Writes ``benchmarks/results/rl_update_<critic>[_kernels][_quick].json`` (``_kernels`` only
when the C kernels ran).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import statistics
import sys
import time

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


def time_updates(step, n: int) -> float:
    synchronize()
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    synchronize()
    return n / (time.perf_counter() - t0)


def bench(kind: str, batch: int, n: int, repeats: int, data, critic: str, device: str = "cpu") -> dict:
    gen = torch.Generator(device=device).manual_seed(0)  # batch indices drawn where the data lives
    size = data["s"].shape[0]
    if kind == "ddpg":
        agents = {
            "fast": DDPGAgent(OBS, ACT, critic=critic, backend="fast", device=device),
            "core": DDPGAgent(OBS, ACT, critic=critic, backend="core", device=device),
            "compiled": DDPGAgent(OBS, ACT, critic=critic, backend="core", compile=True, device=device),
        }
        hand = HandDDPG(twin=False, policy_delay=1, tau=0.001, critic=critic, device=device)
    else:
        agents = {
            "fast": TD3Agent(OBS, ACT, backend="fast", device=device),
            "core": TD3Agent(OBS, ACT, backend="core", device=device),
        }
        hand = HandDDPG(twin=True, policy_delay=2, tau=0.005, device=device)
    assert agents["fast"].stepper.fused and not agents["core"].stepper.fused

    def agent_step(agent):
        def step():
            idx = torch.randint(size, (batch,), generator=gen, device=device)
            agent.update(td_batch(data, idx))

        return step

    def hand_step():
        idx = torch.randint(size, (batch,), generator=gen, device=device)
        hand.update(data["s"][idx], data["a"][idx], data["r"][idx], data["s2"][idx], data["term"][idx])

    steps = {name: agent_step(agent) for name, agent in agents.items()} | {"hand": hand_step}
    synchronize()
    t0 = time.perf_counter()
    for step in steps.values():  # warm-up; compiles the compiled path
        time_updates(step, 20)
    synchronize()
    warmup_s = time.perf_counter() - t0
    names = list(steps)
    rates: dict[str, list[float]] = {name: [] for name in names}
    for i in range(repeats):
        for name in names[i % len(names) :] + names[: i % len(names)]:  # rotated order
            rates[name].append(time_updates(steps[name], n))

    def paired(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(rates[a], rates[b]))

    med = {name: statistics.median(r) for name, r in rates.items()}
    out = {
        "paired_ratios": {
            f"{a}/{b}": paired(a, b)
            for a, b in itertools.permutations(names, 2)
            if a != "hand" and (b in ("core", "hand") or a == "fast")
        },
        "updates_per_s": med,
        "runs": rates,
        "warmup_s": warmup_s,
    }
    out["ratio"] = out["paired_ratios"]["fast/compiled" if "compiled" in names else "fast/core"]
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
    for kind, batch, twin, actor_step in (("ddpg", 128, False, 1.0), ("td3", 100, True, 0.5)):
        critic = args.critic if kind == "ddpg" else "text"
        res = bench(kind, batch, n, repeats, data, critic, device)
        flops = update_flops(batch, twin, actor_step, critic)
        bound = gemm * 1e9 / flops
        res.update(
            {
                "critic": critic,
                "batch": batch,
                "mflop_per_update": flops / 1e6,
                "gemm_bound_updates_per_s": bound,
                "fraction_of_gemm_bound": {name: rate / bound for name, rate in res["updates_per_s"].items()},
            }
        )
        out[kind] = res
        rates = ", ".join(f"{name} {rate:.0f}/s" for name, rate in res["updates_per_s"].items())
        ratios = ", ".join(f"{k} {v:.2f}" for k, v in res["paired_ratios"].items())
        print(f"{kind} ({critic} critic, {device}): {rates}; paired {ratios}; GEMM-bound {bound:.0f}/s", flush=True)
    payload = {
        "ratio": out["ddpg"]["ratio"],
        "ratio_definition": f"DDPG updates/s of the fast backend / of torch.compile of the core TorchRL update (same nets: "
        f"the {args.critic} critic; batch 128), median over repeats of the ratio within a repeat",
        "critic": args.critic,
        "device": device,
        "kernels": args.kernels,
        "skipped": skipped,
        "td3_ratio": out["td3"]["ratio"],
        "td3_ratio_definition": "TD3 updates/s fast / core (no compiled TD3 path)",
        "fp32_gemm_gflops": gemm,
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
