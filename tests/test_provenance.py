"""Provenance: the commit behind a run, per session, and the report naming every commit a
sweep ran on (``torchrl_sc.lab.provenance``)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
from pathlib import Path

import pytest

import torchrl_sc.lab.provenance as provenance
from torchrl_sc.lab.provenance import record_session, run_commits, source_commit
from torchrl_sc.lab.report.document import _sweep_commits
from torchrl_sc.versions import cpu

ROOT = Path(provenance.__file__).resolve().parents[2]  # torchrl_sc/lab/provenance.py


def _git(*args: str, cwd: Path) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def test_source_commit_is_this_checkouts_head():
    try:
        toplevel = Path(_git("rev-parse", "--show-toplevel", cwd=ROOT)).resolve()
    except (OSError, subprocess.CalledProcessError):
        toplevel = None
    if toplevel != ROOT:  # an installed copy: no commit of its own
        assert source_commit() is None
        return
    head = _git("rev-parse", "HEAD", cwd=ROOT)
    assert source_commit() in (head, head + "+dirty")


def test_a_repository_that_merely_encloses_the_package_is_not_its_source(tmp_path):
    """A venv inside some project's repository: site-packages sits in that work tree, but
    the installed package is not that repository's code."""
    repo = tmp_path / "project"
    pkg = repo / ".venv" / "lib" / "site-packages" / "torchrl_sc" / "lab"
    pkg.mkdir(parents=True)
    shutil.copy(provenance.__file__, pkg / "provenance.py")
    _git("init", "-q", cwd=repo)
    (repo / "f.txt").write_text("x")
    _git("add", "f.txt", cwd=repo)
    _git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x", cwd=repo)
    spec = importlib.util.spec_from_file_location("installed_provenance", pkg / "provenance.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.source_commit() is None
    # and the same file at the top of its own repository names that repository's HEAD
    own = tmp_path / "own"
    (own / "torchrl_sc" / "lab").mkdir(parents=True)
    shutil.copy(provenance.__file__, own / "torchrl_sc" / "lab" / "provenance.py")
    _git("init", "-q", cwd=own)
    _git("add", ".", cwd=own)
    _git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x", cwd=own)
    spec = importlib.util.spec_from_file_location("own_provenance", own / "torchrl_sc" / "lab" / "provenance.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.source_commit() == _git("rev-parse", "HEAD", cwd=own)


def test_sessions_accumulate_and_commits_are_distinct_in_order(tmp_path, monkeypatch):
    for frames, commit in [(0, "aaa"), (5000, "aaa"), (9000, "bbb+dirty")]:
        monkeypatch.setattr(provenance, "source_commit", lambda c=commit: c)
        entry = record_session(tmp_path, frames=frames)
        assert entry["commit"] == commit and entry["versions"]["torchrl_sc"]
        assert entry["cpu"] == cpu()  # floats round per CPU: which one ran
    sessions = json.loads((tmp_path / "sessions.json").read_text())
    assert [s["frames"] for s in sessions] == [0, 5000, 9000]
    assert run_commits(tmp_path) == ["aaa", "bbb+dirty"]
    assert not list(tmp_path.glob(".*.tmp"))
    (tmp_path / "sessions.json").write_text("{not json")
    assert run_commits(tmp_path) == []  # unreadable: no commit claimed


def test_report_names_every_commit_of_a_sweeps_history(tmp_path):
    (tmp_path / "sweep.json").write_text(
        json.dumps({"commit": "ccc", "history": [{"commit": "aaa"}, {"commit": "bbb"}, {"commit": "ccc"}]})
    )
    assert _sweep_commits(tmp_path) == ["ccc", "aaa", "bbb"]


# tiny runs with a checkpoint after every generation (as tests/test_sweep.py's)
TINY = [
    "env=Hopper-v5",
    "pop_size=3",
    "trials=1",
    "test_episodes=1",
    "buffer_size=600",
    "batch_size=64",
    "learning_starts=200",
    "updates_per_frame=0.25",
    "sc.min_real_buffer=100",
    "checkpoint_every=1gen",
]


@pytest.mark.slow  # two sweeps of a real run, ~20-30 s
def test_a_sweep_run_twice_records_both_invocations_and_which_frames_each_wrote(tmp_path, monkeypatch, capsys):
    """Invocation 1 trains the run to the end; its later checkpoints are then lost and the
    run marked interrupted (as a run killed after its first checkpoint would be, bar the
    rows), so invocation 2 resumes it from the first checkpoint. sweep.json lists both,
    with commit, dirty flag, the run each started and when each ended; the run's
    sessions.json says where each session started; the report splits the frames by it."""
    from torchrl_sc.cli import main
    from torchrl_sc.lab.report import write_report

    monkeypatch.chdir(tmp_path)  # MuJoCo's log, if any, lands here
    sweep_dir = tmp_path / "s"
    args = ["sweep", f"sweep_dir={sweep_dir}", "algo=erl", "seed=0", "frames=600", "refresh=60", *TINY]
    assert main(args) == 0
    run = sweep_dir / "Hopper-v5__erl__0"
    checkpoints = sorted((run / "checkpoints").glob("checkpoint-*"))
    assert len(checkpoints) >= 2
    for extra in checkpoints[1:]:
        shutil.rmtree(extra)
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps(summary | {"status": "interrupted"}))
    assert main(args) == 0
    assert "1 to resume" in capsys.readouterr().out

    history = provenance.invocations(sweep_dir)
    assert len(history) == 2
    for h in history:
        assert h["runs"] == ["Hopper-v5__erl__0"] and h["ended"] is not None
        assert h["dirty"] == provenance.is_dirty(h["commit"])
    raw = json.loads((sweep_dir / "sweep.json").read_text())["history"]
    assert all({"time", "ended", "commit", "dirty", "command", "runs"} <= set(h) for h in raw)
    sessions = json.loads((run / "sessions.json").read_text())
    first = int(checkpoints[0].name.split("-")[-1])
    assert [s["frames"] for s in sessions] == [0, first]
    last = json.loads((run / "summary.json").read_text())["frames"]
    ranges = provenance.session_ranges(run, last)
    assert [(r["from"], r["to"]) for r in ranges] == [(0, first), (first, last)]

    text = write_report(sweep_dir, tmp_path / "r", reps=100, points=10).read_text()
    section = text.split("## Provenance: which code wrote which frames", 1)[1]
    assert "`sweep.json` records 2 invocation(s) of the sweep:" in section
    rows = [line for line in section.splitlines() if line.startswith("| `") and "Hopper-v5__erl__0" in line]
    assert len(rows) == 2, section
    for line, r, k in zip(rows, ranges, ("#1", "#2")):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1:3] == ["Hopper-v5__erl__0", f"{r['from']:,}-{r['to']:,}"] and cells[4] == k
        sha = str(r["commit"]).split("+")[0][:10]
        assert cells[0].startswith(f"`{sha}`") if r["commit"] else cells[0] == "not recorded"
    assert "- sweep folder: `../s` (relative to this report)" in text


