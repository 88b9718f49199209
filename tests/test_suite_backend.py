"""The test session's backend choice (``TORCHRL_SC_FAST``, see ``conftest.py``) holds in the
Python processes a test starts too: the core suite's child runs (sweeps, kill-and-resume)
must not train on the fast backend installed beside the core."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from torchrl_sc.configs.train import _fast_backend_installed


def test_a_child_process_sees_the_same_backend_as_the_suite():
    core = os.environ.get("TORCHRL_SC_FAST", "1") == "0"
    assert _fast_backend_installed() is not core
    child = subprocess.run(
        [sys.executable, "-c", "import torchrl_sc.fast"], capture_output=True, text=True, timeout=120, check=False
    )
    if core:
        assert child.returncode == 1
        assert "No module named 'torchrl_sc.fast' (TORCHRL_SC_FAST=0)" in child.stderr
    else:
        assert child.returncode == 0, child.stderr


@pytest.mark.skipif(os.environ.get("TORCHRL_SC_FAST", "1") != "0", reason="the core suite's sitecustomize")
def test_the_core_suites_sitecustomize_still_runs_the_one_it_shadows(tmp_path):
    (tmp_path / "sitecustomize.py").write_text("import os\nos.environ['OTHER_SITECUSTOMIZE'] = 'ran'\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.environ["PYTHONPATH"], str(tmp_path)]))
    code = "import os, sys; print(os.environ.get('OTHER_SITECUSTOMIZE'), type(sys.meta_path[0]).__name__)"
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert child.stdout.split() == ["ran", "NoFastBackend"], child.stderr
