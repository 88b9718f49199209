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
from torchrl.checkpoint import Checkpoint

from torchrl_sc import cli
from torchrl_sc.checkpoint import CheckpointError, checkpoint_tensors, latest_checkpoint
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.lab.provenance import source_commit
from torchrl_sc.lab.training import TIMING_KEYS, summarize
from torchrl_sc.trainers.build import make_trainer
from torchrl_sc.trainers.checkpointing import trainer_checkpoint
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
    "updates_per_frame=0.25",  # updates, their Adam state and the sampling RNG are resumed all the same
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
        if self.generation == generation:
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
        pytest.param("erl", [], marks=pytest.mark.slow),  # ERL's kill and resume: also the killed-early test's
        # ~12-24 s; test_resume_every_generation resumes SERL-G from checkpoints in the default tier
        pytest.param("serl-g", ["sc.min_real_buffer=200", "sc.k=500"], marks=pytest.mark.slow),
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


def _tensors(value, prefix=""):
    """Every tensor of a nested state (dicts, lists, TensorDicts), by a dotted path."""
    if isinstance(value, torch.Tensor):
        return {prefix: value}
    if hasattr(value, "flatten_keys"):  # a TensorDict
        return {f"{prefix}.{k}": v for k, v in value.flatten_keys(".").items()}
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, (list, tuple)) else ()
    out = {}
    for key, item in items:
        out.update(_tensors(item, f"{prefix}.{key}"))
    return out


def test_the_trainer_state_dict_holds_only_the_filled_replay_rows(tmp_path):
    cfg = parse_overrides(["algo=erl", "env=Hopper-v5", "pop_size=3", "trials=1", "progress_bar=false"]).validate()
    trainer = make_trainer(cfg, run_dir=None)  # a 1e6-row buffer
    trainer._modules["replay_buffer"].extend(
        trainer.ranking(next(iter(trainer.collector)))
    )  # one generation's episodes
    n = len(trainer.replay_buffer)
    state = trainer.state_dict()  # what TorchRL's torch.save(trainer.state_dict()) saves
    rows = state["replay_buffer"]["rows"]
    assert 0 < n < 5000 and all(v.shape[0] == n for v in rows.values() if isinstance(v, torch.Tensor))
    # cloned, not views of the 1e6-row storage: the file holds the filled rows only
    obs = rows["observation"]
    assert obs.untyped_storage().nbytes() == obs.numel() * obs.element_size()
    torch.save(state, tmp_path / "trainer.pt")
    assert (tmp_path / "trainer.pt").stat().st_size < 3_000_000  # was 124 MB (the full-capacity storage)
    fresh = make_trainer(cfg, run_dir=None)
    fresh.load_state_dict(torch.load(tmp_path / "trainer.pt"))
    assert len(fresh.replay_buffer) == n and fresh.replay_buffer.write_count == n
    assert torch.equal(fresh.replay_buffer[:n]["observation"], trainer.replay_buffer[:n]["observation"])


def test_the_trainer_state_dict_refuses_another_layout_in_one_line():
    cfg = parse_overrides(["algo=erl", "env=Hopper-v5", "pop_size=3", "trials=1", "progress_bar=false"]).validate()
    trainer = make_trainer(cfg, run_dir=None)
    state = trainer.state_dict()
    del state["module.ranking"]
    with pytest.raises(ValueError, match=r"^load_state_dict: the state lacks module.ranking"):
        trainer.load_state_dict(state)