def test_sessions_are_matched_to_the_invocation_that_started_them(tmp_path):
    """A legacy history entry (no runs, no end: it counts as ended when the next began)
    matches by time only, a recorded one by run name and time; a session no invocation
    lists is said to be started by hand."""
    from torchrl_sc.lab.report.runs import find_runs, group_runs
    from torchrl_sc.lab.report.sections.provenance import provenance_section

    history = [
        {"time": "2026-01-01T10:00:00+0000", "commit": "aaa"},  # written by older code
        {"time": "2026-01-01T12:00:00+0000", "ended": "2026-01-01T13:00:00+0000", "commit": "bbb+dirty", "runs": ["r"]},
    ]
    (tmp_path / "sweep.json").write_text(json.dumps({"history": history}))
    for name, sessions in {
        "r": [("2026-01-01T10:00:05+0000", 0, "aaa"), ("2026-01-01T12:00:03+0000", 400, "bbb+dirty")],
        "q": [("2026-01-01T12:30:00+0000", 0, "ccc")],  # in #2's window, but #2 did not start q
    }.items():
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"env": "Hopper-v5", "algo": "erl", "seed": len(name)}))
        (d / "progress.csv").write_text("generation,frames,champion_return\n1,300,1.0\n2,900,2.0\n")
        entries = [{"started": t, "frames": f, "commit": c} for t, f, c in sessions]
        (d / "sessions.json").write_text(json.dumps(entries))
    text = provenance_section(tmp_path, group_runs(find_runs(tmp_path)))
    assert "| #1 | 2026-01-01T10:00:00+0000 | not recorded | `aaa` | no | not recorded |" in text
    assert "| #2 | 2026-01-01T12:00:00+0000 | 2026-01-01T13:00:00+0000 | `bbb` +dirty | yes | r |" in text
    assert "| `aaa` | r | 0-400 | 2026-01-01T10:00:05+0000 | #1 (by time) |" in text
    assert "| `bbb` +dirty | r | 400-900 | 2026-01-01T12:00:03+0000 | #2 |" in text
    # #1 has no recorded end: it counts as ended when #2 began, so it did not start q either
    assert "| `ccc` | q | 0-900 | 2026-01-01T12:30:00+0000 | no recorded invocation (started by hand?) |" in text
