"""Provenance: the commit behind a run, per session, and the report naming every commit a
sweep ran on (``torchrl_sc.provenance``)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
from pathlib import Path

import torchrl_sc.provenance as provenance
from torchrl_sc.provenance import record_session, run_commits, source_commit
from torchrl_sc.report.document import _sweep_commits

ROOT = Path(provenance.__file__).resolve().parents[1]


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
    pkg = repo / ".venv" / "lib" / "site-packages" / "torchrl_sc"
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
    (own / "torchrl_sc").mkdir(parents=True)
    shutil.copy(provenance.__file__, own / "torchrl_sc" / "provenance.py")
    _git("init", "-q", cwd=own)
    _git("add", ".", cwd=own)
    _git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x", cwd=own)
    spec = importlib.util.spec_from_file_location("own_provenance", own / "torchrl_sc" / "provenance.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.source_commit() == _git("rev-parse", "HEAD", cwd=own)


def test_sessions_accumulate_and_commits_are_distinct_in_order(tmp_path, monkeypatch):
    for frames, commit in [(0, "aaa"), (5000, "aaa"), (9000, "bbb+dirty")]:
        monkeypatch.setattr(provenance, "source_commit", lambda c=commit: c)
        entry = record_session(tmp_path, frames=frames)
        assert entry["commit"] == commit and entry["versions"]["torchrl_sc"]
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
