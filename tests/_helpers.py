"""What several test files build: replay batches, critics with a non-trivial LayerNorm, and
the scripts of ``benchmarks/`` as modules."""

import contextlib
import importlib
import logging
import sys
from pathlib import Path
from types import ModuleType

import torch
from tensordict import TensorDict
from torch import nn


def replay_batch(n: int, obs: int, act: int, *, seed: int | None = None, done_rate: float = 0.0) -> TensorDict:
    """A flat ``[n]`` batch in TorchRL's transition layout: random observations, actions in
    ``[-1, 1]`` and rewards; ``done`` / ``terminated`` with probability ``done_rate`` (none
    at 0, without a draw). ``seed``: a private generator instead of the global one."""
    g = torch.Generator().manual_seed(seed) if seed is not None else None

    def ended() -> torch.Tensor:
        if done_rate == 0:
            return torch.zeros(n, 1, dtype=torch.bool)
        return torch.rand(n, 1, generator=g) < done_rate

    return TensorDict(
        {
            "observation": torch.randn(n, obs, generator=g),
            "action": torch.rand(n, act, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, obs, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "done"): ended(),
            ("next", "terminated"): ended(),
        },
        batch_size=[n],
    )


def randomize_layer_norm(module: nn.Module, seed: int) -> None:
    """LayerNorm affine away from its (1, 0) init, so that its use and gradients are tested."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.LayerNorm):
                m.weight.copy_(1 + 0.3 * torch.randn(m.weight.shape, generator=g))
                m.bias.copy_(0.2 * torch.randn(m.bias.shape, generator=g))


# Tiny seeded runs that still reach every code path in a few thousand frames: 3 actors, one
# episode each, a 600-row buffer that wraps, learning from 200 rows, SC warm after 200 rows
# (below the buffer's capacity, or it would never warm up) over the 300 newest states.
TINY_RUN = [
    "env=Hopper-v5",
    "pop_size=3",
    "trials=1",
    "test_episodes=1",
    "buffer_size=600",
    "batch_size=32",
    "learning_starts=200",
    "sc.min_real_buffer=200",
    "sc.k=300",
    "pderl.memory=200",
    "cem.grad_actors=1",
    "progress_bar=false",
]


@contextlib.contextmanager
def logs_once(caplog, match: str, logger: str = "torchrl_sc.fast"):
    """Exactly one INFO line of ``logger`` matching ``match`` while the block runs (and no
    line of it above INFO)."""
    with caplog.at_level(logging.INFO, logger=logger):
        start = len(caplog.records)
        yield
    lines = [r.getMessage() for r in caplog.records[start:] if r.name == logger]
    assert len([m for m in lines if match in m]) == 1, lines
    assert all(r.levelno == logging.INFO for r in caplog.records[start:] if r.name == logger)


def benchmark_script(name: str) -> ModuleType:
    """The script ``benchmarks/{name}.py`` imported as a module (``benchmarks/`` is not a
    package; its folder is on ``sys.path`` only while it imports)."""
    folder = str(Path(__file__).resolve().parents[1] / "benchmarks")
    sys.path.insert(0, folder)
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(folder)
