"""Faults during a run (issue 15, item 4): a NaN / inf critic, a NaN RL loss, an env that
raises or returns NaN, gymnasium's ``module:EnvId`` ids, ``summary.json`` on failure."""

import errno
import json
import math
import re
from pathlib import Path

import pytest
import scipy.stats
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_sc import (
    CriticFitness,
    GenerationControl,
    IndividualControl,
    Population,
    PopulationCollector,
    make_actor,
    make_critic,
    make_erl_trainer,
    make_td3_trainer,
    population_td,
    spearman,
)
from torchrl_sc.cli import main
from torchrl_sc.envs.batched import check_env_id
from torchrl_sc.faults import EnvStepError, NonFiniteRewardError, TrainingDivergedError

NAN, INF = float("nan"), float("inf")
TINY = dict(
    env="Hopper-v5", pop_size=4, trials=1, batch_size=32, learning_starts=0, test_episodes=1, progress_bar=False
)
CUSTOM = "tests._custom_env:"


@pytest.mark.filterwarnings("ignore::scipy.stats.ConstantInputWarning")
@pytest.mark.parametrize(
    "x, y",
    [
        ([NAN, NAN, NAN], [1.0, 2.0, 3.0]),
        ([1.0, 2.0, NAN], [1.0, 2.0, 3.0]),
        ([1.0, 2.0, 3.0, 4.0], [1.0, 3.0, 2.0, NAN]),
        ([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]),
        ([1.0, 2.0, INF], [3.0, 2.0, 1.0]),
        ([1.0, 2.0, 3.0], [1.0, 3.0, 2.0]),
    ],
)
def test_spearman_matches_scipy_on_nan_constant_and_inf_input(x, y):
    ours = spearman(torch.tensor(x), torch.tensor(y))
    ref = float(scipy.stats.spearmanr(x, y).statistic)
    assert (math.isnan(ours) and math.isnan(ref)) or abs(ours - ref) < 1e-12, (ours, ref)


def _nan_surrogate(control, value=NAN):
    def evaluate(population, states=None):
        return torch.full((len(population),), value)

    control.critic_fitness.evaluate = evaluate


def test_gc_ranks_a_generation_for_real_when_the_critic_gives_nan():
    trainer = make_erl_trainer(control="generation", frames=500, seed=1, **TINY)
    gc = trainer.control
    gc.x, gc.min_real_buffer = 0.9, 50
    _nan_surrogate(gc)
    trainer.train()  # no "fitness must be finite" from the GA
    assert gc.fallbacks >= 1
    assert gc.surrogate_generations == 0 and gc.real_generations == trainer.generation
    assert trainer._log_dict["sc/fallback"][-1] == gc.fallbacks
    assert "sc/spearman" not in trainer._log_dict  # never from NaN surrogate values


def test_gc_module_falls_back_on_inf_surrogate():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(TensorDict(observation=torch.randn(64, 4), batch_size=[64]))
    pop = Population.from_factory(lambda: make_actor(4, 2), 5)
    gc = GenerationControl(0.99, CriticFitness(make_critic(4, 2), rb, k=64), actor=pop, min_real_buffer=0, seed=0)
    td = gc(population_td(pop))
    assert not td["real"].any() and gc.fallbacks == 0
    _nan_surrogate(gc, INF)
    td = gc(population_td(pop))
    assert td["real"].all() and torch.isnan(td["fitness"]).all()
    assert gc.fallbacks == 1 and gc.metrics(False)["sc/fallback"] == 1
    state = gc.state_dict()
    fresh = GenerationControl(0.99, CriticFitness(make_critic(4, 2), rb, k=64), actor=pop)
    fresh.load_state_dict(state)
    assert fresh.fallbacks == 1


