"""Surrogate fitness speed: ``CriticFitness`` vs the official SERL method, and vs GEMM.

For n actors and an evaluation memory of k states, Eq. 5 costs ``n * k`` actor and critic
forward passes. Measured, in the same process, medians of repeats:

* ours (``fast``): ``CriticFitness(critic, k=k)`` with the fast backend on
  (``torchrl_sc.fast.enable()``; ``--kernels`` adds its C kernels) and its defaults
  (128-state chunks in fp32, 512 in bf16, one batched actor call and one critic-kernel
  call per chunk, all actors at once, the first layer's state part once per chunk), in
  fp32 and in bf16 (``dtype=torch.bfloat16``);
* ``core``: the same with the backend off (the core's chunked module path: vmapped actors,
  one TorchRL critic call per chunk), and ``compiled``: that chunk function through
  ``torch.compile`` (fp32 only; compiled once per chunk shape before timing);
* baseline: the authors' SERL scripts' method, a Python loop over actors, each scoring
  the states in batches of 1,024 (``actor(s)`` then ``critic(s, a)``), fp32 and bf16;
* the machine's GEMM throughput (4096 x 400 x 300, fp32 and bf16), measured for 0.25 s
  right before and right after each repeat of ours, turned into the time its FLOPs would
  take; the fraction of the GEMM rate is the median over repeats of those paired ratios.

The bf16 ranking is compared with fp32 (Spearman) on a critic trained for a few thousand
DDPG updates on real Hopper-v5 transitions of a random population (``--train-updates``).

The critic is ``--critic``'s: ``authors`` (default; the authors' two-stream critic with
LayerNorm, as ``DDPGAgent`` builds it) or ``text`` (the paper's ``concat(s, a)`` MLP).
FLOPs are Appendix C's (:mod:`torchrl_sc.flops`: actor + critic forward per state-actor
pair), the work the evaluation stands for; ``executed_gflop`` counts what our path
multiplies (the state-only parts once per state: for the authors' critic the state stream
and its half of the hidden product, so ours executes ~half the critic's nominal FLOPs and
its fraction of the GEMM rate on nominal FLOPs can exceed 1; ``*_executed`` fractions use
the executed FLOPs).

``--device`` (default ``auto``: cuda when present) is where the critic, the population, the
evaluation states, the compiled chunk and the GEMM reference run; clocks are read after a GPU
sync and the device (and the GPU's name) is in the JSON's machine info. The fast backend's
surrogate path (and its C kernels, ``--kernels``) runs on CPU only
(``torchrl_sc/fast/surrogate.py``): on CUDA it is skipped (one printed line, listed under
``skipped``; its fields are ``null``), and the core path, what ``CriticFitness`` runs there,
takes its place against the GEMM rate and the loop (``reference_path``).

    python benchmarks/surrogate_eval.py            # n = 10, 20; k = 5,000, 50,000; Hopper and Ant
    python benchmarks/surrogate_eval.py --quick
    python benchmarks/surrogate_eval.py --quick --device cpu --dtypes fp32
    python benchmarks/surrogate_eval.py --critic text --dtypes fp32

Every path of a case runs in the same repeat, back to back. Writes
``benchmarks/results/surrogate_eval_<critic>[_kernels][_quick].json`` (``_kernels`` only when
the C kernels ran).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from _common import (
    add_device_argument,
    gemm_gflops,
    on_cuda,
    skip_on_device,
    synchronize,
    use_device,
    write_result,
)
from tensordict import TensorDict

import torchrl_sc.fast
from torchrl_sc import (
    CriticFitness,
    DDPGAgent,
    Population,
    PopulationCollector,
    make_actor,
    make_critic,
    spearman,
)
from torchrl_sc.fast import native
from torchrl_sc.flops import forward_flops

DIMS = {"Hopper-v5": (11, 3), "Ant-v5": (105, 8)}
DTYPES = {"fp32": None, "bf16": torch.bfloat16}


def flops(n: int, k: int, obs: int, act: int, critic: str) -> float:
    """Appendix C's FLOPs of Eq. 5: ``n * k`` actor and critic forward passes."""
    return float(n * k * (forward_flops(make_actor(obs, act)) + forward_flops(make_critic(obs, act, arch=critic))))


