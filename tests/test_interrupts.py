"""SIGINT / SIGTERM stop a run cleanly (checkpoint, summary, exit code, how to resume); a
failed checkpoint write leaves the previous one; a damaged checkpoint is a one-line error;
two runs with the same seed are the same."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchrl_sc import checkpoint as ckpt_mod
from torchrl_sc import cli
from torchrl_sc.checkpoint import CheckpointError, checkpoint_tensors, latest_checkpoint
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.trainers.build import make_trainer

ROOT = Path(__file__).resolve().parent.parent
TINY = ["env=Hopper-v5", "pop_size=3", "trials=1", "test_episodes=1", "buffer_size=5000", "progress_bar=false"]


def _run_dir(log_dir: Path) -> Path:
    (run,) = [p for p in log_dir.iterdir() if p.is_dir()]
    return run


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_at_the_generation_end_with_a_checkpoint(tmp_path, sig, code):
    log_dir = tmp_path / "runs"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = ["algo=erl", "frames=200000", f"log_dir={log_dir}", "checkpoint_every=off", *TINY]
    proc = subprocess.Popen(
        [sys.executable, "-m", "torchrl_sc.cli", "train", *args],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # wait for two generations, so that the handler is installed and a generation ended
        # (a signal sent before the handler is installed kills the process: returncode -sig);
        # on a quiet machine ~10 s, on one whose cores other runs hold it can take minutes
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            runs = list(log_dir.glob("*/progress.csv")) if log_dir.is_dir() else []
            if runs and len(runs[0].read_text().splitlines()) >= 3:
                break
            time.sleep(0.1)
        else:
            _out, err = proc.communicate(timeout=10) if proc.poll() is not None else ("", "")
            pytest.fail(f"the run wrote no two generations within 600 s (returncode {proc.poll()}): {err[-2000:]}")
        proc.send_signal(sig)
        _out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    run_dir = _run_dir(log_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] == signal.Signals(sig).name
    assert summary["frames"] < 200000
    lines = [line for line in err.splitlines() if "resume with" in line]
    assert len(lines) == 1 and f"torchrl-sc train resume={run_dir}" in lines[0]
    assert "Traceback" not in err
    saved = json.loads((latest_checkpoint(run_dir) / "manifest.json").read_text())["metadata"]
    assert saved["generation"] == summary["generations"]  # the checkpoint is the stopped state


def _cfg(log_dir: Path, *extra: str):
    return parse_overrides(
        ["algo=serl-g", "frames=700", f"log_dir={log_dir}", "sc.min_real_buffer=100", "sc.k=1000", *TINY, *extra]
    )


def test_same_seed_same_run(tmp_path):
    a = cli.train(_cfg(tmp_path / "a"))
    b = cli.train(_cfg(tmp_path / "b"))
    run_a, run_b = Path(a["run_dir"]), Path(b["run_dir"])
    for name in ("progress.csv", "summary.json"):
        assert (run_a / name).read_text() == (run_b / name).read_text()
    ta, tb = checkpoint_tensors(latest_checkpoint(run_a)), checkpoint_tensors(latest_checkpoint(run_b))
    assert ta.keys() == tb.keys() and all((ta[k] == tb[k]).all() for k in ta)
    c = cli.train(_cfg(tmp_path / "c", "seed=1"))
    assert (Path(c["run_dir"]) / "progress.csv").read_text() != (run_a / "progress.csv").read_text()


def test_a_failed_checkpoint_write_keeps_the_previous_one(tmp_path, monkeypatch):
    trainer = make_trainer(_cfg(tmp_path, "checkpoint_every=off").validate(), run_dir=tmp_path / "run")
    trainer.train()
    first = latest_checkpoint(tmp_path / "run")
    trainer.collected_frames += 1  # a new step, so the next save is a new checkpoint

    def crash(path):
        raise OSError("disk full")

    monkeypatch.setattr(ckpt_mod, "_fsync", crash)
    with pytest.raises(OSError, match="disk full"):
        trainer.save_trainer(force_save=True)
    assert latest_checkpoint(tmp_path / "run") == first
    assert [p.name for p in (tmp_path / "run" / "checkpoints").iterdir()] == [first.name]  # nothing half-written
    fresh = make_trainer(_cfg(tmp_path, "checkpoint_every=off").validate(), run_dir=None)
    fresh.load_from_file(tmp_path / "run")
    assert fresh.generation == trainer.generation


def test_a_truncated_checkpoint_is_a_one_line_error(tmp_path, capsys):
    summary = cli.train(_cfg(tmp_path, "checkpoint_every=off"))
    run_dir = Path(summary["run_dir"])
    payloads = sorted(latest_checkpoint(run_dir).glob("components/*/state.tdc"))
    victim = max(payloads, key=lambda p: p.stat().st_size)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    before = sorted(p.name for p in run_dir.iterdir())
    with pytest.raises(CheckpointError, match="is damaged"):
        cli.train(resume=run_dir)
    assert cli.main(["train", f"resume={run_dir}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: resume:")
    assert sorted(p.name for p in run_dir.iterdir()) == before
