import os
import tempfile

import pytest
import torch

# Keep torch.compile / inductor caches out of the system temp folder and the repo.
os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchrl_sc_inductor"))
# ... and torchrl_sc's compiled kernels (torchrl_sc.native) out of the user's cache folder.
os.environ.setdefault("TORCHRL_SC_CACHE_DIR", os.path.join(tempfile.gettempdir(), "torchrl_sc_native"))


@pytest.fixture(autouse=True)
def _seed_and_cwd(tmp_path, monkeypatch):
    # mujoco writes MUJOCO_LOG.TXT into the working directory: keep it in tmp.
    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    torch.set_num_threads(1)
    yield
