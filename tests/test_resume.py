"""Checkpoints and exact resume: a run stopped after any generation (here: by an exception
in the middle of the next one, as a kill would) and resumed from its newest checkpoint ends
bit-identical to the same run left alone: parameters, optimiser state, ``progress.csv``,
the logger's scalar files and ``summary.json``. The subprocess ``kill -9`` version, with
kills during checkpoint writes, is ``benchmarks/fault_injection.py``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchrl_sc import cli
from torchrl_sc.checkpoint import CheckpointError, latest_checkpoint
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.provenance import source_commit
from torchrl_sc.trainers.build import make_trainer
from torchrl_sc.trainers.hybrid import HybridTrainer

# tiny runs whose replay buffer wraps (capacity 600 < frames) and whose learning starts
TINY = [
    "env=Hopper-v5",
    "pop_size=3",
    "trials=1",
    "test_episodes=1",
    "buffer_size=600",
    "batch_size=64",
    "learning_starts=200",
    "progress_bar=false",
]


class Killed(RuntimeError):
    pass


def _config(algo: str, log_dir: Path, frames: int, extra: list[str]):
    return parse_overrides([f"algo={algo}", f"frames={frames}", f"log_dir={log_dir}", *TINY, *extra]).validate()


def _kill_at(monkeypatch, generation: int) -> None:
    """Raise in the middle of ``generation`` (after its episodes, before its updates)."""
    original = HybridTrainer.optim_steps

    def optim_steps(self, batch, **kwargs):
        if self.state.generation == generation:
            raise Killed(f"killed in generation {generation}")
        return original(self, batch, **kwargs)

    monkeypatch.setattr(HybridTrainer, "optim_steps", optim_steps)


def _final_state(run_dir: Path, cfg) -> dict[str, torch.Tensor]:
    trainer = make_trainer(cfg, run_dir=None)
    trainer.load_from_file(run_dir)
    out = {}
    if trainer.population is not None:
        out.update({f"pop.{k}": v for k, v in trainer.population.params.flatten_keys(".").items()})
    if trainer.agent is not None:
        for k, v in trainer.agent.loss.state_dict().items():
            out[f"loss.{k}"] = v
        stepper = trainer.agent.stepper.state_dict()
        for name in ("actor_optim", "critic_optim"):
            if name in stepper:
                for pid, st in stepper[name]["state"].items():
                    for key, v in st.items():
                        out[f"{name}.{pid}.{key}"] = v
    return out


def _files(run_dir: Path) -> dict[str, str]:
    names = ["progress.csv", "summary.json", *[str(p.relative_to(run_dir)) for p in run_dir.glob("scalars/**/*.csv")]]
    skip = ("time/", "time_", "sc/eval_time", "sc/accuracy_time")  # wall-clock scalars never repeat
    return {n: (run_dir / n).read_text() for n in names if not any(s in n for s in skip)}


def _run_dir(log_dir: Path) -> Path:
    (run,) = [p for p in log_dir.iterdir() if p.is_dir()]
    return run


@pytest.mark.parametrize(
    ("algo", "extra"),
    [
        ("erl", []),
        ("serl-g", ["sc.min_real_buffer=200", "sc.k=500"]),
        pytest.param("cemrl", [], marks=pytest.mark.slow),
        pytest.param("serl-i", ["sc.min_real_buffer=200", "sc.k=500"], marks=pytest.mark.slow),
        pytest.param("pderl", ["pderl.memory=200"], marks=pytest.mark.slow),
    ],
)
def test_killed_and_resumed_run_ends_bit_identical(tmp_path, monkeypatch, algo, extra):
    frames = 1500
    alone = _config(algo, tmp_path / "alone", frames, [*extra, "checkpoint_every=off"])
    summary_alone = cli.train(alone)
    assert summary_alone["status"] == "completed"
    # killed two thirds of the way in: learning has started and the buffer (600) has wrapped
    kill_gen = max(2, 2 * summary_alone["generations"] // 3)
    assert summary_alone["frames"] * kill_gen / summary_alone["generations"] > 600

    killed = _config(algo, tmp_path / "killed", frames, [*extra, "checkpoint_every=1gen"])
    with monkeypatch.context() as m:
        _kill_at(m, kill_gen)
        with pytest.raises(Killed):
            cli.train(killed)
    run_dir = _run_dir(tmp_path / "killed")
    assert not (run_dir / "summary.json").exists()
    saved = json.loads((latest_checkpoint(run_dir) / "manifest.json").read_text())["metadata"]
    assert saved["generation"] == kill_gen - 1  # the newest checkpoint: the generation before the kill
    summary_resumed = cli.train(resume=run_dir)
    assert summary_resumed["status"] == "completed"

    run_alone = _run_dir(tmp_path / "alone")
    assert _files(run_dir) == _files(run_alone)
    # one sessions.json entry per session: the second starts from the checkpoint's frames
    sessions = json.loads((run_dir / "sessions.json").read_text())
    assert [s["frames"] for s in sessions] == [0, saved["frames"]] and saved["frames"] > 0
    assert {s["commit"] for s in sessions} == {source_commit()} == {summary_resumed["commit"]}
    assert len(json.loads((run_alone / "sessions.json").read_text())) == 1
    assert not (run_dir / "videos").exists() and not (run_dir / "texts").exists()  # the logger's empty folders
    a, b = _final_state(run_alone, alone.resolved()), _final_state(run_dir, killed.resolved())
    assert a.keys() == b.keys() and len(a) > 0
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_resume_refuses_a_folder_without_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="has no checkpoint"):
        cli.train(resume=tmp_path)
    assert cli.main(["train", f"resume={tmp_path}"]) == 2
    assert list(tmp_path.iterdir()) == []


def test_save_trainer_without_a_folder_is_an_error():
    trainer = make_trainer(_config("erl", Path("unused"), 100, []), run_dir=None)
    with pytest.raises(RuntimeError, match="no checkpoint folder"):
        trainer.save_trainer(force_save=True)


def test_the_trainer_state_dict_holds_only_the_filled_replay_rows():
    cfg = parse_overrides(["algo=erl", "env=Hopper-v5", "pop_size=3", "trials=1", "progress_bar=false"]).validate()
    trainer = make_trainer(cfg, run_dir=None)  # a 1e6-row buffer
    trainer._modules["replay_buffer"].extend(trainer.collector.collect())
    n = len(trainer.replay_buffer)
    state = trainer.state_dict()  # TorchRL's Trainer.state_dict, through the registered hook
    rows = state["replay_buffer"]["replay_buffer"]["rows"]
    assert 0 < n < 5000 and all(v.shape[0] == n for v in rows.values() if isinstance(v, torch.Tensor))
    fresh = make_trainer(cfg, run_dir=None)
    fresh._modules["replay_buffer"].load_state_dict(state["replay_buffer"])
    assert len(fresh.replay_buffer) == n and fresh.replay_buffer.write_count == n
    assert torch.equal(fresh.replay_buffer[:n]["observation"], trainer.replay_buffer[:n]["observation"])
