"""Shared helpers of the benchmark scripts: machine facts, commit, device, JSON output."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"

# the device the script's trainers run on (``use_device``), recorded in the machine info
_DEVICE: str | None = None


def add_device_argument(parser: Any) -> None:
    """``--device`` (default ``auto``: cuda when present) on an ``argparse`` parser."""
    parser.add_argument(
        "--device",
        default="auto",
        help="where the trainers' tensors live: cpu, cuda, cuda:N or auto (default: cuda when present, else cpu); "
        "the envs run on the CPU. Recorded in the JSON's machine info",
    )


def use_device(spec: str) -> str:
    """Resolve ``--device`` (a one-line error for a bad value), record it for
    :func:`machine_info` and return it as a string for ``TrainConfig(device=...)``."""
    from torchrl_sc.devices import resolve_device

    global _DEVICE
    try:
        _DEVICE = str(resolve_device(spec))
    except ValueError as err:
        raise SystemExit(f"--{err}") from None
    return _DEVICE


def synchronize() -> None:
    """Wait for the GPU (if the script runs on one) before reading a clock."""
    import torch

    if _DEVICE is not None and _DEVICE.startswith("cuda"):
        torch.cuda.synchronize()


def machine_info() -> dict[str, Any]:
    import gymnasium
    import mujoco
    import tensordict
    import torch
    import torchrl

    from torchrl_sc.versions import cpu

    device = _DEVICE or "cpu"
    info = {
        "device": device,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "gymnasium": gymnasium.__version__,
        "mujoco": mujoco.__version__,
    }
    if device.startswith("cuda"):
        info["cuda_device_name"] = torch.cuda.get_device_name(torch.device(device))
        info["cuda"] = torch.version.cuda
    return info


def commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
        ).stdout.splitlines()
        # a result a benchmark rewrote is output, not code: it does not make the code dirty
        dirty = [line for line in status if not line[3:].startswith("benchmarks/results/")]
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


START_COMMIT = commit()


def gemm_gflops(
    dtype=None, repeats: int = 10, *, seconds: float | None = None, warmup: int = 3, device: str | None = None
) -> float:
    """This machine's matmul throughput for a 4096 x 400 x 300 product (the critic's
    largest layer on a 4,096-row batch), in GFLOP/s; ``dtype`` defaults to float32.
    ``seconds``: time products for that long instead of counting ``repeats``. ``device``:
    where the product runs, by default the script's (``use_device``; the CPU without one),
    so that a GEMM-bound reference is measured where the benchmark runs; on a GPU the clocks
    are read after a sync."""
    import torch

    dtype = dtype or torch.float32
    device = device or _DEVICE or "cpu"
    a = torch.randn(4096, 400, dtype=dtype, device=device)
    b = torch.randn(400, 300, dtype=dtype, device=device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    for _ in range(warmup):
        a @ b
    sync()
    count, t0 = 0, time.perf_counter()
    while count < repeats if seconds is None else time.perf_counter() - t0 < seconds:
        a @ b
        count += 1
    sync()
    return 2 * 4096 * 400 * 300 * count / (time.perf_counter() - t0) / 1e9


def skip_on_device(what: str, reason: str) -> dict[str, str]:
    """Print one line saying that ``what`` is skipped on the script's device and why, and
    return the record for the result JSON's ``skipped`` list (a path that cannot run there
    is skipped, not timed somewhere else)."""
    device = _DEVICE or "cpu"
    print(f"skipped on {device}: {what} ({reason})", flush=True)
    return {"path": what, "device": device, "reason": reason}


#: why the fast backend's C kernels are skipped on a GPU (``torchrl_sc/fast/_native_lib.py``: ``on_cpu``)
CPU_ONLY_KERNELS = "the fast backend's C kernels run on CPU only"


def on_cuda() -> bool:
    """Whether the script runs on a GPU (``use_device``)."""
    return _DEVICE is not None and _DEVICE.startswith("cuda")


def write_result(name: str, payload: dict[str, Any]) -> Path:
    """Write ``benchmarks/results/NAME.json``: the ratio first, then the rest.

    ``commit`` is the checkout when the script *started* (the code that ran), not when the
    file is written, which matters for sweeps that run for hours.
    """
    RESULTS.mkdir(parents=True, exist_ok=True)
    ordered = {"ratio": payload.pop("ratio"), **payload}
    ordered["machine"] = machine_info()
    ordered["commit"] = START_COMMIT
    ordered["date"] = time.strftime("%Y-%m-%d %H:%M:%S")
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(ordered, indent=2))
    return path
