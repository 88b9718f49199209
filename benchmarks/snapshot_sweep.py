"""Copy a sweep folder's small outputs into a results folder and write its report there.

What is copied: ``sweep.json`` and, per run folder, ``config.json``, ``progress.csv``,
``summary.json``, ``timing.json``, ``sessions.json``, the exported actors' specs
(``champion.json``, ``rl_actor.json``, ``cem_mean.json``) and the ``scalars/`` CSVs; never
checkpoints, weights (``*.pt``), replay buffers, logs or videos. Files the run no longer has
are removed from the copy, so a snapshot is always one moment of the sweep. Then
``torchrl-sc report DST`` writes ``DST/report.md`` and ``DST/figures/``.

Usage::

    python benchmarks/snapshot_sweep.py runs/hopper-1m benchmarks/results/paper/hopper-1m

``--restore`` goes the other way, for a sweep that outlives its machine: the completed runs
of a results folder (and its ``sweep.json``, whose history the sweep then goes on) are
copied into a (new) sweep folder, so that the sweep run there skips them and starts the
others (their checkpoints were never committed; a run that did not complete starts over)::

    python benchmarks/snapshot_sweep.py --restore benchmarks/results/paper/walker2d-1m runs/walker2d-1m

Run it with the working directory outside the repository if mujoco is imported (it writes
``MUJOCO_LOG.TXT`` into the working directory); the report itself does not step envs.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

RUN_FILES = (
    "config.json",
    "progress.csv",
    "summary.json",
    "timing.json",
    "sessions.json",
    "champion.json",
    "rl_actor.json",
    "cem_mean.json",
)


def snapshot(src: Path, dst: Path) -> list[Path]:
    """Copy the small outputs of the sweep folder ``src`` into ``dst``; returns the run folders copied."""
    if not (src / "sweep.json").is_file():
        raise SystemExit(f"error: src: {src} has no sweep.json (not a sweep folder)")
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src / "sweep.json", dst / "sweep.json")
    runs = sorted(p for p in src.iterdir() if p.is_dir() and (p / "config.json").is_file())
    for run in runs:
        out = dst / run.name
        out.mkdir(exist_ok=True)
        for name in RUN_FILES:
            if (run / name).is_file():
                shutil.copy2(run / name, out / name)
            elif (out / name).exists():
                (out / name).unlink()
        if (out / "scalars").exists():
            shutil.rmtree(out / "scalars")
        for csv in sorted((run / "scalars").glob("**/*.csv")):
            target = out / csv.relative_to(run)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(csv, target)
    return runs


def _completed(run: Path) -> bool:
    try:
        return json.loads((run / "summary.json").read_text()).get("status") == "completed"
    except (OSError, ValueError):
        return False


def restore(results: Path, sweep_dir: Path) -> list[Path]:
    """Copy the completed runs of the results folder ``results`` into ``sweep_dir`` (their
    small outputs: what :func:`snapshot` copied), and its ``sweep.json`` where ``sweep_dir``
    has none, so that the sweep run there checks its grid against it and appends its
    invocation to the same ``history`` (without it the next snapshot's ``sweep.json`` would
    list only the invocations since the restore); returns the run folders written. A run
    folder or ``sweep.json`` already in ``sweep_dir`` is left alone."""
    if not results.is_dir():
        raise SystemExit(f"error: results: {results} is not a folder")
    runs = sorted(p for p in results.iterdir() if p.is_dir() and _completed(p))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    if (results / "sweep.json").is_file() and not (sweep_dir / "sweep.json").exists():
        shutil.copy2(results / "sweep.json", sweep_dir / "sweep.json")
    written = []
    for run in runs:
        out = sweep_dir / run.name
        if out.exists():
            print(f"kept {out} (already there)")
            continue
        shutil.copytree(run, out)
        written.append(out)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("src", type=Path, help="the sweep folder (with sweep.json)")
    parser.add_argument("dst", type=Path, help="the results folder to copy into")
    parser.add_argument("--no-report", action="store_true", help="copy only")
    parser.add_argument(
        "--restore",
        action="store_true",
        help="copy the completed runs of src (a results folder) into dst (a sweep folder)",
    )
    args = parser.parse_args(argv)
    if args.restore:
        written = restore(args.src.absolute(), args.dst.absolute())
        print(f"restored {len(written)} completed run folders into {args.dst}")
        return 0
    runs = snapshot(args.src.absolute(), args.dst.absolute())
    print(f"copied {len(runs)} run folders into {args.dst}")
    if args.no_report:
        return 0
    from torchrl_sc.lab.report import report_command

    return report_command([str(args.dst.absolute())])


if __name__ == "__main__":
    sys.exit(main())
