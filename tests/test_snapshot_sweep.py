"""``benchmarks/snapshot_sweep.py``: a snapshot copies a sweep's small outputs only, and
``--restore`` brings the completed runs and the sweep's history back into a new sweep folder
(a sweep that outlives its machine), leaving what is already there alone."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _helpers import benchmark_script


@pytest.fixture(scope="module")
def snap():
    return benchmark_script("snapshot_sweep")


def _run(folder: Path, status: str) -> None:
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    (folder / "summary.json").write_text(json.dumps({"status": status}))
    (folder / "progress.csv").write_text("generation,frames\n1,10\n")
    (folder / "champion.pt").write_bytes(b"weights")
    (folder / "checkpoints").mkdir()
    (folder / "scalars" / "train").mkdir(parents=True)
    (folder / "scalars" / "train" / "loss.csv").write_text("step,value\n1,0.5\n")


def _sweep(folder: Path, history: list[str]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sweep.json").write_text(json.dumps({"runs": ["a", "b"], "history": [{"time": t} for t in history]}))


def test_a_snapshot_copies_the_small_outputs_only(snap, tmp_path):
    src, dst = tmp_path / "sweep", tmp_path / "results"
    _sweep(src, ["t0"])
    _run(src / "a", "completed")
    assert [p.name for p in snap.snapshot(src, dst)] == ["a"]
    assert sorted(p.relative_to(dst / "a").as_posix() for p in (dst / "a").rglob("*") if p.is_file()) == [
        "config.json",
        "progress.csv",
        "scalars/train/loss.csv",
        "summary.json",
    ]
    assert json.loads((dst / "sweep.json").read_text())["history"] == [{"time": "t0"}]


def test_restore_brings_back_the_completed_runs_and_the_history(snap, tmp_path):
    results, sweep_dir = tmp_path / "results", tmp_path / "new" / "sweep"
    _sweep(results, ["t0", "t1"])
    _run(results / "a", "completed")
    _run(results / "b", "interrupted")  # an unfinished run starts over: not restored
    written = snap.restore(results, sweep_dir)
    assert [p.name for p in written] == ["a"] and not (sweep_dir / "b").exists()
    assert json.loads((sweep_dir / "sweep.json").read_text())["history"] == [{"time": "t0"}, {"time": "t1"}]
    # a second restore keeps what the sweep folder has (its sweep.json may have moved on)
    _sweep(sweep_dir, ["t0", "t1", "t2"])
    assert snap.restore(results, sweep_dir) == []
    assert len(json.loads((sweep_dir / "sweep.json").read_text())["history"]) == 3


def test_restore_refuses_a_missing_results_folder(snap, tmp_path):
    with pytest.raises(SystemExit, match=r"results: .* is not a folder"):
        snap.restore(tmp_path / "nowhere", tmp_path / "sweep")
    assert not (tmp_path / "sweep").exists()
