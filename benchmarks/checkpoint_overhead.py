"""What a checkpoint costs with a full 1e6-transition replay buffer (Hopper ~120 MB, Ant ~900 MB).

An ERL trainer (paper presets) is built for the env, one real generation fills the buffer's
layout, then the buffer is filled to its 1e6 capacity with random rows of that layout and a
checkpoint of the whole trainer is written ``--repeats`` times (each a new step, so each is a
full write: stage, fsync, rename, prune). The overhead of the default schedule
(``checkpoint_every=10min``) is ``write / (600 s + write)``; ``--every`` changes the period.

    python benchmarks/checkpoint_overhead.py                   # Hopper-v5 and Ant-v5
    python benchmarks/checkpoint_overhead.py --envs Hopper-v5 --quick

Writes ``benchmarks/results/checkpoint_overhead.json`` (ratio = the worst overhead).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import START_COMMIT, machine_info, write_result


def _dir_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def measure(env: str, rows: int, repeats: int, period_s: float) -> dict:
    import torch

    from torchrl_sc.checkpoint import latest_checkpoint
    from torchrl_sc.configs.overrides import parse_overrides
    from torchrl_sc.trainers.build import make_trainer

    work = Path(tempfile.mkdtemp(prefix="ckpt_overhead_"))
    try:
        cfg = parse_overrides([f"env={env}", "algo=erl", "trials=1", "progress_bar=false", "buffer_size=1000000"])
        trainer = make_trainer(cfg.validate(), run_dir=work / "run")
        batch = trainer.collector.collect()
        rb = trainer.replay_buffer
        rb.extend(batch)
        chunk = 100_000
        template = batch[:1].expand(chunk).clone()
        gen = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        while len(rb) < rows:
            n = min(chunk, rows - len(rb))
            data = template[:n].clone()
            for key in ("observation", ("next", "observation"), "action"):
                if key in data.keys(True):
                    data.set(key, torch.randn(data.get(key).shape, generator=gen))
            rb.extend(data)
        fill_s = time.perf_counter() - t0
        row_bytes = sum(v.element_size() * v[0].numel() for v in rb.storage._storage.values(True, True))
        hook = trainer.checkpointer
        writes = []
        for _ in range(repeats):
            trainer.collected_frames += 1  # a new step: a full write each time
            t0 = time.perf_counter()
            hook.save()
            writes.append(time.perf_counter() - t0)
        size_mb = _dir_mb(latest_checkpoint(work / "run"))
        fresh = make_trainer(cfg.validate(), run_dir=None)
        t0 = time.perf_counter()
        fresh.load_from_file(work / "run")
        load_s = time.perf_counter() - t0
        assert len(fresh.replay_buffer) == len(rb) and torch.equal(
            fresh.replay_buffer.storage._storage["observation"][-5:], rb.storage._storage["observation"][-5:]
        )
        write_s = sorted(writes)[len(writes) // 2]
        return {
            "env": env,
            "buffer_rows": len(rb),
            "buffer_mb": round(len(rb) * row_bytes / 2**20, 1),
            "checkpoint_mb": round(size_mb, 1),
            "write_s_median": round(write_s, 3),
            "write_s_all": [round(w, 3) for w in writes],
            "load_s": round(load_s, 3),
            "period_s": period_s,
            "overhead": round(write_s / (period_s + write_s), 5),
            "fill_s": round(fill_s, 1),
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["Hopper-v5", "Ant-v5"])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--every", type=float, default=600.0, help="checkpoint period in seconds (default 10 min)")
    parser.add_argument("--quick", action="store_true", help="100k rows, 2 writes")
    args = parser.parse_args()
    rows, repeats = (100_000, 2) if args.quick else (args.rows, args.repeats)
    results = []
    for env in args.envs:
        res = measure(env, rows, repeats, args.every)
        print(
            f"{env}: {res['buffer_rows']:,} rows ({res['buffer_mb']} MB), checkpoint {res['checkpoint_mb']} MB, "
            f"write {res['write_s_median']} s, load {res['load_s']} s -> {100 * res['overhead']:.2f}% "
            f"of run time at one checkpoint per {args.every:.0f} s",
            flush=True,
        )
        results.append(res)
    path = write_result(
        "checkpoint_overhead_quick" if args.quick else "checkpoint_overhead",
        {
            "ratio": max(r["overhead"] for r in results),
            "ratio_means": "worst share of run time spent writing checkpoints at the given period",
            "results": results,
            "machine": machine_info(),
            "commit": START_COMMIT,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
