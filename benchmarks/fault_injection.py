"""Fault injection: runs killed with ``kill -9`` at random points and resumed end bit-identical.

For each algorithm, one reference run goes uninterrupted. A second run with the same seed and
options is killed with SIGKILL again and again and resumed each time with
``torchrl-sc train resume=RUN_DIR``: at random instants, and the instant a checkpoint write has
begun (its hidden staging folder appears), so some kills land mid-write. The replay buffer is
small enough to wrap. At the end the two runs' ``progress.csv``, ``summary.json``, scalar logs
(less the wall-clock ones) and every tensor of their final checkpoints (parameters, optimiser
moments, replay rows, generator and RNG states) must be equal.

    python benchmarks/fault_injection.py                       # erl, serl-g, cemrl; 12 kills each
    python benchmarks/fault_injection.py --algos erl --kills 4 --quick

Writes ``benchmarks/results/fault_injection.json`` (``--quick``: ``fault_injection_quick.json``).
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import START_COMMIT, machine_info, write_result

ROOT = Path(__file__).resolve().parent.parent
BASE = [
    "env=Hopper-v5",
    "pop_size=4",
    "trials=1",
    "test_episodes=1",
    "buffer_size=2000",
    "batch_size=64",
    "learning_starts=300",
    "progress_bar=false",
    "checkpoint_every=1gen",
]
EXTRA = {"serl-g": ["sc.min_real_buffer=300", "sc.k=1000"], "serl-i": ["sc.min_real_buffer=300", "sc.k=1000"]}
WALL_CLOCK = ("time/", "sc/eval_time", "sc/accuracy_time")


def _cli(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "torchrl_sc.cli", "train", *args]


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchrl_sc_inductor"))
    return env


def _run_dir(log_dir: Path) -> Path | None:
    runs = [p for p in log_dir.iterdir() if p.is_dir()] if log_dir.is_dir() else []
    return runs[0] if runs else None


def _staging(run_dir: Path) -> bool:
    folder = run_dir / "checkpoints"
    return folder.is_dir() and any(".durable-" in p.name for p in folder.iterdir())


def _has_checkpoint(run_dir: Path | None) -> bool:
    folder = None if run_dir is None else run_dir / "checkpoints"
    return folder is not None and folder.is_dir() and any(p.name.startswith("checkpoint-") for p in folder.iterdir())


def _files(run_dir: Path) -> dict[str, str]:
    names = ["progress.csv", "summary.json"]
    names += [str(p.relative_to(run_dir)) for p in sorted(run_dir.glob("scalars/**/*.csv"))]
    return {n: (run_dir / n).read_text() for n in names if not any(w in n for w in WALL_CLOCK)}


def _tensors(run_dir: Path):
    from torchrl_sc.checkpoint import checkpoint_tensors, latest_checkpoint

    return checkpoint_tensors(latest_checkpoint(run_dir))


def kill_and_resume(algo: str, frames: int, kills: int, seed: int, work: Path, rng: random.Random) -> dict:
    args = [f"algo={algo}", f"frames={frames}", f"seed={seed}", *BASE, *EXTRA.get(algo, [])]
    t0 = time.perf_counter()
    ref = subprocess.run(_cli([*args, f"log_dir={work / 'alone'}"]), env=_env(), capture_output=True, text=True)
    ref_wall = time.perf_counter() - t0
    if ref.returncode != 0:
        raise RuntimeError(f"{algo}: the reference run failed:\n{ref.stderr[-2000:]}")
    log_dir = work / "killed"
    events: list[dict] = []
    run_dir: Path | None = None
    cmd = _cli([*args, f"log_dir={log_dir}"])
    for k in range(kills):
        proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        mid_write = k % 3 == 2  # every third kill waits for a checkpoint write to begin
        delay = rng.uniform(0.3, 1.0) * ref_wall / max(2, kills // 2)
        start = time.perf_counter()
        while proc.poll() is None:
            run_dir = run_dir or _run_dir(log_dir)
            elapsed = time.perf_counter() - start
            if mid_write and _has_checkpoint(run_dir) and _staging(run_dir):
                break
            if not mid_write and elapsed >= delay and _has_checkpoint(run_dir):
                break
            time.sleep(0.001 if mid_write else 0.02)
        finished = proc.poll() is not None
        if not finished:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        was_writing = run_dir is not None and _staging(run_dir)
        events.append(
            {
                "kill": k + 1,
                "after_s": round(time.perf_counter() - start, 3),
                "during_checkpoint_write": was_writing,
                "run_had_finished": finished,
            }
        )
        if finished:
            break
        cmd = _cli([f"resume={run_dir}"])
    final = subprocess.run(cmd, env=_env(), capture_output=True, text=True)
    if final.returncode != 0:
        raise RuntimeError(f"{algo}: the final resume failed:\n{final.stderr[-2000:]}")
    assert run_dir is not None
    alone = _run_dir(work / "alone")
    assert alone is not None
    files_a, files_b = _files(alone), _files(run_dir)
    tensors_a, tensors_b = _tensors(alone), _tensors(run_dir)
    import torch

    diff_files = sorted(n for n in files_a.keys() | files_b.keys() if files_a.get(n) != files_b.get(n))
    diff_tensors = sorted(
        n
        for n in tensors_a.keys() | tensors_b.keys()
        if n not in tensors_a or n not in tensors_b or not torch.equal(tensors_a[n], tensors_b[n])
    )
    return {
        "algo": algo,
        "frames": frames,
        "kills": len([e for e in events if not e["run_had_finished"]]),
        "kills_during_checkpoint_write": sum(e["during_checkpoint_write"] for e in events),
        "identical": not diff_files and not diff_tensors,
        "files_compared": len(files_a),
        "tensors_compared": len(tensors_a),
        "differing_files": diff_files,
        "differing_tensors": diff_tensors[:20],
        "reference_wall_s": round(ref_wall, 1),
        "events": events,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", nargs="+", default=["erl", "serl-g", "cemrl"])
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--kills", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="2,000 frames, 4 kills")
    args = parser.parse_args()
    frames, kills = (2000, 4) if args.quick else (args.frames, args.kills)
    rng = random.Random(args.seed)
    results = []
    for algo in args.algos:
        work = Path(tempfile.mkdtemp(prefix=f"fault_{algo}_"))
        try:
            res = kill_and_resume(algo, frames, kills, args.seed, work, rng)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        print(
            f"{algo}: {res['kills']} kills ({res['kills_during_checkpoint_write']} during a checkpoint write), "
            f"identical={res['identical']} ({res['files_compared']} files, {res['tensors_compared']} tensors)",
            flush=True,
        )
        results.append(res)
    ok = all(r["identical"] for r in results)
    path = write_result(
        "fault_injection_quick" if args.quick else "fault_injection",
        {
            "ratio": sum(r["identical"] for r in results) / len(results),
            "ratio_means": "runs bit-identical after kill -9 and resume",
            "results": results,
            "machine": machine_info(),
            "commit": START_COMMIT,
        },
    )
    print(f"wrote {path}")
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
