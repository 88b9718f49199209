"""Test-session set-up: caches out of the repo, seeds, and which backend the suite runs on.

``TORCHRL_SC_FAST`` picks the backend for the whole session:

* ``1`` (default): the fast backend on (:func:`torchrl_sc.fast.enable`), C kernels off;
* ``kernels``: the fast backend with its C kernels;
* ``0``: the core alone, with ``torchrl_sc.fast`` made unimportable, as if its folder were
  deleted (its modules are not collected; tests that need it skip via ``importorskip``).

Whatever a test registers or enables is undone after it (:mod:`torchrl_sc.backends`).
"""

import os
import runpy
import sys
import tempfile

import pytest
import torch

# Keep torch.compile / inductor caches out of the system temp folder and the repo.
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchrl_sc_inductor"))
# ... and torchrl_sc's compiled kernels (torchrl_sc.fast.native) out of the user's cache folder.
os.environ.setdefault("TORCHRL_SC_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchrl_sc_native"))

FAST = os.environ.get("TORCHRL_SC_FAST", "1")
if FAST not in ("0", "1", "kernels"):
    raise ValueError(f"TORCHRL_SC_FAST must be 0, 1 or kernels, got {FAST!r}")


collect_ignore_glob: list[str] = ["tests/no_fast_site/*"]  # never imported by the suite itself
if FAST == "0":
    # This process and every Python process a test starts (the sweep's and the resume tests'
    # child runs): tests/no_fast_site/sitecustomize.py hides torchrl_sc.fast in each.
    _site = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tests", "no_fast_site")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (_site, os.environ.get("PYTHONPATH")) if p)
    runpy.run_path(os.path.join(_site, "sitecustomize.py"))  # ... and installs the finder here
    collect_ignore_glob.append("torchrl_sc/fast/*")
else:
    import torchrl_sc.fast

    torchrl_sc.fast.enable(kernels=FAST == "kernels")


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
