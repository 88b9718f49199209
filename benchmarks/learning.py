"""Learning-quality runs: several algorithms x seeds on one env, for a fixed frame budget.

For each (algo, seed) it trains with the library's defaults (paper presets) and records the
final and best champion test return, the real env frames spent on population evaluation,
the surrogate share of generations (S-variants), Spearman accuracy, frames/s and the share
of wall time per stage. Also measures a uniform-random-action policy on the same env. Writes
``benchmarks/results/NAME.json`` (ratio first: mean final test return of the first algo /
random policy's mean return).

    python benchmarks/learning.py --algos serl-g serl-i --name sc_learning
    python benchmarks/learning.py --algos erl --quick
    python benchmarks/learning.py --algos pderl spderl-g spderl-i --name pderl_learning
    python benchmarks/learning.py --algos cemrl scemrl-g scemrl-i --name cemrl_learning
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from _common import add_device_argument, use_device, write_result

from torchrl_sc import PopulationCollector, TrainConfig, make_trainer
from torchrl_sc.lab.training import summarize


def random_policy_returns(env: str, episodes: int, seed: int) -> list[float]:
    collector = PopulationCollector(env, seed=seed)
    action_dim = collector._get_env(1).action_spec.shape[-1]
    gen = torch.Generator().manual_seed(seed)

    def act(obs: torch.Tensor) -> torch.Tensor:
        # uniform in the actors' [-1, 1]: the collector maps it onto the env's bounds
        return torch.rand((obs.shape[0], action_dim), generator=gen) * 2 - 1

    return collector.rollout(act, episodes, store=False).returns.flatten().tolist()


def run_one(algo: str, env: str, frames: int, seed: int, device: str = "cpu") -> dict:
    cfg = TrainConfig(algo=algo, env=env, frames=frames, seed=seed, progress_bar=False, device=device)
    cfg = cfg.validate().resolved()
    trainer = make_trainer(cfg)
    t0 = time.perf_counter()
    trainer.train()
    summary = summarize(trainer, time.perf_counter() - t0)
    control = getattr(trainer, "control", None)
    if control is not None:
        total = control.surrogate_generations + control.real_generations
        summary["surrogate_share"] = control.surrogate_generations / max(1, total)
        summary["surrogate_generations"] = control.surrogate_generations
        summary["real_frames_saved_estimate"] = control.frames_saved
        summary["last_spearman"] = control.last_spearman
        summary["surrogate_eval_time_s"] = round(control.eval_time, 3)
        summary["accuracy_time_s"] = round(control.accuracy_time, 3)
    else:
        summary["surrogate_share"] = 0.0
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["erl", "serl-g", "serl-i"])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--name", default="learning")
    parser.add_argument("--quick", action="store_true", help="3k frames, one seed")
    parser.add_argument("--seed-major", action="store_true", help="run every algo on a seed before the next seed")
    add_device_argument(parser)
    args = parser.parse_args(argv)
    args.device = use_device(args.device)
    if args.quick:
        args.frames, args.seeds, args.name = 3_000, [0], args.name + "_quick"

    rand = random_policy_returns(args.env, 30, seed=12345)
    runs: dict[str, list[dict]] = {algo: [] for algo in args.algos}
    path = None
    # The JSON is rewritten after every run, so a long sweep that is stopped keeps what ran.
    order = (
        [(a, s) for s in args.seeds for a in args.algos]
        if args.seed_major
        else [(a, s) for a in args.algos for s in args.seeds]
    )
    for algo, seed in order:
        s = run_one(algo, args.env, args.frames, seed, args.device)
        print(
            f"{algo} seed {seed}: final {s['final_test_return']:.1f} final score {s['final_score']:.1f} "
            f"frames {s['frames']} pop frames {s['pop_frames']} surrogate share {s['surrogate_share']:.2f} "
            f"{s['frames_per_s']:.0f} frames/s {s['wall_time_s']:.0f} s",
            flush=True,
        )
        runs[algo].append(s)
        path = write_result(args.name, _payload(args, runs, rand))
    print(f"wrote {path}")
    return 0


def _payload(args: argparse.Namespace, runs: dict[str, list[dict]], rand: list[float]) -> dict:
    per_algo = {}
    for algo, algo_runs in runs.items():
        if not algo_runs:
            continue
        final = [r["final_test_return"] for r in algo_runs]
        per_algo[algo] = {
            "final_test_return": {"mean": statistics.fmean(final), "std": statistics.pstdev(final), "per_seed": final},
            "final_score": [r["final_score"] for r in algo_runs],
            "final_mu_return": [r.get("final_mu_return") for r in algo_runs],
            "frames": [r["frames"] for r in algo_runs],
            "pop_frames": [r["pop_frames"] for r in algo_runs],
            "surrogate_share": [r["surrogate_share"] for r in algo_runs],
            "wall_time_s": [r["wall_time_s"] for r in algo_runs],
            "seeds_done": [r["seed"] for r in algo_runs],
            "runs": algo_runs,
        }
    rand_mean = statistics.fmean(rand)
    first = next(iter(per_algo.values()))["final_test_return"]["mean"]
    return {
        "ratio": first / rand_mean if rand_mean else None,
        "ratio_definition": f"mean final {next(iter(per_algo))} champion test return / mean random-policy return",
        "env": args.env,
        "device": args.device,
        "frames": args.frames,
        "seeds": args.seeds,
        "complete": all(len(r) == len(args.seeds) for r in runs.values()),
        "random_policy_return": {"mean": rand_mean, "std": statistics.pstdev(rand), "episodes": len(rand)},
        "algos": per_algo,
    }


if __name__ == "__main__":
    sys.exit(main())
