"""``benchmarks/ic_pool_probe.py`` on a tiny SERL-I run: the pool is the population plus
the candidates, the surrogate's kept set is its best n - 1, the ratio and the Spearman
figures follow from the per-member numbers it writes, and the run folder is left as it was."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _helpers import benchmark_script
from scipy.stats import spearmanr

from torchrl_sc.cli import train
from torchrl_sc.configs.overrides import parse_overrides

TINY = [
    "env=Hopper-v5",
    "pop_size=4",
    "trials=1",
    "test_episodes=1",
    "buffer_size=2000",
    "batch_size=16",
    "learning_starts=100",
    "updates_per_frame=0.1",
    "progress_bar=false",
    "checkpoint_every=1gen",
    "sc.min_real_buffer=100",
    "sc.k=300",
]


@pytest.fixture(scope="module")
def probe():
    return benchmark_script("ic_pool_probe")


def test_probe_on_a_tiny_serl_i_run(probe, tmp_path, monkeypatch):
    summary = train(parse_overrides(["algo=serl-i", "frames=900", f"log_dir={tmp_path}", *TINY]).validate())
    run = Path(summary["run_dir"])
    before = {str(p.relative_to(run)): p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()}
    monkeypatch.setattr(probe, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(
        probe, "write_result", lambda name, payload: _write(tmp_path / "results" / f"{name}.json", payload)
    )
    assert probe.main([str(run), "--trials", "2"]) == 0
    (path,) = (tmp_path / "results").rglob("*.json")
    assert path.name == f"{run.name}__{summary['frames']}.json" and path.parent.name == "ic_pool_probe"
    r = json.loads(path.read_text())
    m = r["members"]
    n, c = r["n"], r["candidates"]
    assert (n, c, r["trials"]) == (4, 4, 2) and len(m["real"]) == n + c and r["control"] == "the run's own"
    assert m["candidate"] == [False] * n + [True] * c
    # kept: the surrogate's best n - 1 of the pool
    order = sorted(range(n + c), key=lambda i: -m["surrogate"][i])
    assert sum(m["kept"]) == n - 1 and {i for i, k in enumerate(m["kept"]) if k} == set(order[: n - 1])
    assert r["kept_candidates"] == sum(m["kept"][n:])
    kept_mean = sum(v for v, k in zip(m["real"], m["kept"]) if k) / (n - 1)
    oracle_mean = sum(sorted(m["real"], reverse=True)[: n - 1]) / (n - 1)
    assert r["kept_mean_real"] == pytest.approx(kept_mean, abs=0.1)
    assert r["oracle_mean_real"] == pytest.approx(oracle_mean, abs=0.1)
    assert r["ratio"] == pytest.approx(kept_mean / oracle_mean, abs=1e-3) and r["ratio"] <= 1 + 1e-9
    assert r["random_mean_real"] == pytest.approx(sum(m["real"]) / (n + c), rel=0.05)  # a random n - 1: the pool mean
    assert r["spearman_pool"] == pytest.approx(spearmanr(m["surrogate"], m["real"]).statistic, abs=0.02)
    # copies of one network (elite copies, unmutated clones) score the same under the surrogate;
    # the perturbed candidates are copies of nothing
    assert len(m["copy_of"]) == n + c and all(j <= i for i, j in enumerate(m["copy_of"]))
    assert all(m["surrogate"][j] == m["surrogate"][i] for i, j in enumerate(m["copy_of"]))
    assert m["copy_of"][n:] == list(range(n, n + c))
    after = {str(p.relative_to(run)): p.stat().st_mtime_ns for p in run.rglob("*") if p.is_file()}
    assert after == before  # the run is read, not continued
    # the figure of a folder of probes: one panel each, drawn on
    from matplotlib.image import imread

    assert probe.main(["--figure", str(path.parent)]) == 0
    img = imread(path.parent / "ic_pool_probe.png")
    assert img.shape[1] > 500 and float(img[..., :3].std()) > 0.05


def test_probe_builds_the_ic_an_erl_run_would_have_had(probe, tmp_path, monkeypatch):
    summary = train(parse_overrides(["algo=erl", "frames=600", f"log_dir={tmp_path}", *TINY]).validate())
    monkeypatch.setattr(probe, "RESULTS", tmp_path / "results")
    monkeypatch.setattr(
        probe, "write_result", lambda name, payload: _write(tmp_path / "results" / f"{name}.json", payload)
    )
    assert probe.main([summary["run_dir"]]) == 0
    (path,) = (tmp_path / "results").rglob("*.json")
    r = json.loads(path.read_text())
    assert r["control"].startswith("built for the probe") and (r["n"], r["candidates"]) == (4, 4)
    assert sum(r["members"]["kept"]) == 3 and 0 < r["ratio"] <= 1 + 1e-9


def test_probe_refuses_a_run_without_an_rl_actor(probe, tmp_path):
    summary = train(parse_overrides(["algo=ga", "frames=300", f"log_dir={tmp_path}", *TINY]).validate())
    with pytest.raises(SystemExit, match="the probe needs an IC run or a run of the ERL or PDERL family"):
        probe.main([summary["run_dir"]])


def _write(path: Path, payload: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload))
    return path


def test_copy_of_finds_bit_identical_members(probe):
    import torch

    flat = torch.tensor([[1.0, 2.0], [3.0, 4.0], [1.0, 2.0], [3.0, 4.0 + 1e-6], [1.0, 2.0]])
    assert probe.copy_of(flat) == [0, 1, 0, 3, 0]
    assert probe.copy_of(torch.zeros(0, 3)) == []
