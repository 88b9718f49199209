"""End-to-end frames/s of ERL, SERL-G and SERL-I against an older commit (issue 14's
"speed must hold": with the fast backend on, >= 0.95x of the pre-redesign commit).

The older commit is checked out in a git worktree; every run is a separate process (this
checkout, or the worktree through ``PYTHONPATH``, the same virtual environment), and the
variants alternate within each repeat so that both see the same machine state. Variants of
this checkout: the fast backend with its C kernels, the fast backend without them (the
default), the core alone (``backend=core``); the old commit runs with its own defaults. The ratio is the median over repeats of
(this variant's frames/s / the old commit's frames/s in the same repeat); the quartiles of
those paired ratios are recorded next to it (the machine's speed drifts by 10-30% over
minutes, so many short repeats say more than a few long ones).

    python benchmarks/against_commit.py --commit 7b6655f            # 5k frames, 2 repeats
    python benchmarks/against_commit.py --commit 7b6655f --quick    # 2k frames, 1 repeat
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _common import write_result

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "fast+kernels": ["backend=fast", "native_kernels=true"],
    "fast": ["backend=fast"],
    "core": ["backend=core"],
}
RUN = """
import json, sys, time
from torchrl_sc.cli import train
try:
    from torchrl_sc.configs.overrides import parse_overrides
except ImportError:  # before 6d2ce84 (the old commit)
    from torchrl_sc.configs.train import parse_overrides
cfg = parse_overrides(sys.argv[1:]).validate()
t0 = time.perf_counter()
summary = train(cfg)
print("RESULT " + json.dumps({"frames": summary["frames"], "wall": time.perf_counter() - t0,
                              "time_s": summary["time_s"]}))
"""


def start(tree: Path, options: list[str], log_dir: str, cpu: int | None = None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, "-c", RUN, *options, f"log_dir={log_dir}", "progress_bar=false", "logger=none"],
        cwd=log_dir,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=None if cpu is None else (lambda: os.sched_setaffinity(0, {cpu})),
    )


def finish(proc: subprocess.Popen, what: str) -> dict:
    stdout, stderr = proc.communicate()
    line = next((x for x in stdout.splitlines() if x.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        raise RuntimeError(f"run failed: {what}: {stderr[-2000:]}")
    out = json.loads(line[len("RESULT ") :])
    out["fps"] = out["frames"] / out["wall"]
    out["load_avg_1min_after"] = round(os.getloadavg()[0], 2)  # how shared the machine was
    return out


def run(tree: Path, options: list[str], log_dir: str) -> dict:
    return finish(start(tree, options, log_dir), f"{tree} {options}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--commit", required=True, help="the older commit to compare against")
    parser.add_argument("--algos", nargs="+", default=["erl", "serl-g", "serl-i"])
    parser.add_argument("--frames", type=int, default=5_000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--quick", action="store_true", help="2k frames, 1 repeat")
    parser.add_argument(
        "--concurrent",
        action="store_true",
        help="run each variant at the same time as the old commit, one CPU each (swapped every repeat), "
        "instead of one run after the other: both see the same machine state",
    )
    args = parser.parse_args(argv)
    variants = {v: VARIANTS[v] for v in args.variants}
    if "fast" not in variants:
        parser.error("--variants must include fast (the ratio the issue asks for)")
    if args.quick:
        args.frames, args.repeats = 2_000, 1
    old = subprocess.run(
        ["git", "rev-parse", args.commit], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    tmp = Path(tempfile.mkdtemp(prefix="torchrl_sc_against_"))
    worktree = tmp / "old"
    subprocess.run(["git", "worktree", "add", "--detach", "-q", str(worktree), old], cwd=ROOT, check=True)
    try:
        results: dict[str, dict] = {}
        for algo in args.algos:
            base = [f"algo={algo}", "env=Hopper-v5", f"frames={args.frames}", "seed=0", "trials=1"]

            def old_of(v: str) -> str:  # the old commit's runs that variant v is paired with
                return f"old beside {v}" if args.concurrent else "old"

            rows: dict[str, list[dict]] = {**{old_of(v): [] for v in variants}, **{v: [] for v in variants}}
            for r in range(args.repeats):
                if args.concurrent:  # old and each variant side by side, old's CPU alternating
                    for name, options in variants.items():
                        cpus = (0, 1) if r % 2 == 0 else (1, 0)
                        old_p = start(worktree, base, tempfile.mkdtemp(dir=tmp), cpus[0])
                        new_p = start(ROOT, base + options, tempfile.mkdtemp(dir=tmp), cpus[1])
                        rows[name].append(finish(new_p, f"{name} {base}"))
                        rows[old_of(name)].append(finish(old_p, f"old {base}"))
                        print(
                            f"{algo} repeat {r}: {name} {rows[name][-1]['fps']:.1f} frames/s beside "
                            f"old {rows[old_of(name)][-1]['fps']:.1f}",
                            flush=True,
                        )
                    continue
                order = ["old", *variants]
                random.Random(r).shuffle(order)
                for name in order:
                    log_dir = tempfile.mkdtemp(dir=tmp)
                    tree = worktree if name == "old" else ROOT
                    rows[name].append(run(tree, base + ([] if name == "old" else variants[name]), log_dir))
                    print(f"{algo} repeat {r} {name}: {rows[name][-1]['fps']:.1f} frames/s", flush=True)
            paired = {v: [n["fps"] / o["fps"] for n, o in zip(rows[v], rows[old_of(v)])] for v in variants}
            ratios = {v: statistics.median(x) for v, x in paired.items()}
            quartiles = {v: statistics.quantiles(x, n=4) if len(x) > 1 else x * 3 for v, x in paired.items()}
            results[algo] = {
                "ratio_vs_old": ratios,
                "ratio_quartiles": quartiles,
                "paired_ratios": paired,
                "runs": rows,
            }
        payload = {
            "ratio": {algo: res["ratio_vs_old"]["fast"] for algo, res in results.items()},
            "ratio_definition": "median over repeats of frames/s (this checkout, fast backend on, kernels off: the "
            "default) / frames/s (the old commit, its defaults), paired within each repeat",
            "old_commit": old,
            "frames": args.frames,
            "design": "concurrent: each variant beside the old commit, one CPU each, CPUs swapped every repeat"
            if args.concurrent
            else "sequential: one run at a time, order shuffled per repeat",
            "repeats": args.repeats,
            "results": results,
        }
        name = f"against_{old[:7]}" + ("_concurrent" if args.concurrent else "") + ("_quick" if args.quick else "")
        path = write_result(name, payload)
        print(f"wrote {path}")
        for algo, res in results.items():
            print(
                algo,
                {k: round(v, 3) for k, v in res["ratio_vs_old"].items()},
                "quartiles",
                {k: [round(q, 3) for q in v] for k, v in res["ratio_quartiles"].items()},
            )
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=ROOT, check=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
