"""Seeded short runs of all 13 algorithms on both backends, recorded as fixtures, so that a
change that must not move the numbers (a redesign, a refactor) is proven by comparing the
same runs' result files byte for byte.

Each fixture is one JSON file per (algorithm, seed, backend) under ``tests/fixtures/numbers/``:
``progress.csv``, ``summary.json`` without its wall-clock and provenance fields, and every
scalar file except the wall-clock ones, as text. ``meta.json`` names the commit and the CPU
they were recorded on: float results are exact only on the CPU that recorded them (another
GEMM kernel rounds differently), so a comparison against them must skip, saying so, on
another CPU. The comparison test lands with the recorded fixtures (they are recorded from a
worktree of the commit whose numbers are the reference, on an otherwise idle machine).

Record (from the repository root, on the commit whose numbers are the reference)::

    python -m tests.numbers_fixtures            # ~10-20 min on 2 cores
    python -m tests.numbers_fixtures fast       # one backend's fixtures only (the other's stand)
    python -m tests.numbers_fixtures scemrl-g   # one algorithm's (both backends)
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from tests._helpers import TINY_RUN
from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.versions import cpu

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "numbers"
ALGOS = tuple(ALGORITHMS)  # the library's one catalogue of the 13 algorithms
SEEDS = (0, 1)
BACKENDS = {"fast": "backend=fast", "core": "backend=core"}
TINY = ["frames=2000", *TINY_RUN, "checkpoint_every=off"]
# what changes from one run of the same seed to the next, or names the code rather than the numbers
SUMMARY_SKIP = ("commit", "dirty", "run_dir", "checkpoint", "wall_time_s", "frames_per_s", "time_s", "time_share")
SCALAR_SKIP = ("time/", "time_", "sc/eval_time", "sc/accuracy_time")


def name(algo: str, seed: int, backend: str) -> str:
    return f"{algo}__{seed}__{backend}"


def options(algo: str, seed: int, backend: str, log_dir: Path) -> list[str]:
    return [f"algo={algo}", f"seed={seed}", BACKENDS[backend], f"log_dir={log_dir}", *TINY]


def run_files(algo: str, seed: int, backend: str) -> dict[str, Any]:
    """Run one fixture's training in this process and return its result files."""
    from torchrl_sc import cli
    from torchrl_sc.configs.overrides import parse_overrides

    with tempfile.TemporaryDirectory() as tmp:
        cfg = parse_overrides(options(algo, seed, backend, Path(tmp))).validate()
        summary = cli.train(cfg)
        if summary.get("status") != "completed":
            raise RuntimeError(f"{name(algo, seed, backend)}: status {summary.get('status')!r}")
        (run,) = [p for p in Path(tmp).iterdir() if p.is_dir()]
        written = json.loads((run / "summary.json").read_text())
        scalars = {
            str(p.relative_to(run / "scalars")): p.read_text()
            for p in sorted((run / "scalars").glob("**/*.csv"))
            if not any(s in str(p.relative_to(run / "scalars")) for s in SCALAR_SKIP)
        }
        return {
            "progress.csv": (run / "progress.csv").read_text(),
            "summary.json": {k: v for k, v in written.items() if k not in SUMMARY_SKIP},
            "scalars": scalars,
        }


def commit() -> str:
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=False)
    dirty = subprocess.run(
        ["git", "-C", str(root), "status", "--porcelain", "--", "torchrl_sc"],
        capture_output=True,
        text=True,
        check=False,
    )
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def main() -> None:
    import torch

    torch.set_num_threads(1)
    FIXTURES.mkdir(parents=True, exist_ok=True)
    backends = [a for a in sys.argv[1:] if a in BACKENDS] or list(BACKENDS)
    algos = [a for a in sys.argv[1:] if a in ALGOS] or list(ALGOS)
    unknown = sorted(set(sys.argv[1:]) - set(BACKENDS) - set(ALGOS))
    if unknown:
        raise SystemExit(f"arguments must be backends {sorted(BACKENDS)} or algorithms {list(ALGOS)}, got {unknown}")
    meta_file = FIXTURES / "meta.json"
    meta = json.loads(meta_file.read_text()) if meta_file.exists() else {}
    if meta.get("cpu") not in (None, cpu()) and (set(backends) != set(BACKENDS) or set(algos) != set(ALGOS)):
        raise SystemExit(f"the other backend's fixtures were recorded on {meta['cpu']!r}, this CPU is {cpu()!r}")
    for algo in algos:
        for seed in SEEDS:
            for backend in backends:
                files = run_files(algo, seed, backend)
                (FIXTURES / f"{name(algo, seed, backend)}.json").write_text(json.dumps(files, indent=1, sort_keys=True))
                print(f"recorded {name(algo, seed, backend)}", flush=True)
    recorded = meta.get("recorded", {b: meta.get("commit") for b in BACKENDS if meta.get("commit")})
    if set(algos) == set(ALGOS):
        recorded.update({b: commit() for b in backends})
    else:  # some algorithms' fixtures only: say which
        recorded.update({f"{a}/{b}": commit() for a in algos for b in backends})
    meta = {
        "commit": commit(),
        "recorded": recorded,
        "cpu": cpu(),
        "torch": torch.__version__,
        "python": sys.version.split()[0],
    }
    (FIXTURES / "meta.json").write_text(json.dumps(meta, indent=1))
    print(f"meta: {meta}")


if __name__ == "__main__":
    main()
