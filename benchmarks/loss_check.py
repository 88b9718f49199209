"""Cost of the NaN-loss check (:class:`torchrl_sc.trainers.hooks.LossCheckHook`) on one
generation of DDPG updates: ``trainer.optim_steps`` of ``--updates`` updates with the hook
registered and with it removed, alternated ``--repeats`` times; and the hook call alone.

    python benchmarks/loss_check.py [--updates 1000] [--repeats 5] [--backend fast|core]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from _helpers import replay_batch

from torchrl_sc import make_ddpg_trainer
from torchrl_sc.trainers.hooks import LossCheckHook


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--updates", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--backend", choices=("fast", "core"), default="core", help="the stepper's backend")
    args = parser.parse_args()
    torch.set_num_threads(1)
    trainer = make_ddpg_trainer(env="Hopper-v5", frames=10, learning_starts=0, progress_bar=False, backend=args.backend)
    batch = replay_batch(5000, 11, 3, seed=0)
    trainer.replay_buffer.extend(batch)
    ops = trainer._post_optim_complete_log_ops
    hook_ops = [op for op in ops if isinstance(getattr(op[0], "__wrapped__", op[0]), LossCheckHook)]
    assert hook_ops, "the trainer has no LossCheckHook"
    fake = TensorDict(batch_size=[args.updates])  # optim_steps runs batch.numel() updates
    trainer.optim_steps(fake)  # warm-up
    times: dict[str, list[float]] = {"with": [], "without": []}
    for _ in range(args.repeats):
        for mode in ("with", "without"):
            ops[:] = [op for op in ops if op not in hook_ops] + (hook_ops if mode == "with" else [])
            t0 = time.perf_counter()
            trainer.optim_steps(fake)
            times[mode].append(time.perf_counter() - t0)
    hook = LossCheckHook()
    losses = TensorDict(loss_actor=torch.tensor(0.1), loss_value=torch.tensor(0.2), pred_value=torch.zeros(128))
    t0 = time.perf_counter()
    for i in range(1000):
        hook(i, losses)
    call = (time.perf_counter() - t0) / 1000
    res = {
        "updates_per_generation": args.updates,
        "stepper": type(trainer.optimization_stepper).__name__,
        "median_s_with_check": statistics.median(times["with"]),
        "median_s_without_check": statistics.median(times["without"]),
        "hook_call_us": call * 1e6,
        "hook_share_of_generation": call / statistics.median(times["without"]),
        "device": "cpu",
    }
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
