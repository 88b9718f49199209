"""Test-session set-up: caches out of the repo, seeds, and which backend the suite runs on.

``TORCHRL_SC_BACKEND`` (:mod:`torchrl_sc.backends`) picks the backend for the whole session,
and for every Python process a test starts (they inherit it: the sweeps' and the resume
tests' child runs), as it does for any process:

* ``fast`` (default, where ``torchrl_sc/fast/`` is installed): the fast backend, C kernels
  off (``TORCHRL_SC_KERNELS=1``: on);
* ``core``: the core alone. Tests of the fast backend itself still run where it is
  installed (they build their parts with ``backend="fast"``); where ``torchrl_sc/fast/`` is
  deleted they skip (``importorskip``). CI runs the core tests once in such a copy
  (``.ci/run``).

Whatever a test registers or enables is undone after it (:mod:`torchrl_sc.backends`).
"""

import os
import sys
import tempfile

import pytest
import torch

from torchrl_sc import backends

# Keep torch.compile / inductor caches out of the system temp folder and the repo.
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchrl_sc_inductor"))
# ... and torchrl_sc's compiled kernels (torchrl_sc.fast.native) out of the user's cache folder.
os.environ.setdefault("TORCHRL_SC_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchrl_sc_native"))

BACKEND = backends.default()  # TORCHRL_SC_BACKEND, else fast where installed
os.environ[backends.ENV_VAR] = BACKEND  # the same in every child process
KERNELS = os.environ.get("TORCHRL_SC_KERNELS", "0") == "1"
backends.select(BACKEND, kernels=KERNELS and BACKEND == "fast")

collect_ignore_glob: list[str] = [] if backends.installed() else ["torchrl_sc/fast/*"]


@pytest.fixture(autouse=True)
def _seed_and_cwd(tmp_path, monkeypatch):
    # mujoco writes MUJOCO_LOG.TXT into the working directory: keep it in tmp.
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    torch.set_num_threads(1)
    yield


@pytest.fixture(autouse=True)
def _restore_backend():
    """Undo whatever a test registered or enabled (the session's backend stays as set)."""
    from torchrl_sc import backends

    before = backends.snapshot()
    kernels = sys.modules["torchrl_sc.fast.native"].enabled() if "torchrl_sc.fast.native" in sys.modules else None
    yield
    backends.restore(before)
    if kernels is not None:
        sys.modules["torchrl_sc.fast.native"].set_enabled(kernels)
