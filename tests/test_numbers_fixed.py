"""The numbers do not move: seeded short runs of every algorithm, on both backends, give the
result files recorded in ``tests/fixtures/numbers/`` (``python -m tests.numbers_fixtures``),
byte for byte. A change that must not change any run's numbers (a redesign, a refactor, a
faster path) keeps this green; a change that does move them re-records the fixtures and
says why in its commit.

The default tier runs two (GC with the fast backend, IC with the core; SERL-I's IC run is
the shorter one: the PDERL family's took 24 s); ``slow`` runs all 52."""

from __future__ import annotations

import json

import pytest

from tests import numbers_fixtures as nf

META = nf.FIXTURES / "meta.json"
SAMPLE = [("serl-g", 0, "fast"), ("serl-i", 1, "core")]
ALL = [(a, s, b) for a in nf.ALGOS for s in nf.SEEDS for b in nf.BACKENDS]


def _check(algo: str, seed: int, backend: str) -> None:
    meta = json.loads(META.read_text())
    if meta["cpu"] != nf.cpu():
        pytest.skip(f"fixtures recorded on {meta['cpu']!r}, this CPU is {nf.cpu()!r}: floats round differently")
    if backend == "fast":
        pytest.importorskip("torchrl_sc.fast", reason="the fast backend is hidden in this suite")
    want = json.loads((nf.FIXTURES / f"{nf.name(algo, seed, backend)}.json").read_text())
    got = nf.run_files(algo, seed, backend)
    assert got["progress.csv"] == want["progress.csv"]
    assert got["summary.json"] == want["summary.json"]
    assert got["scalars"].keys() == want["scalars"].keys()
    for key, text in want["scalars"].items():
        assert got["scalars"][key] == text, key


def test_the_fixtures_cover_every_algorithm_seed_and_backend():
    assert META.is_file(), "record them: python -m tests.numbers_fixtures"
    names = {p.stem for p in nf.FIXTURES.glob("*.json")} - {"meta"}
    assert names == {nf.name(*case) for case in ALL}


@pytest.mark.parametrize(("algo", "seed", "backend"), SAMPLE)
def test_a_sample_of_runs_gives_the_recorded_numbers(algo, seed, backend):
    _check(algo, seed, backend)


@pytest.mark.slow
@pytest.mark.parametrize(("algo", "seed", "backend"), [c for c in ALL if c not in SAMPLE])
def test_every_run_gives_the_recorded_numbers(algo, seed, backend):
    _check(algo, seed, backend)
