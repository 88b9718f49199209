"""Replay-buffer memory: peak RSS of a 1M-transition Ant-v5 buffer vs its raw tensor bytes,
and the surrogate's evaluation memory read from the buffer without copying it.

The buffer is built as the trainers build it (``trainers/build.py``: ``TensorDictReplayBuffer(
storage=LazyTensorStorage(capacity), batch_size=128)``) and filled with synthetic
transitions in the collector's layout (``collectors/population.py``, ``_to_transitions``):
``observation [obs] f32``, ``action [act] f32``, ``individual i64``, ``("next",
observation [obs] f32 / reward [1] f32 / done, terminated, truncated [1] bool)``, Ant-v5's
dims from ``check_env_id``.

The measurement runs in a fresh child process so that its RSS baseline is clean: RSS
(``/proc/self/status`` VmRSS) after the imports, the Ant env check and the critic (baseline),
then ``extend`` in chunks of 10,000 transitions up to capacity, then the peak RSS (VmHWM;
``ru_maxrss`` is recorded too). Raw bytes = sum over the storage's leaves of
numel * element_size for ``capacity`` rows.

Evaluation memory: ``CriticFitness(make_critic(obs, act), rb, k=50_000).evaluation_memory()``
is called (a) with the buffer half full, (b) full but not yet wrapped: the k newest states
are contiguous, the result must be a view sharing the storage's ``observation`` column
(same ``untyped_storage().data_ptr()``) and RSS must not grow; (c) after one more chunk has
wrapped the write cursor: the k newest rows straddle the end, so just those k rows are
gathered (a copy of k * obs * 4 bytes, not of the buffer). RSS growth is measured across
each call.

``--device`` (default ``auto``: cuda when present) is where the buffer's storage, the
transitions written to it and the critic live, as the trainers build them
(``LazyTensorStorage(capacity, device=device)``). On CUDA the storage is GPU memory, which
RSS does not see, so the measure is the CUDA caching allocator's instead
(``torch.cuda.memory_allocated`` for the baseline and each evaluation-memory call,
``max_memory_allocated`` for the peak; RSS is still recorded). Clocks are read after a GPU
sync and the device (and the GPU's name) is in the JSON's machine info.

Ratio first: (peak - baseline) / raw bytes, of RSS on the CPU, of allocated GPU memory on
CUDA (target <= 1.2). Writes ``benchmarks/results/memory[_quick].json``.

    python benchmarks/memory.py           # 1M transitions, ~1 GB, under a minute
    python benchmarks/memory.py --quick   # 100k transitions
    python benchmarks/memory.py --quick --device cpu
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from _common import add_device_argument, synchronize, use_device, write_result

ENV = "Ant-v5"
CHUNK = 10_000
K = 50_000


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def rss() -> int:
    """Current resident set size, bytes."""
    return _status_kb("VmRSS") * 1024


def hwm() -> int:
    """Peak resident set size of this process so far, bytes."""
    return _status_kb("VmHWM") * 1024


def child(capacity: int, device: str = "cpu") -> dict:
    import gc
    import resource

    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_sc import CriticFitness, make_critic
    from torchrl_sc.envs.batched import check_env_id

    use_device(device)  # for synchronize()
    cuda = device.startswith("cuda")

    def used() -> int:
        """What the buffer occupies now: RSS on the CPU, allocated GPU memory on CUDA."""
        return torch.cuda.memory_allocated(device) if cuda else rss()

    def peak() -> int:
        return torch.cuda.max_memory_allocated(device) if cuda else hwm()

    torch.set_num_threads(1)
    obs_dim, act_dim = check_env_id(ENV)
    critic = make_critic(obs_dim, act_dim).to(device)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity, device=device), batch_size=128)
    surrogate = CriticFitness(critic, rb, k=K)
    gen = torch.Generator(device=device).manual_seed(0)  # the transitions drawn where they are stored

    def chunk(n: int) -> TensorDict:
        done = torch.rand(n, 1, generator=gen, device=device) < 0.01
        return TensorDict(
            {
                "observation": torch.randn(n, obs_dim, generator=gen, device=device),
                "action": torch.rand(n, act_dim, generator=gen, device=device) * 2 - 1,
                "individual": torch.randint(10, (n,), generator=gen, device=device),
                "next": TensorDict(
                    {
                        "observation": torch.randn(n, obs_dim, generator=gen, device=device),
                        "reward": torch.randn(n, 1, generator=gen, device=device),
                        "done": done,
                        "terminated": done.clone(),
                        "truncated": torch.zeros(n, 1, dtype=torch.bool, device=device),
                    },
                    batch_size=[n],
                ),
            },
            batch_size=[n],
            device=device,
        )

    def column() -> torch.Tensor:
        from torchrl_sc.fitness.critic import storage_column

        return storage_column(rb.storage, "observation")

    def eval_memory_check(label: str) -> dict:
        gc.collect()
        synchronize()
        before = used()
        mem = surrogate.evaluation_memory()
        synchronize()
        after = used()
        col = column()
        shares = mem.untyped_storage().data_ptr() == col.untyped_storage().data_ptr()
        size, wc = len(rb), int(rb.write_count)
        newest = (wc - 1) % capacity
        out = {
            "case": label,
            "buffer_len": size,
            "write_count": wc,
            "rows": mem.shape[0],
            "shares_storage_with_buffer": bool(shares),
            "is_contiguous_view": bool(shares and mem.is_contiguous()),
            "newest_row_matches": bool(torch.equal(mem[-1], col[newest])),
            "rss_growth_bytes": after - before,  # on CUDA: of allocated GPU memory
            "rows_bytes": mem.numel() * mem.element_size(),
        }
        del mem
        return out

    gc.collect()
    if cuda:
        synchronize()
        torch.cuda.reset_peak_memory_stats(device)
    baseline_rss, baseline_hwm = used(), peak()
    host_baseline_rss = rss()
    checks = []
    synchronize()
    t0 = time.perf_counter()
    for start in range(0, capacity, CHUNK):
        rb.extend(chunk(min(CHUNK, capacity - start)))
        if len(rb) == capacity // 2:
            checks.append(eval_memory_check("half full (no wrap)"))
    synchronize()
    fill_s = time.perf_counter() - t0
    gc.collect()
    peak_hwm = peak()
    full_rss = used()
    ru_maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    data = rb.storage._storage
    leaves = {
        "/".join(k) if isinstance(k, tuple) else k: {
            "shape": list(v.shape),
            "dtype": str(v.dtype),
            "bytes": v.numel() * v.element_size(),
        }
        for k, v in data.items(True, True)
    }
    raw = sum(v["bytes"] for v in leaves.values())
    checks.append(eval_memory_check("full, not wrapped"))
    rb.extend(chunk(CHUNK))
    checks.append(eval_memory_check("wrapped (write cursor past the end)"))
    return {
        "device": device,
        "measure": "torch.cuda.memory_allocated / max_memory_allocated" if cuda else "RSS (VmRSS / VmHWM)",
        "host_rss_baseline_bytes": host_baseline_rss,
        "host_rss_when_full_bytes": rss(),
        "cuda_max_memory_reserved_bytes": torch.cuda.max_memory_reserved(device) if cuda else None,
        "obs_dim": obs_dim,
        "action_dim": act_dim,
        "capacity": capacity,
        "chunk": CHUNK,
        "k": K,
        "baseline_rss_bytes": baseline_rss,
        "baseline_hwm_bytes": baseline_hwm,
        "peak_rss_bytes": peak_hwm,
        "rss_when_full_bytes": full_rss,
        "ru_maxrss_bytes": ru_maxrss,
        "raw_bytes": raw,
        "bytes_per_transition_raw": raw / capacity,
        "storage_leaves": leaves,
        "fill_seconds": fill_s,
        "evaluation_memory": checks,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="100k transitions")
    parser.add_argument("--capacity", type=int, default=1_000_000)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    add_device_argument(parser)
    args = parser.parse_args(argv)
    if args.quick:
        args.capacity = 100_000
    if args.child:
        print(json.dumps(child(args.capacity, args.device)))
        return 0
    device = use_device(args.device)  # a bad or unavailable device fails here, in one line, before any work
    proc = subprocess.run(
        [sys.executable, __file__, "--child", "--capacity", str(args.capacity), "--device", device],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr)
        return proc.returncode
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    growth = res["peak_rss_bytes"] - res["baseline_rss_bytes"]
    ratio = growth / res["raw_bytes"]
    views = [c for c in res["evaluation_memory"] if c["case"] != "wrapped (write cursor past the end)"]
    payload = {
        "ratio": ratio,
        "ratio_definition": f"{ENV} replay buffer of {res['capacity']:,} transitions on {device}: "
        + (
            "(peak allocated GPU memory - allocated after the critic) / raw tensor bytes of the storage"
            if device.startswith("cuda")
            else "(peak RSS - RSS after imports) / raw tensor bytes of the storage"
        )
        + "; target <= 1.2",
        "rss_growth_bytes": growth,
        "evaluation_memory_is_view": all(c["shares_storage_with_buffer"] for c in views),
        "evaluation_memory_max_rss_growth_bytes_no_wrap": max(c["rss_growth_bytes"] for c in views),
        "note": "measured in a fresh child process; evaluation_memory() returns a view of the buffer's "
        "observation column while the k newest rows are contiguous, and gathers just those k rows "
        "(a k * obs * 4 byte copy, not the buffer) once the write cursor has wrapped",
        "threads": 1,
        **res,
    }
    path = write_result("memory_quick" if args.quick else "memory", payload)
    print(
        f"{ENV}, {res['capacity']:,} transitions on {device} ({res['measure']}): raw {res['raw_bytes'] / 2**20:.1f} MiB, RSS growth "
        f"{growth / 2**20:.1f} MiB, ratio {ratio:.3f}"
    )
    for c in res["evaluation_memory"]:
        print(
            f"  evaluation memory, {c['case']}: {c['rows']} rows, shares buffer storage "
            f"{c['shares_storage_with_buffer']}, RSS growth {c['rss_growth_bytes'] / 2**20:.2f} MiB "
            f"(rows {c['rows_bytes'] / 2**20:.1f} MiB)"
        )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
