"""Surrogate fitness speed: ``CriticFitness`` vs the official SERL method, and vs GEMM.

For n actors and an evaluation memory of k states, Eq. 5 costs ``n * k`` actor and critic
forward passes. Measured, in the same process, medians of repeats:

* ours: ``CriticFitness(critic, k=k)`` with its defaults (128-state chunks in fp32, 512 in bf16, one batched
  actor call and one critic-kernel call per chunk, all actors at once, the first layer's
  state part once per chunk), in fp32 and in bf16 (``dtype=torch.bfloat16``);
* baseline: the authors' SERL scripts' method, a Python loop over actors, each scoring
  the states in batches of 1,024 (``actor(s)`` then ``critic(s, a)``), fp32 and bf16;
* the machine's GEMM throughput (4096 x 400 x 300, fp32 and bf16), measured for 0.25 s
  right before and right after each repeat of ours, turned into the time its FLOPs would
  take; the fraction of the GEMM rate is the median over repeats of those paired ratios.

The bf16 ranking is compared with fp32 (Spearman) on a critic trained for a few thousand
DDPG updates on real Hopper-v5 transitions of a random population (``--train-updates``).

    python benchmarks/surrogate_eval.py            # n = 10, 20; k = 5,000, 50,000; Hopper and Ant
    python benchmarks/surrogate_eval.py --quick
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from _common import gemm_gflops, write_result
from tensordict import TensorDict

from torchrl_sc import (
    CriticFitness,
    DDPGAgent,
    Population,
    PopulationCollector,
    make_actor,
    make_critic,
    native,
    spearman,
)

DIMS = {"Hopper-v5": (11, 3), "Ant-v5": (105, 8)}


def flops(n: int, k: int, obs: int, act: int) -> float:
    actor = obs * 64 + 64 * 64 + 64 * act
    critic = (obs + act) * 400 + 400 * 300 + 300
    return 2.0 * n * k * (actor + critic)


@torch.no_grad()
def per_actor_loop(pop: Population, critic, states: torch.Tensor, dtype: torch.dtype | None, batch: int = 1024) -> torch.Tensor:
    """The SERL scripts' surrogate: for each actor, Q over the states in 1,024-batches."""
    actors = [pop.individual(i).module for i in range(len(pop))]
    ctx = torch.autocast("cpu", dtype=dtype) if dtype is not None else torch.autocast("cpu", enabled=False)
    out = torch.zeros(len(actors), dtype=torch.float64)
    with ctx:
        for i, actor in enumerate(actors):
            for start in range(0, states.shape[0], batch):
                s = states[start : start + batch]
                td = TensorDict(observation=s, action=actor(s), batch_size=[s.shape[0]])
                out[i] += critic(td).get("state_action_value").sum(dtype=torch.float64)
    return (out / states.shape[0]).float()


def timed(fn, repeats: int) -> tuple[float, object]:
    fn()  # warm-up
    times, value = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), value


def timed_against_gemm(fn, gflop: float, dtype, repeats: int) -> tuple[float, object, list[float], list[float]]:
    """Median time of ``fn`` and, per repeat, the fraction of the GEMM rate it reaches,
    with the rate measured right before and right after that repeat: this VM's speed drifts
    by up to 2x within minutes, so a rate taken once per run can be off by as much."""
    fn()  # warm-up
    times, fractions, rates, value = [], [], [], None
    for _ in range(repeats):
        before = gemm_gflops(dtype, seconds=0.25, warmup=1)
        t0 = time.perf_counter()
        value = fn()
        elapsed = time.perf_counter() - t0
        rate = (before + gemm_gflops(dtype, seconds=0.25, warmup=1)) / 2
        times.append(elapsed)
        rates.append(rate)
        fractions.append(gflop / rate / elapsed)
    return statistics.median(times), value, fractions, rates


