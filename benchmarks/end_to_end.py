"""End to end: ERL, SERL-G and SERL-I on Hopper-v5 for a fixed frame budget, against the
sum of their parts measured in isolation.

For each algorithm: wall time, frames/s and the trainer's own time split (env, updates,
surrogate, evolution, test, logging). Then each part is re-measured alone, in the same
process, on the same workload sizes:

* env: ``PopulationCollector.evaluate`` of a population of the same size, seconds per frame,
  times the run's training + test frames;
* updates: ``agent.update`` on replay batches, seconds per update, times the run's updates;
* surrogate: one ``CriticFitness`` call on the run's population and buffer, times the
  number of surrogate calls the control made (its ``eval_time`` is also reported);
* evolution: one evolution step on the run's population, times the generations.

Ratio first: SERL-I wall time / sum of its parts (target <= 1.1: the library adds at most
10% on top of the work itself).

    python benchmarks/end_to_end.py            # 30k frames each
    python benchmarks/end_to_end.py --quick    # 3k frames
    python benchmarks/end_to_end.py --against 7b6655f --frames 4000 --repeats 3

``--against COMMIT`` compares frames/s with an older commit instead (issue 14's "speed must
hold"): the older commit in a git worktree, every run its own process, alternating; the
options after it are :mod:`against_commit`'s (``--algos``, ``--frames``, ``--repeats``,
``--variants``, ``--quick``). CPU only: the pre-redesign commits have no device option.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from _common import add_device_argument, synchronize, use_device, write_result

from torchrl_sc import TrainConfig, make_trainer
from torchrl_sc.trainers.reporting import run_timings


def per_frame_env_seconds(trainer, trials: int, repeats: int = 3) -> float:
    collector = trainer.collector.collector
    pop = trainer.population
    rates = []
    for _ in range(repeats):
        synchronize()
        t0 = time.perf_counter()
        res = collector.evaluate(pop, trials, store=True)
        synchronize()
        rates.append((time.perf_counter() - t0) / max(1, res.frames))
    return statistics.median(rates)


def per_update_seconds(trainer, n: int = 200) -> float:
    rb, agent = trainer.replay_buffer, trainer.agent
    batches = [rb.sample(batch_size=trainer.config.batch_size) for _ in range(n)]
    synchronize()
    t0 = time.perf_counter()
    for b in batches:
        agent.update(b)
    synchronize()
    return (time.perf_counter() - t0) / n


def run(algo: str, frames: int, seed: int, device: str = "cpu") -> dict:
    cfg = TrainConfig(
        algo=algo, env="Hopper-v5", frames=frames, seed=seed, trials=1, progress_bar=False, logger="none", device=device
    )
    cfg = cfg.validate().resolved()
    trainer = make_trainer(cfg)
    t0 = time.perf_counter()
    trainer.train()
    synchronize()
    wall = time.perf_counter() - t0
    timings = run_timings(trainer)
    # --- the parts, alone
    env_s = per_frame_env_seconds(trainer, cfg.trials or 1)
    upd_s = per_update_seconds(trainer)
    parts = {
        "env": env_s * (trainer.collected_frames + trainer.test_frames),
        "updates": upd_s * trainer.updates_done,
    }
    control = getattr(trainer, "control", None)
    calls = 0
    if control is not None:
        calls = control.surrogate_calls
        cf = control.critic_fitness
        pop = trainer.population
        synchronize()
        t = time.perf_counter()
        if algo.endswith("-i"):
            # IC scores population + candidates (2n) and the elite (1) per preselection
            cf.evaluate(pop.cat(pop))
            cf.evaluate(pop[[0]])
            parts["surrogate"] = (time.perf_counter() - t) * calls / 2
        else:
            cf.evaluate(pop)
            parts["surrogate"] = (time.perf_counter() - t) * calls
    synchronize()
    t = time.perf_counter()
    pop_copy = trainer.population.clone()
    trainer.evolution.algorithm.step(pop_copy, torch.randn(len(pop_copy)))
    synchronize()
    parts["evolution"] = (time.perf_counter() - t) * trainer.generation
    total_parts = sum(parts.values())
    return {
        "algo": algo,
        "wall_s": wall,
        "frames": trainer.collected_frames,
        "test_frames": trainer.test_frames,
        "updates": trainer.updates_done,
        "generations": trainer.generation,
        "frames_per_s": trainer.collected_frames / wall,
        "trainer_time_split_s": timings,
        "trainer_time_share": {k: v / wall for k, v in timings.items()},
        "isolated_parts_s": parts,
        "isolated_env_s_per_frame": env_s,
        "isolated_update_s": upd_s,
        "surrogate_calls": calls,
        "surrogate_eval_time_s": getattr(control, "eval_time", 0.0),
        "sum_of_parts_s": total_parts,
        "wall_over_parts": wall / total_parts,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--frames", type=int, default=30_000)
    parser.add_argument("--algos", nargs="+", default=["erl", "serl-g", "serl-i"])
    parser.add_argument("--seed", type=int, default=0)
    add_device_argument(parser)
    parser.add_argument("--against", metavar="COMMIT", help="compare frames/s with COMMIT (against_commit.py)")
    args, rest = parser.parse_known_args(argv)
    if args.against:
        import against_commit

        quick = ["--quick"] if args.quick else []
        frames = ["--frames", str(args.frames)] if args.frames != parser.get_default("frames") else []
        return against_commit.main(["--commit", args.against, "--algos", *args.algos, *frames, *quick, *rest])
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    device = use_device(args.device)
    torch.set_num_threads(1)
    frames = 3_000 if args.quick else args.frames
    rows = {}
    for algo in args.algos:
        r = run(algo, frames, args.seed, device)
        rows[algo] = r
        print(
            f"{algo}: {r['frames_per_s']:.0f} frames/s, wall {r['wall_s']:.1f}s, parts {r['sum_of_parts_s']:.1f}s, "
            f"wall/parts {r['wall_over_parts']:.2f}",
            flush=True,
        )
    head = rows.get("serl-i") or next(iter(rows.values()))
    payload = {
        "ratio": head["wall_over_parts"],
        "ratio_definition": f"{head['algo']} wall time / sum of its parts measured alone (target <= 1.1)",
        "device": device,
        "frames_budget": frames,
        "trials": 1,
        "runs": rows,
    }
    path = write_result("end_to_end_quick" if args.quick else "end_to_end", payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
