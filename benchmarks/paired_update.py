"""The fused DDPG update (authors' critic, batch 128, Hopper sizes) with and without the
paired critic pass (:mod:`torchrl_sc.fast.paired`: the state stream and its share of the
hidden product once for the replayed and the actor's rows), in one process, blocks of
updates alternating (order swapped every repeat); the ratio is the median over repeats of
the two blocks' times in the same repeat.

``--device`` (default ``auto``: cuda when present) is where the agents (networks, targets,
optimizer states) and the replay batches live; clocks are read after a GPU sync and the
device (and the GPU's name) is in the JSON's machine info. On CUDA, ``--kernels`` is skipped
(the fast backend's C kernels run on CPU only; one printed line, listed under ``skipped``)
and both blocks run without them.

    python benchmarks/paired_update.py                # 10 repeats of 100 updates
    python benchmarks/paired_update.py --kernels      # with the C kernels (CPU only)
    python benchmarks/paired_update.py --quick --device cpu   # 2 repeats of 20 updates

Writes ``benchmarks/results/paired_update[_kernels][_quick].json`` (``_kernels`` only when the
C kernels ran).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from _common import (
    CPU_ONLY_KERNELS,
    add_device_argument,
    on_cuda,
    skip_on_device,
    synchronize,
    use_device,
    write_result,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's torchrl_sc, not an installed one
from _helpers import randomize_layer_norm, replay_batch

import torchrl_sc.fast
from torchrl_sc import DDPGAgent

OBS, ACT, BATCH = 11, 3, 128


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--kernels", action="store_true", help="with the fast backend's C kernels (CPU only)")
    parser.add_argument("--quick", action="store_true", help="2 repeats of 20 updates")
    add_device_argument(parser)
    args = parser.parse_args(argv)
    device = use_device(args.device)  # a bad or unavailable device fails here, in one line, before any work
    if args.quick:
        args.repeats, args.updates = 2, 20
    skipped = []
    if args.kernels and on_cuda():
        skipped.append(skip_on_device("--kernels: both blocks with the C kernels", CPU_ONLY_KERNELS))
        args.kernels = False  # both blocks run without them, on the GPU
    torch.set_num_threads(1)
    torchrl_sc.fast.enable(kernels=args.kernels)
    agents = {}
    for name in ("kernel_2B", "paired"):
        torch.manual_seed(0)
        agents[name] = DDPGAgent(OBS, ACT, device=device)
        randomize_layer_norm(agents[name].critic, 1)
    agents["kernel_2B"].stepper.fused_actor_critic.paired = None  # the [2B] MLPKernel call
    assert agents["paired"].stepper.fused_actor_critic.paired is not None
    batches = [replay_batch(BATCH, OBS, ACT, seed=i).to(device) for i in range(50)]

    def block(agent: DDPGAgent) -> float:
        synchronize()
        t0 = time.perf_counter()
        for i in range(args.updates):
            agent.stepper.step(None, batches[i % len(batches)])
        synchronize()
        return (time.perf_counter() - t0) / args.updates * 1e3

    for agent in agents.values():  # warm-up
        block(agent)
    rows = []
    for r in range(args.repeats):
        order = list(agents) if r % 2 == 0 else list(reversed(agents))
        rows.append({name: block(agents[name]) for name in order})
        print({k: round(v, 2) for k, v in rows[-1].items()}, flush=True)
    payload = {  # "ratio": [2B] time / paired time, median over repeats
        "ms_per_update_median": {k: statistics.median(row[k] for row in rows) for k in agents},
        "ratio": (ratio := statistics.median(row["kernel_2B"] / row["paired"] for row in rows)),
        "device": device,
        "kernels": args.kernels,
        "skipped": skipped,
        "updates_per_block": args.updates,
        "repeats": rows,
    }
    name = "paired_update" + ("_kernels" if args.kernels else "") + ("_quick" if args.quick else "")
    path = write_result(name, payload)
    print(f"wrote {path}: paired / [2B] speed-up {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
