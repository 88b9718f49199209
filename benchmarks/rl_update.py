"""RL update throughput: our DDPG and TD3 update steps vs hand-written PyTorch updates of
the same networks, batch and optimiser, in the same process (updates/s).

Ours: ``DDPGAgent.update`` and ``TD3Agent.update`` as the trainers run them (the fused path
on the TorchRL losses' parameters, ``torchrl_sc.agents.fused``; DDPG with the critic of
``--critic``: ``authors``, the default, the two-stream critic with LayerNorm of the
authors' code, or ``text``, the paper's ``concat(s, a)`` MLP; TD3 always has CEM-RL's
``text`` critic), and, as a third figure,
the same agents with ``fused=False`` (TorchRL ``DDPGLoss`` / ``TD3Loss`` +
``TD3OptimizationStepper`` + ``SoftUpdate`` executed as written).
Baseline: the same architectures as plain ``nn.Module`` s with a CleanRL-style update loop
(eager PyTorch, Adam, per-parameter soft update). Both sample their batch from the same
pre-filled tensors, so sampling cost is equal and small. The script also reports each rate
as a fraction of the GEMM-bound rate: the update's matmul FLOPs divided by this machine's
fp32 GEMM throughput measured here (4096 x 400 x 300).

Each repeat runs ours and the baseline back to back (alternating which goes first), then the
TorchRL-loss path; the ratio is the median over repeats of each pair's ours / baseline
(this VM's speed drifts up to 2x within minutes, so rates from different moments do not
compare), the ratio of the median rates is reported beside it.

    python benchmarks/rl_update.py            # ~2 minutes (quiet machine)
    python benchmarks/rl_update.py --quick
    python benchmarks/rl_update.py --critic text

Writes ``benchmarks/results/rl_update_<critic>[_quick].json`` (``rl_update.json`` holds the
last run before the option existed, on the text critic).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time

import torch
import torch.nn.functional as F
from _common import gemm_gflops, write_result
from tensordict import TensorDict
from torch import nn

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

    def __init__(self, twin: bool = False, policy_delay: int = 1, tau: float = 0.001, critic: str = "text") -> None:
        self.actor = make_actor_net(OBS, ACT)
        self.actor_t = copy.deepcopy(self.actor)
        make = HandAuthorsCritic if critic == "authors" else HandCritic
        self.qs = nn.ModuleList([make() for _ in range(2 if twin else 1)])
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


def make_data(n: int = 20_000) -> dict[str, torch.Tensor]:
    return {
        "s": torch.randn(n, OBS),
        "a": torch.rand(n, ACT) * 2 - 1,
        "r": torch.randn(n, 1),
        "s2": torch.randn(n, OBS),
        "term": (torch.rand(n, 1) < 0.01).float(),
    }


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
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t0)


def bench(kind: str, batch: int, n: int, repeats: int, data, critic: str) -> dict:
    gen = torch.Generator().manual_seed(0)
    size = data["s"].shape[0]
    if kind == "ddpg":
        ours, loss_path = DDPGAgent(OBS, ACT, critic=critic), DDPGAgent(OBS, ACT, critic=critic, fused=False)
        hand = HandDDPG(twin=False, policy_delay=1, tau=0.001, critic=critic)
    else:
        ours, loss_path = TD3Agent(OBS, ACT), TD3Agent(OBS, ACT, fused=False)
        hand = HandDDPG(twin=True, policy_delay=2, tau=0.005)
    assert ours.stepper.fused and not loss_path.stepper.fused

    def ours_step():
        idx = torch.randint(size, (batch,), generator=gen)
        ours.update(td_batch(data, idx))

    def loss_path_step():
        idx = torch.randint(size, (batch,), generator=gen)
        loss_path.update(td_batch(data, idx))

    def hand_step():
        idx = torch.randint(size, (batch,), generator=gen)
        hand.update(data["s"][idx], data["a"][idx], data["r"][idx], data["s2"][idx], data["term"][idx])

    for step in (ours_step, loss_path_step, hand_step):
        time_updates(step, 20)
    ours_rates, loss_rates, hand_rates = [], [], []
    for i in range(repeats):
        # ours and the baseline back to back, in alternating order: a pair sees the same
        # machine state (this VM's speed drifts up to 2x within minutes)
        if i % 2 == 0:
            ours_rates.append(time_updates(ours_step, n))
            hand_rates.append(time_updates(hand_step, n))
        else:
            hand_rates.append(time_updates(hand_step, n))
            ours_rates.append(time_updates(ours_step, n))
        loss_rates.append(time_updates(loss_path_step, n))
    o, lp, h = (statistics.median(r) for r in (ours_rates, loss_rates, hand_rates))
    paired = [a / b for a, b in zip(ours_rates, hand_rates)]
    return {"ratio": statistics.median(paired), "ratio_of_medians": o / h, "paired_ratios": paired,
            "ours_updates_per_s": o, "hand_updates_per_s": h,
            "torchrl_loss_path_updates_per_s": lp, "torchrl_loss_path_ratio": lp / h,
            "ours_runs": ours_rates, "torchrl_loss_path_runs": loss_rates, "hand_runs": hand_rates}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--critic", choices=["authors", "text"], default="authors", help="DDPG's critic (TD3: always text)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    n, repeats = (30, 2) if args.quick else (100, 15)
    data = make_data()
    gemm = statistics.median(gemm_gflops() for _ in range(5))
    out: dict = {}
    for kind, batch, twin, actor_step in (("ddpg", 128, False, 1.0), ("td3", 100, True, 0.5)):
        critic = args.critic if kind == "ddpg" else "text"
        res = bench(kind, batch, n, repeats, data, critic)
        flops = update_flops(batch, twin, actor_step, critic)
        bound = gemm * 1e9 / flops
        res.update({
            "critic": critic,
            "batch": batch,
            "mflop_per_update": flops / 1e6,
            "gemm_bound_updates_per_s": bound,
            "ours_fraction_of_gemm_bound": res["ours_updates_per_s"] / bound,
            "hand_fraction_of_gemm_bound": res["hand_updates_per_s"] / bound,
        })
        out[kind] = res
        print(f"{kind} ({critic} critic): ours {res['ours_updates_per_s']:.0f}/s, TorchRL loss path {res['torchrl_loss_path_updates_per_s']:.0f}/s, "
              f"hand-written {res['hand_updates_per_s']:.0f}/s, ratio {res['ratio']:.2f} (paired; of medians "
              f"{res['ratio_of_medians']:.2f}), GEMM-bound {bound:.0f}/s", flush=True)
    payload = {
        "ratio": out["ddpg"]["ratio"],
        "ratio_definition": f"our DDPG updates/s / hand-written eager PyTorch DDPG updates/s (same nets: the {args.critic} "
                            "critic; batch 128, Adam), median over repeats of the ratio within each back-to-back pair; "
                            "target >= 1.5",
        "critic": args.critic,
        "td3_ratio": out["td3"]["ratio"],
        "fp32_gemm_gflops": gemm,
        "updates_per_repeat": n,
        "repeats": repeats,
        "threads": args.threads,
        **out,
    }
    path = write_result(f"rl_update_{args.critic}" + ("_quick" if args.quick else ""), payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