def test_ic_drops_the_candidates_and_evaluates_the_population_when_the_critic_gives_nan():
    trainer = make_erl_trainer(control="individual", frames=500, seed=2, **TINY)
    ic = trainer.control
    ic.min_real_buffer = 50
    _nan_surrogate(ic)
    seen = []
    trainer.register_op("batch_process", lambda batch=None: seen.append(trainer.population.flat().clone()))
    trainer.train()
    assert ic.fallbacks >= 1 and ic.last_preselection.fallback
    assert ic.last_kept_candidates == 0
    assert trainer._log_dict["sc/fallback"][-1] == ic.fallbacks
    assert "sc/spearman" not in trainer._log_dict
    assert all(torch.isfinite(flat).all() for flat in seen)


def test_ic_preselect_falls_back_without_touching_the_population():
    pop = Population.from_factory(lambda: make_actor(4, 2), 4)
    ic = IndividualControl(1.0, 0.01, CriticFitness(make_critic(4, 2), k=64), actor=pop, rl_actor=make_actor(4, 2))
    _nan_surrogate(ic)
    pre = ic.preselect(pop, ic.make_candidates(pop, ic.rl_actor), elite=pop[[0]])
    assert pre.fallback and torch.equal(pre.population.flat(), pop.flat())
    assert pre.kept[:4].all() and not pre.kept[4:].any() and ic.fallbacks == 1


def _poison_critic_after(trainer, generation):
    def poison():
        if trainer.generation == generation:
            with torch.no_grad():
                for name, p in trainer.agent.loss.named_parameters():
                    if name.startswith(("value_network_params", "qvalue_network_params")):
                        p.fill_(NAN)

    trainer.register_op("post_steps", poison)


@pytest.mark.parametrize("factory", ["serl-i", "td3"])
def test_a_nan_rl_loss_stops_the_run_with_one_line_before_the_rl_sync(factory):
    if factory == "td3":
        trainer = make_td3_trainer(
            env="Hopper-v5", frames=1500, batch_size=32, learning_starts=0, test_episodes=1, progress_bar=False
        )
    else:
        trainer = make_erl_trainer(control="individual", frames=1500, seed=0, **TINY)
    _poison_critic_after(trainer, 1)
    with pytest.raises(TrainingDivergedError, match=r"^RL loss is NaN at update \d+: ") as info:
        trainer.train()
    assert "\n" not in str(info.value) and info.value.update == trainer._optim_count
    assert trainer.generation == 2  # the first generation after the poisoning
    if trainer.population is not None:
        assert torch.isfinite(trainer.population.flat()).all()  # the NaN RL actor was never synced


def test_check_env_id_accepts_module_env_ids_and_suggests_presets():
    assert check_env_id(CUSTOM + "CustomPoint-v0") == (2, 2)
    with pytest.raises(ValueError, match=r"did you mean 'Hopper-v5'\?"):
        check_env_id("Hoper-v5")
    with pytest.raises(ValueError, match="cannot import module 'no_such_module_x'"):
        check_env_id("no_such_module_x:Env-v0")


@pytest.mark.parametrize(
    "env, error, what",
    [
        ("CustomFaulty-v0", EnvStepError, "raised RuntimeError: simulated"),
        ("CustomNaN-v0", NonFiniteRewardError, "non-finite reward (nan)"),
    ],
)
def test_an_env_fault_names_env_individual_and_step(env, error, what):
    pop = Population.from_factory(lambda: make_actor(2, 2), 3)
    collector = PopulationCollector(CUSTOM + env, seed=0)
    with pytest.raises(error) as info:
        collector.evaluate(pop, trials=2, index=[2, 1])
    msg = str(info.value)
    assert "\n" not in msg and what in msg and f"env {CUSTOM + env!r}" in msg
    assert info.value.step == 5 and "at step 5 of its episode" in msg
    assert info.value.individual == 2 and "for individual 2 " in msg  # the first slot's, in index order
    if error is EnvStepError:
        assert isinstance(info.value.__cause__, RuntimeError)
    with pytest.raises(error, match="for the actor at step 5"):
        collector.rollout(make_actor(2, 2))


