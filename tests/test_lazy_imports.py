"""The package's public names load on first use (PEP 562), and the command line's light
paths (``--help``, ``sweep --help``, ``sweep experiment=list``, ``sweep status``, bad input)
answer without importing torch."""

from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

import torchrl_sc


def _type_checking_imports() -> dict[str, tuple[str, ...]]:
    tree = ast.parse(Path(torchrl_sc.__file__).read_text())
    (block,) = [n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING"]
    return {n.module: tuple(a.name for a in n.names) for n in block.body if isinstance(n, ast.ImportFrom)}


def test_the_lazy_table_matches_the_static_imports_and_all():
    assert _type_checking_imports() == torchrl_sc._EXPORTS
    names = [n for names in torchrl_sc._EXPORTS.values() for n in names]
    assert len(names) == len(set(names)) and sorted(names) == sorted(torchrl_sc.__all__)


@pytest.mark.parametrize("name", sorted(torchrl_sc.__all__))
def test_every_public_name_is_its_modules_object(name):
    module = importlib.import_module(torchrl_sc._ORIGIN[name])
    assert getattr(torchrl_sc, name) is getattr(module, name)
    assert name in dir(torchrl_sc)


def test_unknown_names_and_subpackages():
    with pytest.raises(AttributeError, match="module 'torchrl_sc' has no attribute 'no_such_name'"):
        torchrl_sc.no_such_name  # noqa: B018
    assert torchrl_sc.lab.sweep is importlib.import_module("torchrl_sc.lab.sweep")  # a subpackage, on first use


def test_the_light_command_paths_do_not_import_torch(tmp_path):
    sweep = tmp_path / "sweep"
    (sweep / "Hopper-v5__erl__0").mkdir(parents=True)
    (sweep / "sweep.json").write_text(json.dumps({"runs": {"Hopper-v5__erl__0": {"options": ["frames=1000"]}}}))
    script = f"""
import contextlib, io, sys
from torchrl_sc.cli import main
codes = []
with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.redirect_stderr(io.StringIO()) as err:
    for argv in (["--help"], ["sweep", "--help"], ["sweep", "experiment=list"], ["sweep", "status", {str(sweep)!r}],
                 ["sweep", "status", "sweep_dir=/no/such/sweep"], ["sweep", "workers=two"], ["sweep"]):
        codes.append(main(argv))
heavy = [m for m in ("torch", "tensordict", "torchrl", "gymnasium", "mujoco") if m in sys.modules]
print(codes, heavy, "Hopper-v5__erl__0  pending" in out.getvalue(), err.getvalue().count("error:"))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240, check=True)
    assert done.stdout.split("\n")[0] == "[0, 0, 0, 0, 2, 2, 2] [] True 2", done.stdout + done.stderr


@pytest.mark.slow  # ~15-25 s; test_sweep's finished sweep checks the parent's imports in the default tier
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the peak RSS in /proc")
def test_the_sweep_parent_checks_its_runs_without_importing_torch(tmp_path):
    # every run's config is checked (env ids, devices: torch) in a short-lived child; the
    # parent, which lives as long as the sweep, held 750-900 MB for it
    script = f"""
import sys
from torchrl_sc.lab.sweep.command import validated_plan
from torchrl_sc.lab.sweep.grid import check_run_folders, check_same_sweep
from torchrl_sc.configs.checks import ConfigError
args = ["algo=erl,serl-g", "env=Hopper-v5", "seeds=2", "frames=3000", "sc.x=0.5", "sweep_dir={tmp_path / "s"}"]
plan = validated_plan(args)
check_same_sweep(plan), check_run_folders(plan)
try:
    validated_plan(["env=Hoper-v5", "sweep_dir={tmp_path / "t"}"])  # found by a check that needs gymnasium
except ConfigError as err:
    error = str(err)
heavy = [m for m in ("torch", "tensordict", "torchrl", "gymnasium", "mujoco") if m in sys.modules]
print([r.name for r in plan.runs], plan.budgets["Hopper-v5__serl-g__1"], plan.configs["Hopper-v5__serl-g__1"]["sc"]["x"])
peak_mb = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) // 1024  # not ru_maxrss: exec keeps it
print(heavy, peak_mb < 200, error)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240, check=True)
    lines = done.stdout.splitlines()
    names = ["Hopper-v5__erl__0", "Hopper-v5__erl__1", "Hopper-v5__serl-g__0", "Hopper-v5__serl-g__1"]
    assert lines[0] == f"{names} 3000 0.5", done.stdout + done.stderr
    assert lines[1].startswith("[] True env: unknown gymnasium id 'Hoper-v5'"), done.stdout + done.stderr
    assert not (tmp_path / "s").exists() and not (tmp_path / "t").exists()  # checking writes nothing
