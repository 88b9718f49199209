"""Learning check for the core issue: ERL on Hopper-v5 vs a random policy.

Runs ERL for a fixed frame budget on several seeds (sequentially, one torch thread) and a
uniform-random-action policy on the same env, and writes
``benchmarks/results/erl_learning[_quick].json``: the ratio of ERL's mean final champion
test return to the random policy's mean return first, then per-seed figures (best and final
champion test return, frames/s, share of wall time in env stepping, gradient updates,
evolution and test episodes).

    python benchmarks/erl_learning.py                 # 100k frames, seeds 0 1 2
    python benchmarks/erl_learning.py --quick         # smoke run
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from _common import add_device_argument, use_device, write_result
from learning import random_policy_returns

from torchrl_sc import make_erl_trainer
from torchrl_sc.lab.training import summarize


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--quick", action="store_true", help="3k frames, one seed")
    add_device_argument(parser)
    args = parser.parse_args()
    device = use_device(args.device)
    if args.quick:
        args.frames, args.seeds = 3_000, [0]

    runs = []
    for seed in args.seeds:
        trainer = make_erl_trainer(env=args.env, frames=args.frames, seed=seed, progress_bar=False, device=device)
        t0 = time.perf_counter()
        trainer.train()
        summary = summarize(trainer, time.perf_counter() - t0)
        print(
            f"seed {seed}: final {summary['final_test_return']:.1f} final score {summary['final_score']:.1f} "
            f"{summary['frames_per_s']:.0f} frames/s {summary['time_share']}",
            flush=True,
        )
        runs.append(summary)

    rand = random_policy_returns(args.env, 30, seed=12345)
    final = [r["final_test_return"] for r in runs]
    rand_mean = statistics.fmean(rand)
    payload = {
        "ratio": statistics.fmean(final) / rand_mean if rand_mean else None,
        "ratio_definition": "mean final ERL champion test return / mean random-policy return",
        "env": args.env,
        "device": device,
        "frames": args.frames,
        "erl_final_test_return": {"mean": statistics.fmean(final), "std": statistics.pstdev(final), "per_seed": final},
        "erl_final_score": [r["final_score"] for r in runs],
        "random_policy_return": {"mean": rand_mean, "std": statistics.pstdev(rand), "episodes": len(rand)},
        "frames_per_s": [r["frames_per_s"] for r in runs],
        "time_share": [r["time_share"] for r in runs],
        "runs": runs,
    }
    path = write_result("erl_learning_quick" if args.quick else "erl_learning", payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
