"""Exact resume from every generation boundary, for every algorithm.

A reference run writes a checkpoint after every generation and keeps them all. For each of
its checkpoints, a copy of the run folder is cut back to that checkpoint (newer checkpoints
and ``summary.json`` removed: what a ``kill -9`` right after that checkpoint leaves) and
resumed. Each resumed run must end bit-identical to the reference: ``progress.csv``,
``summary.json`` and every scalar file (wall-clock scalars aside), and every tensor of its
final checkpoint (parameters, optimiser moments, replay rows, generator and RNG states).

The boundary before a generation the surrogate ranks is where resume once went wrong (the
RL actor's exploration noise runs one process per env slot, and a resumed collector started
with one slot instead of the ``n x trials`` a population evaluation had grown it to), so the
default tier resumes SC runs right before a surrogate generation and right before a real
one; the ``slow`` tier resumes all 13 algorithms from every boundary.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from _helpers import TINY_RUN

from torchrl_sc import cli
from torchrl_sc.checkpoint import CHECKPOINT_DIR, checkpoint_tensors, latest_checkpoint
from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.trainers import checkpointing

TINY = [*TINY_RUN, "checkpoint_every=1gen", "seed=5"]
FRAMES = 1500
SKIP_SCALARS = ("time/", "time_", "sc/eval_time", "sc/accuracy_time")  # wall-clock scalars never repeat
SKIP_TENSORS = ("logger.",)  # the scalar files' byte sizes: compared as files instead


@pytest.fixture
def keep_every_checkpoint(monkeypatch):
    """The reference run keeps all its checkpoints (the default keeps the newest two)."""
    original = checkpointing.CheckpointHook.__init__

    def init(self, directory, **kwargs):
        original(self, directory, **{**kwargs, "keep_last": 10_000})

    monkeypatch.setattr(checkpointing.CheckpointHook, "__init__", init)


def _run_dir(log_dir: Path) -> Path:
    (run,) = [p for p in log_dir.iterdir() if p.is_dir()]
    return run


def _files(run_dir: Path) -> dict[str, str]:
    names = ["progress.csv", "summary.json", *[str(p.relative_to(run_dir)) for p in run_dir.glob("scalars/**/*.csv")]]
    return {n: (run_dir / n).read_text() for n in names if not any(s in n for s in SKIP_SCALARS)}


def _tensors(run_dir: Path) -> dict[str, torch.Tensor]:
    return {k: v for k, v in checkpoint_tensors(latest_checkpoint(run_dir)).items() if not k.startswith(SKIP_TENSORS)}


def _checkpoints(run_dir: Path) -> list[Path]:
    """The run's checkpoints, oldest first (``checkpoint-<frames>``)."""
    found = [p for p in (run_dir / CHECKPOINT_DIR).iterdir() if p.name.startswith("checkpoint-")]
    return sorted(found, key=lambda p: int(p.name.split("-")[1]))


def _generation_kinds(run_dir: Path) -> list[bool]:
    """``real`` of each generation in ``progress.csv`` (1-based generation g at index g - 1)."""
    lines = (run_dir / "progress.csv").read_text().splitlines()
    header = lines[0].split(",")
    col = header.index("real")
    return [row.split(",")[col] == "1" for row in lines[1:]]


def _reference(algo: str, log_dir: Path) -> Path:
    cfg = parse_overrides([f"algo={algo}", f"frames={FRAMES}", f"log_dir={log_dir}", *TINY]).validate()
    assert cli.train(cfg)["status"] == "completed"
    return _run_dir(log_dir)


def _resume_from(reference: Path, checkpoint: Path, where: Path) -> Path:
    """A copy of ``reference`` cut back to ``checkpoint``, resumed to the end."""
    copy = where / reference.name
    shutil.copytree(reference, copy)
    for ckpt in _checkpoints(copy):
        if int(ckpt.name.split("-")[1]) > int(checkpoint.name.split("-")[1]):
            shutil.rmtree(ckpt)
    (copy / "summary.json").unlink()
    assert cli.train(resume=copy)["status"] == "completed"
    return copy


def _assert_same_run(reference: Path, resumed: Path, label: str) -> None:
    ref_files, got_files = _files(reference), _files(resumed)
    assert ref_files.keys() == got_files.keys(), label
    for name in ref_files:
        assert got_files[name] == ref_files[name], f"{label}: {name} differs"
    a, b = _tensors(reference), _tensors(resumed)
    assert a.keys() == b.keys() and len(a) > 0, label
    for key in a:
        assert torch.equal(a[key], b[key]), f"{label}: checkpoint tensor {key} differs"


def _check(algo: str, tmp_path: Path, pick) -> int:
    reference = _reference(algo, tmp_path / "reference")
    checkpoints = _checkpoints(reference)[:-1]  # the last one is the run's end
    kinds = _generation_kinds(reference)
    assert len(checkpoints) == len(kinds) - 1 >= 3, (algo, len(checkpoints), len(kinds))
    chosen = pick(kinds)
    for g in chosen:  # checkpoint after generation g, next generation g + 1
        resumed = _resume_from(reference, checkpoints[g - 1], tmp_path / f"from-{g}")
        _assert_same_run(reference, resumed, f"{algo} resumed after generation {g}")
        shutil.rmtree(resumed.parent)
    return len(chosen)


def _before_surrogate_and_real(kinds: list[bool]) -> list[int]:
    """GC: one boundary before a surrogate generation and one before a real one (after warm-up)."""
    surrogate = [g for g in range(1, len(kinds)) if not kinds[g]]
    real = [g for g in range(2, len(kinds)) if kinds[g] and g - 1 not in surrogate]
    assert surrogate, "the reference run has no surrogate generation: make it warm up sooner"
    return sorted({surrogate[0], *real[-1:]})


def _warm_middle_and_last(kinds: list[bool]) -> list[int]:
    """IC (every generation is real, its preselection starts once warm): the middle and the
    last boundary, both after the surrogate warmed up (``sc.min_real_buffer=200``)."""
    return [len(kinds) // 2, len(kinds) - 1]


@pytest.mark.usefixtures("keep_every_checkpoint")
@pytest.mark.parametrize(
    ("algo", "pick"), [("serl-g", _before_surrogate_and_real), ("spderl-i", _warm_middle_and_last)]
)
def test_sc_runs_resume_exactly_from_sampled_generations(tmp_path, algo, pick):
    assert _check(algo, tmp_path, pick) == 2


@pytest.mark.slow
@pytest.mark.usefixtures("keep_every_checkpoint")
@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_every_algorithm_resumes_exactly_from_every_generation(tmp_path, algo):
    resumed = _check(algo, tmp_path, lambda kinds: list(range(1, len(kinds))))
    assert resumed == len(_generation_kinds(_run_dir(tmp_path / "reference"))) - 1