@pytest.mark.parametrize(
    ("algo", "extra"),
    [("serl-g", ["sc.min_real_buffer=200", "sc.k=500"]), pytest.param("cemrl", [], marks=pytest.mark.slow)],
)
def test_the_trainer_state_dict_round_trip_continues_exactly(tmp_path, algo, extra):
    """``torch.save(trainer.state_dict())`` in the middle of a run, ``torch.load`` and
    ``load_state_dict`` into a fresh trainer, train on: the same run as left alone
    (generation counter, champion, population, agent, buffer, RNGs all restored)."""
    cfg = _config(algo, tmp_path, 1500, extra).resolved()
    alone = make_trainer(cfg, run_dir=None)
    alone.train()
    save_gen = max(2, 2 * alone.generation // 3)
    saved = tmp_path / "trainer.pt"

    first = make_trainer(cfg, run_dir=None)

    def save_and_stop(batch):
        if first.generation == save_gen:  # the end of a generation, as a checkpoint
            torch.save(first.state_dict(), saved)
            raise Killed("stopped after the save")

    first.register_op("post_steps_log", save_and_stop)
    with pytest.raises(Killed):
        first.train()
    fresh = make_trainer(cfg, run_dir=None)
    fresh.load_state_dict(torch.load(saved))
    assert fresh.generation == save_gen and int(fresh.collected_frames) == int(first.collected_frames) > 0
    assert torch.equal(fresh.ranking.record.champion.flat(), first.ranking.record.champion.flat())
    assert fresh.test_hook.champion_tests == first.test_hook.champion_tests
    fresh.train()
    skip = set(TIMING_KEYS)
    assert {k: v for k, v in summarize(fresh, 1.0).items() if k not in skip} == {
        k: v for k, v in summarize(alone, 1.0).items() if k not in skip
    }
    a, b = _tensors(alone.state_dict()), _tensors(fresh.state_dict())
    assert a.keys() == b.keys() and len(a) > 20
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_a_checkpoint_holds_the_adam_state_once_and_old_checkpoints_still_load(tmp_path):
    cfg = _config("erl", tmp_path / "runs", 600, ["checkpoint_every=off"])
    run_dir = Path(cli.train(cfg)["run_dir"])
    path = latest_checkpoint(run_dir)
    moments = [k for k in checkpoint_tensors(path) if k.endswith((".exp_avg", ".exp_avg_sq"))]
    trainer = make_trainer(cfg.resolved(), run_dir=None)
    n_params = sum(1 for _ in trainer.agent.loss.actor_network_params.values(True, True)) + sum(
        1 for _ in trainer.agent.loss.value_network_params.values(True, True)
    )
    # once, under the agent (it was also under module.optimization_stepper: the same stepper)
    assert len(moments) == 2 * n_params and all(k.startswith("agent.stepper.") for k in moments), moments
    # a checkpoint of the earlier layout (the stepper stored again) loads, to the same state
    old = trainer_checkpoint(trainer)
    trainer.load_from_file(path)
    old.register("module.optimization_stepper", trainer.agent.stepper)
    old_path = old.save(tmp_path / "old" / "checkpoint-1")
    assert "module.optimization_stepper" in Checkpoint.manifest(old_path)["components"]
    fresh = make_trainer(cfg.resolved(), run_dir=None)
    fresh.load_from_file(old_path)
    a, b = _tensors(trainer.state_dict()), _tensors(fresh.state_dict())
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    """Every file of a folder: its bytes and modification time."""
    return {
        str(p.relative_to(folder)): (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()
    }


def test_a_completed_run_is_never_changed_unless_extended(tmp_path, capsys):
    cfg = _config("erl", tmp_path / "runs", 600, [])
    run_dir = Path(cli.train(cfg)["run_dir"])
    before = _snapshot(run_dir)
    capsys.readouterr()
    assert cli.main(["train", f"resume={run_dir}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a completed run" in err and "frames=N (N > 600)" in err, err
    assert cli.main(["train", f"resume={run_dir}", "frames=600"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "frames: with resume= it extends the run" in err, err
    assert _snapshot(run_dir) == before  # nothing written, not even the lock file
    # a larger budget extends it, saying so
    old_rows = (run_dir / "progress.csv").read_text()
    old_config = json.loads((run_dir / "config.json").read_text())
    reached = json.loads((run_dir / "summary.json").read_text())["frames"]  # > 600: the last generation overshoots
    more = reached + 300
    assert cli.main(["train", f"resume={run_dir}", f"frames={more}"]) == 0
    err = capsys.readouterr().err
    assert f"resume: extending {run_dir} from frames=600 to frames={more} (it is at {reached})" in err, err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["frames"] >= more
    assert json.loads((run_dir / "config.json").read_text()) == {**old_config, "frames": more}  # only the budget
    rows = (run_dir / "progress.csv").read_text()
    assert rows.startswith(old_rows) and len(rows) > len(old_rows)
    # and it is the run started with that budget
    straight = Path(cli.train(_config("erl", tmp_path / "straight", more, []))["run_dir"])
    assert _files(run_dir) == _files(straight)
    # the extended run is then completed at its new budget, and refused again
    assert cli.main(["train", f"resume={run_dir}"]) == 2 and "is a completed run" in capsys.readouterr().err


def test_a_run_at_its_budget_without_summary_gets_its_summary_and_no_more_training(tmp_path):
    cfg = _config("erl", tmp_path / "runs", 600, [])
    run_dir = Path(cli.train(cfg)["run_dir"])
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = (run_dir / "progress.csv").read_text()
    (run_dir / "summary.json").unlink()  # killed between the final checkpoint and the summary
    again = cli.train(resume=run_dir)
    assert again["status"] == "completed" and again["frames"] == summary["frames"]
    assert json.loads((run_dir / "summary.json").read_text()) == summary
    assert (run_dir / "progress.csv").read_text() == rows  # not one more generation


@pytest.mark.parametrize("kill_gen", [1, 2])
def test_a_run_killed_early_resumes_or_starts_over(tmp_path, monkeypatch, capsys, kill_gen):
    """Killed in its first generation (before any checkpoint): ``resume=`` starts it over.
    Killed in its second: the checkpoint written after the first generation (whatever
    ``checkpoint_every``, here the default ``10min``) resumes it. Both end as the run left
    alone."""
    frames = 900
    alone = cli.train(_config("erl", tmp_path / "alone", frames, []))
    killed = _config("erl", tmp_path / "killed", frames, [])
    with monkeypatch.context() as m:
        _kill_at(m, kill_gen)
        with pytest.raises(Killed):
            cli.train(killed)
    run_dir = _run_dir(tmp_path / "killed")
    assert not (run_dir / "summary.json").exists()
    capsys.readouterr()
    assert cli.main(["train", f"resume={run_dir}"]) == 0
    err = capsys.readouterr().err
    assert ("starting it over from its config.json" in err) == (kill_gen == 1), err
    assert _files(run_dir) == _files(Path(alone["run_dir"]))
    sessions = json.loads((run_dir / "sessions.json").read_text())
    assert len(sessions) == (1 if kill_gen == 1 else 2)


def test_run_dir_of_a_run_without_checkpoint_points_to_resume_which_works(tmp_path, monkeypatch, capsys):
    killed = _config("erl", tmp_path / "killed", 300, [])
    with monkeypatch.context() as m:
        _kill_at(m, 1)
        with pytest.raises(Killed):
            cli.train(killed)
    run_dir = _run_dir(tmp_path / "killed")
    (run_dir / "train.log").write_text("a sweep's log\n")
    assert cli.main(["train", f"run_dir={run_dir}", "frames=300"]) == 2
    assert f"continue it with resume={run_dir}" in capsys.readouterr().err
    assert cli.main(["train", f"resume={run_dir}"]) == 0
    assert (run_dir / "train.log").read_text() == "a sweep's log\n"  # not the run's: kept
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "completed"