def trained_critic(updates: int, seed: int = 0):
    """A DDPG critic trained on real Hopper-v5 transitions of a random population."""
    torch.manual_seed(seed)
    obs, act = DIMS["Hopper-v5"]
    pop = Population.from_factory(lambda: make_actor(obs, act), 10)
    res = PopulationCollector("Hopper-v5", seed=seed).evaluate(pop, trials=10)
    data = res.transitions
    agent = DDPGAgent(obs, act)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        agent.update(data[torch.randint(data.shape[0], (128,), generator=gen)])
    return agent.critic, data.get("observation"), pop


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--train-updates", type=int, default=3000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    envs = ["Hopper-v5"] if args.quick else list(DIMS)
    ns = [10] if args.quick else [10, 20]
    ks = [5_000] if args.quick else [5_000, 50_000]
    repeats = 1 if args.quick else args.repeats
    gemm = {"fp32": statistics.median(gemm_gflops(torch.float32) for _ in range(3)),
            "bf16": statistics.median(gemm_gflops(torch.bfloat16) for _ in range(3))}
    cases = []
    for env in envs:
        obs, act = DIMS[env]
        critic = make_critic(obs, act)
        for n in ns:
            pop = Population.from_factory(lambda: make_actor(obs, act), n)
            for k in ks:
                states = torch.randn(k, obs)
                row = {"env": env, "n": n, "k": k, "gflop": flops(n, k, obs, act) / 1e9}
                for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
                    ours = CriticFitness(critic, k=k, dtype=dtype)
                    t_ours, f_ours, fractions, rates = timed_against_gemm(
                        lambda: ours(pop, states=states), row["gflop"], dtype, repeats
                    )
                    t_loop, f_loop = timed(lambda: per_actor_loop(pop, critic, states, dtype), repeats)
                    row[name] = {
                        "ours_s": t_ours,
                        "loop_1024_s": t_loop,
                        "gemm_gflops": statistics.median(rates),
                        "gemm_bound_s": row["gflop"] / statistics.median(rates),
                        "ours_fraction_of_gemm": statistics.median(fractions),
                        "ours_fraction_of_gemm_per_repeat": fractions,
                        "speedup_vs_loop": t_loop / t_ours,
                        "max_abs_diff_vs_loop": float((f_ours - f_loop).abs().max()),
                    }
                print(f"{env} n={n} k={k}: fp32 ours {row['fp32']['ours_s']:.3f}s loop {row['fp32']['loop_1024_s']:.3f}s "
                      f"({row['fp32']['ours_fraction_of_gemm']:.0%} of GEMM); bf16 ours {row['bf16']['ours_s']:.3f}s "
                      f"({row['bf16']['ours_fraction_of_gemm']:.0%} of bf16 GEMM)", flush=True)
                cases.append(row)

    critic, states, pop = trained_critic(200 if args.quick else args.train_updates)
    f32 = CriticFitness(critic, k=states.shape[0])(pop, states=states)
    bf = CriticFitness(critic, k=states.shape[0], dtype=torch.bfloat16)(pop, states=states)
    rho = spearman(bf, f32)
    print(f"bf16 vs fp32 ranking on a trained critic: Spearman {rho:.3f}")
    headline = max(cases, key=lambda r: (r["n"], r["k"], r["env"] == "Hopper-v5"))
    payload = {
        "ratio": headline["fp32"]["ours_fraction_of_gemm"],
        "ratio_definition": f"fp32 CriticFitness time at the GEMM rate / measured time ({headline['env']}, n={headline['n']}, k={headline['k']}); target >= 0.6",
        "bf16_fraction_of_gemm": headline["bf16"]["ours_fraction_of_gemm"],
        "speedup_vs_loop_fp32": headline["fp32"]["speedup_vs_loop"],
        "bf16_vs_fp32_spearman": rho,
        "fp32_fraction_of_gemm_min": min(r["fp32"]["ours_fraction_of_gemm"] for r in cases),
        "bf16_fraction_of_gemm_min": min(r["bf16"]["ours_fraction_of_gemm"] for r in cases),
        "speedup_vs_loop_min": {d: min(r[d]["speedup_vs_loop"] for r in cases) for d in ("fp32", "bf16")},
        "native_kernels": native.available(),
        "spearman_setup": {"critic_updates": 200 if args.quick else args.train_updates, "actors": len(pop), "states": states.shape[0]},
        "gemm_gflops_at_start": gemm,
        "repeats": repeats,
        "cases": cases,
    }
    path = write_result("surrogate_eval_quick" if args.quick else "surrogate_eval", payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
