import csv
import json
import subprocess
import sys
from dataclasses import fields

import pytest

from torchrl_sc.cli import DEMO_JOB, job_overrides, main
from torchrl_sc.configs.algorithms import ALGORITHMS
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.options import NESTED
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.configs.train import TrainConfig


def test_help_documents_every_option(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for f in fields(TrainConfig):
        if f.name not in NESTED:
            assert f"{f.name}=" in out
    for group, kind in NESTED.items():
        for f in fields(kind):
            assert f"{group}.{f.name}=" in out
    assert len(ALGORITHMS) == 13
    for algo in ALGORITHMS:
        assert f"  {algo} " in out


def test_console_script_help():
    proc = subprocess.run(
        [sys.executable, "-m", "torchrl_sc.cli", "--help"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0 and "algo=" in proc.stdout


@pytest.mark.parametrize(
    "override, message",
    [
        ("frames=-5", "frames: must be an integer > 0"),
        ("pop_size=1", "pop_size: must be an integer >= 2"),
        ("elite_fraction=1.5", "elite_fraction: must be a number in (0, 1)"),
        ("elite_fraction=0", "elite_fraction: must be a number in (0, 1)"),
        ("env=NoSuchEnv-v0", "env: unknown gymnasium id"),
        ("env=CartPole-v1", "only continuous (Box) action spaces"),
        ("bogus=1", "unknown option 'bogus'"),
        ("frames=abc", "frames: must be an integer"),
        ("gamma=0", "gamma: must be a number in (0, 1]"),
        ("algo=ppo", "algo: must be one of"),
        ("layer_norm=maybe", "layer_norm: must be true or false"),
        ("sc.x=1.0", "sc.x: must be a number in [0, 1)"),
        ("sc.alpha=0", "sc.alpha: must be a number > 0"),
        ("sc.sigma=-1", "sc.sigma: must be a number > 0"),
        ("sc.k=0", "sc.k: must be an integer >= 1"),
        ("sc.candidates=worst", "sc.candidates: must be rl or best"),
        ("sc.elite_protection=2", "sc.elite_protection: must be true or false"),
        ("sc.bogus=1", "unknown option 'sc.bogus'"),
        ("critic=wide", "critic: must be authors or text"),
        ("algo=cemrl critic=authors", "critic: must be text for the CEM-RL family"),
        ("sc.alpha=0.05", "sc.alpha: must be a number with int(alpha * pop_size) >= 1"),
        ("sc.perturb=some", "sc.perturb: must be linear or all"),
        ("sc.track_accuracy=sometimes", "sc.track_accuracy: must be true or false"),
    ],
)
def test_bad_values_fail_with_one_line_and_write_nothing(tmp_path, capsys, override, message):
    log_dir = tmp_path / "runs"
    rc = main(["train", *override.split(), f"log_dir={log_dir}"])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not log_dir.exists()


def test_overrides_parse_types():
    cfg = parse_overrides(
        ["frames=1e4", "layer_norm=false", "trials=none", "actor_lr=1e-4", "sc.x=0.3", "sc.candidates=best"]
    )
    assert cfg.frames == 10_000 and cfg.layer_norm is False and cfg.trials is None and cfg.actor_lr == 1e-4
    assert cfg.sc.x == 0.3 and cfg.sc.candidates == "best"
    assert TrainConfig(env="Swimmer-v5").resolved().sc.candidates == "best"  # Appendix B
    assert TrainConfig(env="Hopper-v5").resolved().sc.candidates == "rl"
    assert TrainConfig().algo == "serl-i"  # the default job
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_overrides(["frames"])


def test_train_writes_logs_and_summary(tmp_path, capsys):
    log_dir = tmp_path / "runs"
    rc = main(
        [
            "train",
            "algo=erl",
            "frames=600",
            "pop_size=3",
            "trials=1",
            "batch_size=32",
            "learning_starts=0",
            "updates_per_frame=0.25",
            "test_episodes=1",
            "progress_bar=false",
            f"log_dir={log_dir}",
            "seed=2",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    (run_dir,) = list(log_dir.iterdir())
    assert run_dir.name.startswith("Hopper-v5__erl__2__")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] >= 600 and summary["generations"] >= 1
    assert summary["final_score"] is not None
    assert "final score" in out and "frames/s" in out
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    assert len(rows) == summary["generations"]
    assert int(rows[-1]["frames"]) == summary["frames"]
    scalars = run_dir / "scalars"
    for name in ("train/frames", "train/generation", "eval/champion_return", "eval/rl_return", "pop/best_fitness"):
        assert (scalars / f"{name}.csv").exists(), name  # torchrl CSVLogger: one file per metric
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["trials"] == 1 and cfg["elite_fraction"] == 0.3  # Table 3 default for Hopper


def test_relative_log_dir_run_ends_with_its_checkpoint(tmp_path, monkeypatch):
    # a relative log_dir (``log_dir=.``, ``log_dir=runs``): the final checkpoint's path is
    # absolute, the summary names it relative to the run folder
    monkeypatch.chdir(tmp_path)
    opts = ["algo=erl", "frames=300", "pop_size=3", "trials=1", "batch_size=32", "test_episodes=1"]
    rc = main(["train", *opts, "progress_bar=false", "log_dir=.", "seed=1"])
    assert rc == 0
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed"
    assert (run_dir / summary["checkpoint"] / "checksums.json").exists()


@pytest.mark.parametrize("algo", ["serl-g", "serl-i"])
def test_sc_algos_run_from_the_cli(tmp_path, capsys, algo):
    log_dir = tmp_path / "runs"
    rc = main(
        [
            "train",
            f"algo={algo}",
            "frames=600",
            "pop_size=3",
            "trials=1",
            "batch_size=32",
            "learning_starts=0",
            "updates_per_frame=0.25",  # the SC scalars need the surrogate's generations, not its training
            "test_episodes=1",
            "progress_bar=false",
            f"log_dir={log_dir}",
            "sc.min_real_buffer=150",
            "sc.x=0.5",
        ]
    )
    assert rc == 0
    (run_dir,) = list(log_dir.iterdir())
    assert (run_dir / "scalars" / "sc" / "real_frames_saved.csv").exists()
    assert (run_dir / "scalars" / "sc" / "surrogate_generation.csv").exists()


@pytest.mark.parametrize("algo", ["pderl", "spderl-g", "spderl-i", "cemrl", "scemrl-g", "scemrl-i", "td3", "cem"])
def test_every_issue4_algo_runs_from_the_cli(tmp_path, algo):
    log_dir = tmp_path / "runs"
    rc = main(
        [
            "train",
            f"algo={algo}",
            "frames=500",
            "pop_size=4",
            "trials=1",
            "batch_size=32",
            "learning_starts=0",
            "updates_per_frame=0.25",
            "test_episodes=1",
            "progress_bar=false",
            f"log_dir={log_dir}",
            "sc.min_real_buffer=150",
            "sc.x=0.5",
            "seed=1",
        ]
    )
    assert rc == 0
    (run_dir,) = list(log_dir.iterdir())
    assert run_dir.name.startswith(f"Hopper-v5__{algo}__1__")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["algo"] == algo and summary["generations"] >= 2 and summary["frames"] >= 500
    cfg = json.loads((run_dir / "config.json").read_text())
    if algo in ("cemrl", "scemrl-g", "scemrl-i", "td3"):
        assert (cfg["actor_lr"], cfg["critic_lr"], cfg["tau"]) == (1e-3, 1e-3, 0.005)  # CEM-RL's defaults
    if algo.startswith(("pderl", "spderl")):
        assert cfg["elite_fraction"] == 0.2  # Table 3, PDERL column (Hopper)
    if algo.startswith(("cem", "scem")):
        assert summary["final_mu_return"] is not None  # the CEM mean is tested too
    if algo.startswith("s"):
        assert (run_dir / "scalars" / "sc" / "surrogate_share.csv").exists()


def test_family_defaults_resolve_per_algorithm():
    # the authors' critic for ERL / PDERL (what produced the paper's numbers), CEM-RL's text critic
    assert [TrainConfig(algo=a).resolved().critic for a in ("erl", "serl-g", "spderl-i", "ddpg", "cemrl", "td3")] == [
        "authors",
        "authors",
        "authors",
        "authors",
        "text",
        "text",
    ]
    assert TrainConfig(algo="serl-i", critic="text").resolved().critic == "text"
    assert TrainConfig(algo="pderl").resolved().trials == 3  # Table 3, PDERL column (Hopper)
    assert TrainConfig(algo="erl").resolved().trials == 5
    cem = TrainConfig(algo="scemrl-i").resolved()
    assert (cem.trials, cem.batch_size, cem.learning_starts, cem.sc.candidates) == (1, 100, 10_000, "distribution")
    assert (cem.cem.parents, cem.cem.grad_actors) == (5, 5)
    with pytest.raises(ConfigError, match=r"sc.candidates: must be rl or distribution"):
        parse_overrides(["algo=scemrl-i", "sc.candidates=best"]).validate()
    with pytest.raises(ConfigError, match=r"cem.grad_actors: must be an integer in \[0, pop_size=10\)"):
        parse_overrides(["algo=cemrl", "cem.grad_actors=10"]).validate()
    with pytest.raises(ConfigError, match=r"pderl\.memory: must be an integer >= 2"):
        parse_overrides(["algo=pderl", "pderl.memory=1"]).validate()


def test_no_options_runs_the_short_demo_job():
    cfg = parse_overrides(job_overrides([])).validate().resolved()
    assert (cfg.algo, cfg.env, cfg.frames, cfg.trials) == ("serl-i", "Hopper-v5", 20_000, 1)
    assert job_overrides(["seed=1"]) == ["seed=1"]  # any option: plain defaults (Table 3)
    assert parse_overrides(job_overrides(["seed=1"])).resolved().trials == 5
    assert DEMO_JOB[0] == "algo=serl-i"
