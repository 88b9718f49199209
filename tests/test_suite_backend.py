"""The test session's backend choice (``TORCHRL_SC_FAST``, see ``conftest.py``) holds in the
Python processes a test starts too: the core suite's child runs (sweeps, kill-and-resume)
must not train on the fast backend installed beside the core."""

from __future__ import annotations

import os
import subprocess
import sys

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