def test_cli_trains_a_custom_module_env(tmp_path, capsys):
    rc = main(
        [
            "train",
            "algo=erl",
            f"env={CUSTOM}CustomPoint-v0",
            "frames=300",
            "pop_size=2",
            "batch_size=16",
            "learning_starts=0",
            "test_episodes=1",
            "progress_bar=false",
            f"log_dir={tmp_path}",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    (run,) = tmp_path.iterdir()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env"] == CUSTOM + "CustomPoint-v0"
    assert summary["frames"] >= 300


def test_cli_env_fault_exits_1_with_one_line_and_a_failed_summary(tmp_path, capsys):
    rc = main(
        [
            "train",
            "algo=erl",
            f"env={CUSTOM}CustomFaulty-v0",
            "frames=300",
            "pop_size=2",
            "progress_bar=false",
            f"log_dir={tmp_path}",
        ]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert err.startswith(f"error: env '{CUSTOM}CustomFaulty-v0' raised RuntimeError") and "step 5" in err
    (run,) = tmp_path.iterdir()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["error"] == err.removeprefix("error: ")
    assert (run / "config.json").exists()


def test_a_nan_actor_is_named_before_the_env_steps():
    pop = Population.from_factory(lambda: make_actor(11, 3), 3)
    with torch.no_grad():
        next(iter(pop.params.values(True, True)))[1].fill_(NAN)
    with pytest.raises(
        TrainingDivergedError, match=r"^individual 1 got a non-finite action .* at step 1 .*'Hopper-v5'"
    ):
        PopulationCollector("Hopper-v5", seed=0).evaluate(pop)


def test_cli_divergence_exits_1_with_a_diverged_summary(tmp_path, capsys):
    options = ["algo=ddpg", f"env={CUSTOM}CustomPoint-v0", "frames=300", "batch_size=16", "learning_starts=0"]
    options += ["critic_lr=1e30", "actor_lr=1e30", "test_episodes=1", "progress_bar=false", f"log_dir={tmp_path}"]
    rc = main(["train", *options])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and err.startswith("error: RL loss is NaN at update ")
    (run,) = tmp_path.iterdir()
    assert json.loads((run / "summary.json").read_text())["status"] == "diverged"


def test_an_existing_run_folder_is_never_reused(tmp_path, monkeypatch):
    from torchrl_sc.configs.train import TrainConfig
    from torchrl_sc.lab.training import new_run_dir

    monkeypatch.setattr("time.strftime", lambda fmt: "20260101-000000")
    cfg = TrainConfig(env=CUSTOM + "CustomPoint-v0", log_dir=str(tmp_path))
    name, first = new_run_dir(cfg)
    assert name == "tests._custom_env-CustomPoint-v0__serl-i__0__20260101-000000"  # no ':' in a folder name
    first.mkdir()
    (first / "summary.json").write_text("{}")
    _, second = new_run_dir(cfg)
    assert second.name == name + "-2" and not second.exists()
    assert (first / "summary.json").read_text() == "{}"


def test_divergence_keeps_the_last_good_checkpoint(tmp_path, capsys):
    import torch

    from torchrl_sc.checkpoint import checkpoint_tensors, latest_checkpoint

    options = ["algo=ddpg", f"env={CUSTOM}CustomPoint-v0", "frames=2000", "batch_size=16", "learning_starts=150"]
    options += ["critic_lr=1e30", "actor_lr=1e30", "test_episodes=1", "progress_bar=false", f"log_dir={tmp_path}"]
    assert main(["train", *options, "checkpoint_every=1gen"]) == 1
    (run,) = tmp_path.iterdir()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "diverged" and summary["checkpoint"].startswith("checkpoints/checkpoint-")
    ckpt = latest_checkpoint(run)  # written before the divergence, verified
    assert str(ckpt.relative_to(run)) == summary["checkpoint"]
    meta = json.loads((ckpt / "manifest.json").read_text())["metadata"]
    assert 1 <= meta["generation"] < summary["generations"]
    agent = {k: v for k, v in checkpoint_tensors(ckpt).items() if k.startswith("agent.") and v.is_floating_point()}
    assert agent and all(torch.isfinite(v).all() for v in agent.values())


# ----------------------------------------------------------------------------- a full disk
DISK = ["algo=erl", "env=Hopper-v5", "frames=600", "pop_size=3", "trials=1", "test_episodes=1", "progress_bar=false"]


def _only_run(folder):
    (run,) = [p for p in folder.iterdir() if p.is_dir()]
    return run


def _check_failed_on_a_full_disk(tmp_path, capsys, rc, path_part):
    from torchrl_sc.checkpoint import latest_checkpoint

    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and err.startswith("error: no space left for "), err
    assert path_part in err, err
    run = _only_run(tmp_path)
    first = latest_checkpoint(run)  # the previous checkpoint, complete (verified)
    assert json.loads((first / "manifest.json").read_text())["metadata"]["generation"] == 1
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]  # nothing half-written
    return run, err


def test_too_little_space_for_a_checkpoint_stops_with_one_line_before_writing(tmp_path, capsys, monkeypatch):
    import shutil

    from torchrl_sc import checkpoint as ckpt_mod

    real, calls = shutil.disk_usage, []

    def disk_usage(path):  # room for the first checkpoint (generation 1), then 100 kB left
        calls.append(path)
        usage = real(path)
        return usage if len(calls) == 1 else usage._replace(free=100_000)

    monkeypatch.setattr(ckpt_mod.shutil, "disk_usage", disk_usage)
    rc = main(["train", *DISK, "checkpoint_every=1gen", f"log_dir={tmp_path}"])
    run, err = _check_failed_on_a_full_disk(tmp_path, capsys, rc, "/checkpoints/checkpoint-")
    assert re.search(r"needs \d+\.\d MB, 0\.1 MB free", err), err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["error"] == err.removeprefix("error: ")
    monkeypatch.setattr(ckpt_mod.shutil, "disk_usage", real)  # space freed: the run resumes and ends
    assert main(["train", f"resume={run}"]) == 0
    assert json.loads((run / "summary.json").read_text())["status"] == "completed"


def test_enospc_in_the_middle_of_a_checkpoint_write_keeps_the_previous_one(tmp_path, capsys, monkeypatch):
    from torchrl_sc import checkpoint as ckpt_mod

    real = ckpt_mod._fsync

    def fsync(path):  # the device fills up while the second checkpoint is written (ext4: ENOSPC)
        staged = [p for p in Path(path).parents if ".durable-" in p.name]
        if staged and list(staged[0].parent.glob("checkpoint-*")):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path)

    monkeypatch.setattr(ckpt_mod, "_fsync", fsync)
    rc = main(["train", *DISK, "checkpoint_every=1gen", f"log_dir={tmp_path}"])
    run, _ = _check_failed_on_a_full_disk(tmp_path, capsys, rc, "/checkpoints/checkpoint-")
    assert json.loads((run / "summary.json").read_text())["status"] == "failed"


@pytest.mark.parametrize("summary_fits", [True, False])
def test_enospc_writing_a_log_stops_with_one_line(tmp_path, capsys, monkeypatch, summary_fits):
    from torchrl_sc.lab import training
    from torchrl_sc.logs import ResumableCSVLogger

    real = ResumableCSVLogger.log_scalar

    def log_scalar(self, name, value, step=None):
        if self.experiment is not None and len(list(Path(self.experiment.log_dir).glob("checkpoints/checkpoint-*"))):
            path = Path(self.experiment.log_dir) / "scalars" / f"{name}.csv"
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(self, name, value, step=step)

    monkeypatch.setattr(ResumableCSVLogger, "log_scalar", log_scalar)
    if not summary_fits:

        def full(path, write):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))

        monkeypatch.setattr(training, "atomic_write", full)
    rc = main(["train", *DISK, f"log_dir={tmp_path}"])  # the default 10min: the checkpoint after generation 1
    run, _ = _check_failed_on_a_full_disk(tmp_path, capsys, rc, "/scalars/")
    if summary_fits:
        assert json.loads((run / "summary.json").read_text())["status"] == "failed"
    else:
        assert not (run / "summary.json").exists()
