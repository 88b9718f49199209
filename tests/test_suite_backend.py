"""The backend is one choice (``backend=fast|core``, :mod:`torchrl_sc.backends`): the test
session's (``TORCHRL_SC_BACKEND``, see ``conftest.py``) holds in the Python processes a test
starts too, parts built by hand get the process default without a call and say which they
run, and the config option records it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from torchrl_sc import backends
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.configs.train import TrainConfig

SESSION = os.environ[backends.ENV_VAR]  # conftest sets it for the session and its children
PARTS = (
    "from torchrl_sc import backends, DDPGAgent, TD3Agent, CriticFitness, Population, make_actor\n"
    "from torchrl_sc.agents.ddpg import make_critic\n"
    "pop = Population.from_factory(lambda: make_actor(3, 1), 2)\n"
    "parts = [DDPGAgent(3, 1), TD3Agent(3, 1), CriticFitness(make_critic(3, 1), k=10), pop]\n"
    "print(backends.selected(), *[p.backend for p in parts])\n"
)


def _child(code: str, **env: str | None) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in {**os.environ, **env}.items() if v is not None}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=environ)


def test_a_child_process_runs_the_suites_backend():
    child = _child(PARTS)
    assert child.returncode == 0, child.stderr
    assert child.stdout.split() == [SESSION] * 5


def test_parts_built_by_hand_get_the_default_without_a_call():
    child = _child(PARTS, TORCHRL_SC_BACKEND=None)
    assert child.returncode == 0, child.stderr
    assert child.stdout.split() == ["fast" if backends.installed() else "core"] * 5


def test_a_bad_process_default_is_one_line():
    child = _child("from torchrl_sc import DDPGAgent; DDPGAgent(3, 1)", TORCHRL_SC_BACKEND="turbo")
    assert child.returncode == 1
    assert child.stderr.strip().splitlines()[-1] == "ValueError: TORCHRL_SC_BACKEND: must be fast or core, got 'turbo'"


def test_each_part_says_which_backend_it_runs():
    from torchrl_sc import DDPGAgent, Population, TD3Agent, make_actor

    core = DDPGAgent(3, 1, backend="core")
    assert core.backend == "core" and "backend='core'" in repr(core)
    assert TD3Agent(3, 1, backend="core").backend == "core"
    pop = Population.from_factory(lambda: make_actor(3, 1), 2)
    assert f"backend={pop.backend!r}" in repr(pop)
    backends.select("core")
    assert pop.backend == "core" and DDPGAgent(3, 1).backend == "core"
    with pytest.raises(AttributeError):
        core.backend = "fast"  # read-only
    with pytest.raises(ValueError, match=r"^backend: must be fast or core, got 'turbo'$"):
        DDPGAgent(3, 1, backend="turbo")


def test_a_bad_process_default_is_the_configs_one_line_too(monkeypatch):
    monkeypatch.setenv(backends.ENV_VAR, "turbo")
    with pytest.raises(ConfigError, match=r"^TORCHRL_SC_BACKEND: must be fast or core, got 'turbo'$"):
        parse_overrides(["frames=100"])


def test_fast_where_it_is_not_installed_is_one_line_before_any_work(monkeypatch):
    monkeypatch.setattr(backends, "installed", lambda: False)
    with pytest.raises(ConfigError) as err:
        parse_overrides(["backend=fast", "frames=100"]).validate()
    assert str(err.value).startswith("backend: must be fast or core, and fast needs torchrl_sc.fast")
    assert "\n" not in str(err.value)
    assert parse_overrides(["backend=core", "frames=100"]).validate().backend == "core"


def test_the_option_is_checked_and_the_old_one_is_unknown():
    with pytest.raises(ConfigError, match=r"^backend: must be fast or core, got 'turbo'$"):
        parse_overrides(["backend=turbo"]).validate()
    with pytest.raises(ConfigError, match=r"^unknown option 'fast'; use backend=fast or backend=core"):
        parse_overrides(["fast=true"])
    with pytest.raises(ConfigError, match="native_kernels: the C kernels are part of the fast backend"):
        parse_overrides(["backend=core", "native_kernels=true"]).validate()
    assert TrainConfig().backend == SESSION  # the default: the process's


@pytest.mark.parametrize(("old", "backend"), [(True, "fast"), (False, "core"), (None, SESSION)])
def test_an_old_config_json_with_fast_reads_as_its_backend(old, backend):
    data = TrainConfig(frames=100).to_dict()
    del data["backend"]
    data["fast"] = old
    cfg = TrainConfig.from_dict(json.loads(json.dumps(data)))
    assert cfg.backend == backend
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown option 'fast'"):
        TrainConfig.from_dict({**cfg.to_dict(), "fast": old})  # both: not an old folder


def test_a_run_folder_of_an_earlier_version_resumes_on_its_recorded_backend(tmp_path, capsys):
    from tests._helpers import TINY_RUN
    from torchrl_sc import cli

    cfg = parse_overrides(["algo=ga", "frames=300", "backend=core", f"log_dir={tmp_path}", *TINY_RUN]).validate()
    run_dir = Path(cli.train(cfg)["run_dir"])
    config = json.loads((run_dir / "config.json").read_text())
    del config["backend"]
    (run_dir / "config.json").write_text(json.dumps({**config, "fast": False}, indent=2))  # as 0.x wrote it
    reached = json.loads((run_dir / "summary.json").read_text())["frames"]
    backends.select("fast" if backends.installed() else "core")  # not what the folder recorded
    assert cli.main(["train", f"resume={run_dir}", f"frames={reached + 200}"]) == 0, capsys.readouterr().err
    assert json.loads((run_dir / "config.json").read_text())["backend"] == "core"
    assert "fast" not in json.loads((run_dir / "config.json").read_text())
    assert backends.selected() == "core"