def executed_flops(n: int, k: int, obs: int, act: int, critic: str) -> float:
    """The products our kernel path runs: what depends on the states alone once per state
    (the first layer's state columns; for the authors' critic the state stream and its 200
    columns of the 400 -> 300 product), the rest per state-actor pair."""
    actor = forward_flops(make_actor(obs, act))
    if critic == "authors":
        per_state, per_pair = 2 * (obs * 200 + 200 * 300), 2 * (act * 200 + 200 * 300 + 300)
    else:
        per_state, per_pair = 2 * obs * 400, 2 * (act * 400 + 400 * 300 + 300)
    return float(n * k * (actor + per_pair) + k * per_state)


@torch.no_grad()
def per_actor_loop(
    pop: Population, critic, states: torch.Tensor, dtype: torch.dtype | None, batch: int = 1024
) -> torch.Tensor:
    """The SERL scripts' surrogate: for each actor, Q over the states in 1,024-batches."""
    actors = [pop.individual(i).module for i in range(len(pop))]
    kind = states.device.type
    ctx = torch.autocast(kind, dtype=dtype) if dtype is not None else torch.autocast(kind, enabled=False)
    out = torch.zeros(len(actors), dtype=torch.float64, device=states.device)
    with ctx:
        for i, actor in enumerate(actors):
            for start in range(0, states.shape[0], batch):
                s = states[start : start + batch]
                td = TensorDict(observation=s, action=actor(s), batch_size=[s.shape[0]])
                out[i] += critic(td).get("state_action_value").sum(dtype=torch.float64)
    return (out / states.shape[0]).float().cpu()


def timed(fn, repeats: int) -> tuple[float, object]:
    fn()  # warm-up
    times, value = [], None
    for _ in range(repeats):
        synchronize()
        t0 = time.perf_counter()
        value = fn()
        synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), value


def timed_against_gemm(fn, gflop: float, dtype, repeats: int) -> tuple[float, object, list[float], list[float]]:
    """Median time of ``fn`` and, per repeat, the fraction of the GEMM rate it reaches,
    with the rate measured right before and right after that repeat: this VM's speed drifts
    by up to 2x within minutes, so a rate taken once per run can be off by as much."""
    fn()  # warm-up
    times, fractions, rates, value = [], [], [], None
    for _ in range(repeats):
        before = gemm_gflops(dtype, seconds=0.25, warmup=1)  # on the script's device, synced
        synchronize()
        t0 = time.perf_counter()
        value = fn()
        synchronize()
        elapsed = time.perf_counter() - t0
        rate = (before + gemm_gflops(dtype, seconds=0.25, warmup=1)) / 2
        times.append(elapsed)
        rates.append(rate)
        fractions.append(gflop / rate / elapsed)
    return statistics.median(times), value, fractions, rates


def trained_critic(updates: int, critic: str, seed: int = 0, device: str = "cpu"):
    """A DDPG critic trained on real Hopper-v5 transitions of a random population, all on
    ``device`` (the env on the CPU)."""
    torch.manual_seed(seed)
    obs, act = DIMS["Hopper-v5"]
    pop = Population.from_factory(lambda: make_actor(obs, act), 10, device=device)
    res = PopulationCollector("Hopper-v5", seed=seed, device=device).evaluate(pop, trials=10)
    data = res.transitions.to(device)
    agent = DDPGAgent(obs, act, critic=critic, device=device)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        agent.update(data[torch.randint(data.shape[0], (128,), generator=gen).to(device)])
    return agent.critic, data.get("observation"), pop


def core_paths(critic, pop: Population, states: torch.Tensor, k: int):
    """The core's fitness (backend off) and ``torch.compile`` of its chunk function."""
    core = CriticFitness(critic, k=k, backend="core")
    torchrl_sc.fast.disable()
    policy = pop.batched_policy()  # the core's vmapped actors
    n, chunk = len(pop), core.chunk_size

    def values(obs: torch.Tensor) -> torch.Tensor:
        td = TensorDict(
            {"observation": obs.expand(n, *obs.shape), "action": policy(obs.expand(n, *obs.shape))},
            batch_size=[n, obs.shape[0]],
        )
        return critic(td).get("state_action_value").reshape(n, -1).sum(1)

    compiled_values = torch.compile(values, dynamic=False)

    @torch.no_grad()
    def compiled() -> torch.Tensor:
        total = sum(compiled_values(states[i : i + chunk]).double() for i in range(0, states.shape[0], chunk))
        return (total / states.shape[0]).float()

    compiled()  # compiles (one graph per chunk shape)
    return core, compiled


class backend:
    """``with backend(on):`` the fast backend enabled or disabled for the block."""

    def __init__(self, on: bool, kernels: bool = False) -> None:
        self.on, self.kernels = on, kernels

    def __enter__(self):
        if self.on:
            torchrl_sc.fast.enable(kernels=self.kernels)
        else:
            torchrl_sc.fast.disable()

    def __exit__(self, *exc):
        torchrl_sc.fast.enable(kernels=self.kernels)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--train-updates", type=int, default=3000)
    parser.add_argument("--critic", choices=["authors", "text"], default="authors")
    parser.add_argument("--kernels", action="store_true", help="the fast path with the fast backend's C kernels")
    parser.add_argument(
        "--dtypes",
        default="fp32,bf16",
        help="comma-separated subset of fp32,bf16 (bf16 is slow without hardware support)",
    )
    add_device_argument(parser)
    args = parser.parse_args(argv)
    dtypes = [d.strip() for d in args.dtypes.split(",") if d.strip()]
    if not dtypes or any(d not in DTYPES for d in dtypes):
        parser.error(f"--dtypes must be a comma-separated subset of fp32,bf16, got {args.dtypes!r}")
    device = use_device(args.device)  # a bad or unavailable device fails here, in one line, before any work
    # the fast backend's surrogate path (kernel_fitness) is CPU only: on a GPU CriticFitness
    # would warn and take the core's module path, so "fast" would time the core under its name
    fast_ok = not on_cuda()
    skipped = []
    if not fast_ok:
        what = "fast (CriticFitness with the fast backend" + (", --kernels)" if args.kernels else ")")
        reason = "the fast backend's surrogate path and its C kernels run on CPU only; the core path is the reference"
        skipped.append(skip_on_device(what, reason))
        args.kernels = False
    ref = "fast" if fast_ok else "core"  # the path timed against the GEMM rate and the loop
    torchrl_sc.fast.enable(kernels=args.kernels)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    envs = ["Hopper-v5"] if args.quick else list(DIMS)
    ns = [10] if args.quick else [10, 20]
    ks = [5_000] if args.quick else [5_000, 50_000]
    repeats = 1 if args.quick else args.repeats
    gemm = {
        d: statistics.median(
            gemm_gflops(DTYPES[d] or torch.float32, repeats=10 if d == "fp32" else 1) for _ in range(3)
        )
        for d in dtypes
    }
    cases = []
    for env in envs:
        obs, act = DIMS[env]
        critic = make_critic(obs, act, arch=args.critic).to(device)
        for n in ns:
            pop = Population.from_factory(lambda: make_actor(obs, act), n, device=device)
            for k in ks:
                states = torch.randn(k, obs).to(device)  # drawn on the CPU: the same states on any device
                row = {
                    "env": env,
                    "n": n,
                    "k": k,
                    "gflop": flops(n, k, obs, act, args.critic) / 1e9,
                    "executed_gflop": executed_flops(n, k, obs, act, args.critic) / 1e9,
                }
                with backend(False):
                    _core, compiled = core_paths(critic, pop, states, k)
                for name in dtypes:
                    dtype = DTYPES[name]
                    core_d = CriticFitness(critic, k=k, dtype=dtype, backend="core")
                    t_ours = f_ours = None
                    if fast_ok:
                        ours = CriticFitness(critic, k=k, dtype=dtype)
                        t_ours, f_ours, fractions, rates = timed_against_gemm(
                            lambda: ours.evaluate(pop, states=states), row["gflop"], dtype, repeats
                        )
                    t_loop, f_loop = timed(lambda: per_actor_loop(pop, critic, states, dtype), repeats)
                    with backend(False):
                        if fast_ok:
                            t_core, f_core = timed(lambda: core_d.evaluate(pop, states=states), repeats)
                        else:
                            t_core, f_core, fractions, rates = timed_against_gemm(
                                lambda: core_d.evaluate(pop, states=states), row["gflop"], dtype, repeats
                            )
                        t_comp, _f_comp = timed(compiled, repeats) if dtype is None else (float("nan"), f_core)
                    t_ref, f_ref = (t_ours, f_ours) if fast_ok else (t_core, f_core)
                    row[name] = {
                        "reference_path": ref,
                        "ours_s": t_ours,
                        "core_s": t_core,
                        "compiled_s": t_comp,
                        "loop_1024_s": t_loop,
                        "fast_vs_core": t_core / t_ours if fast_ok else None,
                        "fast_vs_compiled": t_comp / t_ours if fast_ok else None,
                        "compiled_vs_core": t_core / t_comp,
                        "reference_vs_compiled": t_comp / t_ref,
                        "gemm_gflops": statistics.median(rates),
                        "gemm_bound_s": row["gflop"] / statistics.median(rates),
                        "ours_fraction_of_gemm": statistics.median(fractions),
                        "ours_fraction_of_gemm_per_repeat": fractions,
                        "ours_fraction_of_gemm_executed": statistics.median(fractions)
                        * row["executed_gflop"]
                        / row["gflop"]
                        if fast_ok
                        else None,
                        "speedup_vs_loop": t_loop / t_ref,
                        "max_abs_diff_vs_loop": float((f_ref - f_loop).abs().max()),
                        "max_abs_diff_vs_core": float((f_ours - f_core).abs().max()) if fast_ok else None,
                        "spearman_vs_core": spearman(f_ours, f_core) if fast_ok else None,
                    }
                print(
                    f"{env} n={n} k={k}: "
                    + "; ".join(
                        (f"{d} fast {row[d]['ours_s']:.3f}s " if fast_ok else f"{d} ")
                        + f"core {row[d]['core_s']:.3f}s compiled {row[d]['compiled_s']:.3f}s "
                        f"loop {row[d]['loop_1024_s']:.3f}s "
                        f"({ref} {row[d]['ours_fraction_of_gemm']:.0%} of {d} GEMM on {device})"
                        for d in dtypes
                    ),
                    flush=True,
                )
                cases.append(row)

    rho = None
    if "bf16" in dtypes:
        critic, states, pop = trained_critic(200 if args.quick else args.train_updates, args.critic, device=device)
        fast = None if fast_ok else False  # the reference path
        f32 = CriticFitness(critic, k=states.shape[0], backend="fast" if fast else "core").evaluate(pop, states=states)
        bf = CriticFitness(
            critic, k=states.shape[0], dtype=torch.bfloat16, backend="fast" if fast else "core"
        ).evaluate(pop, states=states)
        rho = spearman(bf, f32)
        print(f"bf16 vs fp32 ranking on a trained critic: Spearman {rho:.3f}")
    headline = max(cases, key=lambda r: (r["n"], r["k"], r["env"] == "Hopper-v5"))
    main_dtype = "fp32" if "fp32" in dtypes else dtypes[0]
    payload = {
        "ratio": headline[main_dtype]["reference_vs_compiled"],
        "ratio_definition": f"{main_dtype} CriticFitness time of torch.compile of the core's chunk / of the "
        + ("fast backend" if fast_ok else "core path (the fast backend's surrogate path is CPU only, skipped)")
        + f", {args.critic} critic ({headline['env']}, n={headline['n']}, k={headline['k']}), on {device}",
        "device": device,
        "reference_path": ref,
        "skipped": skipped,
        "fast_vs_core": {d: headline[d]["fast_vs_core"] for d in dtypes},
        "compiled_vs_core": headline[main_dtype]["compiled_vs_core"],
        "fraction_of_gemm": headline[main_dtype]["ours_fraction_of_gemm"],
        "kernels": args.kernels,
        "critic": args.critic,
        "dtypes": dtypes,
        "fraction_of_gemm_executed": headline[main_dtype]["ours_fraction_of_gemm_executed"],
        "speedup_vs_loop": {d: headline[d]["speedup_vs_loop"] for d in dtypes},
        "fraction_of_gemm_min": {d: min(r[d]["ours_fraction_of_gemm"] for r in cases) for d in dtypes},
        "speedup_vs_loop_min": {d: min(r[d]["speedup_vs_loop"] for r in cases) for d in dtypes},
        "bf16_vs_fp32_spearman": rho,
        "native_kernels": native.available() and fast_ok,
        "spearman_setup": None
        if rho is None
        else {
            "critic_updates": 200 if args.quick else args.train_updates,
            "actors": len(pop),
            "states": states.shape[0],
        },
        "gemm_gflops_at_start": gemm,
        "repeats": repeats,
        "cases": cases,
    }
    name = f"surrogate_eval_{args.critic}" + ("_kernels" if args.kernels else "") + ("_quick" if args.quick else "")
    path = write_result(name, payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
