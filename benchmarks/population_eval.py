"""Population evaluation throughput: real episodes of n = 10 actors, env steps per second.

For each env (Hopper-v5, HalfCheetah-v5) one population of 10 randomly initialised actors
(``make_actor``: obs -> 64 -> 64 -> act, LayerNorm, tanh) is evaluated, one episode per
actor, four ways, all in this process, with the *same* actors (same parameters):

* ours: ``PopulationCollector(env_id, seed=...).evaluate(pop, trials=1, store=True)``: all
  10 episodes side by side in one ``BatchedGymEnv``, one batched policy call per step, the
  loop on the env's numpy step buffers, the transitions assembled in TorchRL layout (as the
  trainers store them).
* ours on TorchRL envs: the same call with ``PopulationCollector(lambda b: SerialEnv(b,
  partial(GymEnv, env_id)), seed=...)`` (``ours_serial_env``: TorchRL's ``env.step`` /
  ``env.reset`` with TensorDicts at every step, in this process) and with a
  ``ParallelEnv`` of ``GymEnv`` (``ours_parallel_env``: one forked process per sub-env).
  Same episode seeds, so the same episodes as ours (``variants_same_transitions_as_ours``).
* plain gymnasium loop: for each individual ``i``, its own ``gymnasium.make(env_id)``
  (created once, outside the timing), ``reset(seed=...)`` with the seed that ours used for
  that individual's episode, then ``net(torch.as_tensor(obs)).numpy()`` under ``no_grad``
  and ``env.step`` until terminated or truncated. ``net`` is ``pop.individual(i).module``.
* naive TorchRL: one ``TransformedEnv(GymEnv(env_id), DoubleToFloat())`` (created once;
  MuJoCo observations are float64, the actors float32), then for each
  individual ``env.rollout(max_steps=1000, policy=pop.individual(i),
  break_when_any_done=True)`` under ``no_grad``; steps = the rollout's numel.

Random actors on Hopper fall after ~20-100 steps while HalfCheetah episodes always last
1,000 steps, so the rate is steps actually taken / seconds. A repeat is ``calls`` evaluation
calls of each method (Hopper needs several to take a measurable number of steps); within a
repeat the methods alternate call by call (each variant of ours, then the plain loop on the
seeds ours just used), so that changes of this VM's speed, which happen within seconds,
hit all of them; medians over repeats are reported, the per-repeat ratios beside them. The plain loop replays ours' episode seeds, so its returns should equal ours'
fitness: ``same_returns`` records that (``np.allclose``, ``atol=1e-3``). It holds on short
Hopper episodes; over 1,000 HalfCheetah steps the ~1-ulp difference between the vmapped
population forward and ``net(obs)`` is amplified by the dynamics, so ``replay_check`` also
replays ours' stored actions in plain gymnasium (which must reproduce ours' returns).

``two_process_ceiling``: raw ``env.step`` throughput of two processes at once over one
process alone, the machine's bound on what a second process (a ``ParallelEnv``) can add.

Ratio first: ours (in-process ``BatchedGymEnv``, the default) steps/s / plain gymnasium
loop steps/s on Hopper-v5 (target >= 1.5 on the 2-core reference machine). Writes
``benchmarks/results/population_eval[_quick].json``.

    python benchmarks/population_eval.py           # ~10 minutes on a loaded 2-core machine
    python benchmarks/population_eval.py --quick   # smoke run, ~1 minute

``--backend`` picks the population's forward (``core``: ``torch.vmap``; ``fast``, the
default: ``torchrl_sc.fast.enable()``; ``kernels``: with its C kernels), ``--device`` where
ours' policy runs; both are recorded in the result.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from functools import partial

import gymnasium
import numpy as np
import torch
from _common import add_device_argument, use_device, write_result
from torchrl.envs import (
    DoubleToFloat,
    EnvBase,
    GymEnv,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
)

from torchrl_sc import Population, PopulationCollector, make_actor
from torchrl_sc.envs.batched import check_env_id

N = 10


def plain_loop(envs, nets, seeds: list[int]) -> tuple[int, list[float], list[int]]:
    """One episode per individual with plain gymnasium; returns (steps, returns, lengths)."""
    steps, returns, lengths = 0, [], []
    with torch.no_grad():
        for env, net, seed in zip(envs, nets, seeds):
            obs, _ = env.reset(seed=seed)
            total, length = 0.0, 0
            while True:
                action = net(torch.as_tensor(obs, dtype=torch.float32)).detach().numpy()
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                length += 1
                if terminated or truncated:
                    break
            steps += length
            returns.append(total)
            lengths.append(length)
    return steps, returns, lengths


def naive_torchrl(env: EnvBase, actors) -> tuple[int, int]:
    """One ``env.rollout`` per individual; returns (steps, episodes)."""
    steps = 0
    with torch.no_grad():
        for actor in actors:
            td = env.rollout(max_steps=1000, policy=actor, break_when_any_done=True)
            steps += td.numel()
    return steps, len(actors)


def replay_check(env, nets, res) -> dict:
    """Untimed: replay ours' stored actions in plain gymnasium with ours' seeds (the env side
    must reproduce ours' returns exactly), and compare ours' first action of each episode
    with ``net(obs)`` on the same first observation (the policy arithmetic)."""
    tr = res.transitions
    replay_returns, first_action_diff = [], 0.0
    with torch.no_grad():
        for i, net in enumerate(nets):
            mine = tr[tr["individual"] == i]
            env.reset(seed=int(res.seeds[i, 0]))
            total = 0.0
            for a in mine["action"].numpy():
                total += float(env.step(a)[1])
            replay_returns.append(total)
            d = (net(mine["observation"][0]) - mine["action"][0]).abs().max()
            first_action_diff = max(first_action_diff, float(d))
    ours = res.returns[:, 0].numpy()
    return {
        "replayed_actions_same_returns": bool(np.allclose(ours, np.asarray(replay_returns), atol=1e-3)),
        "max_abs_replay_return_diff": float(np.abs(ours - np.asarray(replay_returns)).max()),
        "max_abs_first_action_diff_vs_net": first_action_diff,
    }


def _raw_steps(env_id: str, steps: int, queue) -> None:
    env = gymnasium.make(env_id)
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            env.reset()
    queue.put(steps / (time.perf_counter() - t0))
    env.close()


def two_process_ceiling(env_id: str, steps: int, repeats: int) -> dict:
    """The machine's limit for stepping envs in two processes: raw ``env.step`` (zero
    actions, no policy) in one process, then in two processes at once; medians. Stepping the
    sub-envs in two processes cannot gain more than ``two_over_one`` over one process."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    one, two = [], []
    for _ in range(repeats):
        p = ctx.Process(target=_raw_steps, args=(env_id, steps, queue))
        p.start()
        p.join()
        one.append(queue.get())
        ps = [ctx.Process(target=_raw_steps, args=(env_id, steps, queue)) for _ in range(2)]
        for p in ps:
            p.start()
        for p in ps:
            p.join()
        two.append(queue.get() + queue.get())
    return {
        "one_process_steps_per_s": statistics.median(one),
        "two_processes_steps_per_s": statistics.median(two),
        "two_over_one": statistics.median(b / a for a, b in zip(one, two)),
        "steps": steps,
        "repeats": repeats,
    }


def bench_env(env_id: str, calls: int, repeats: int, seed: int, device: torch.device) -> dict:
    obs_dim, act_dim = check_env_id(env_id)
    torch.manual_seed(seed)
    pop = Population.from_factory(lambda: make_actor(obs_dim, act_dim), N)
    actors = [pop.individual(i) for i in range(N)]
    nets = [a.module for a in actors]
    # ours: the default (in-process BatchedGymEnv, numpy step buffers); the same collector
    # on TorchRL's SerialEnv and ParallelEnv of GymEnv (TensorDicts per step)
    make = partial(GymEnv, env_id)
    # ours' policy runs on ``device`` (the envs stay on the CPU); the plain loop on the CPU
    ours_pop = pop if device.type == "cpu" else Population(make_actor(obs_dim, act_dim), pop.params.to(device))
    variants = {
        "ours": PopulationCollector(env_id, seed=seed, device=device),
        "ours_serial_env": PopulationCollector(lambda b: SerialEnv(b, make), seed=seed, device=device),
        "ours_parallel_env": PopulationCollector(
            lambda b: ParallelEnv(b, make, mp_start_method="fork"), seed=seed, device=device
        ),
    }
    gym_envs = [gymnasium.make(env_id) for _ in range(N)]
    # MuJoCo observations are float64; DoubleToFloat is TorchRL's standard cast for float32 actors.
    trl_env = TransformedEnv(GymEnv(env_id), DoubleToFloat())
    trl_env.set_seed(seed)

    # Warm-up, cheap: build the collectors' batched envs of N sub-envs, run the batched
    # forward once, one plain forward + reset, one short TorchRL rollout.
    for c in variants.values():
        c._get_env(N)
    with torch.no_grad():
        pop(torch.zeros(N, obs_dim), per_individual=True)
        nets[0](torch.zeros(obs_dim))
    gym_envs[0].reset(seed=seed)
    with torch.no_grad():
        trl_env.rollout(max_steps=5, policy=actors[0])

    runs = {k: [] for k in variants} | {"plain_gymnasium": [], "naive_torchrl": []}
    same, max_diff, same_lengths, first = True, 0.0, True, None
    same_variants = {k: True for k in variants if k != "ours"}
    for _ in range(repeats):
        # call by call: each variant of ours (the same seed stream: the same episodes), then
        # the plain gymnasium loop on the seeds ours just used, so that every method of a
        # repeat sees the same machine state (this VM's speed changes within seconds)
        seconds = {k: 0.0 for k in variants} | {"plain_gymnasium": 0.0}
        steps = {k: 0 for k in seconds}
        results, rets, lens = [], [], []
        for _ in range(calls):
            for name, collector in variants.items():
                t0 = time.perf_counter()
                r = collector.evaluate(ours_pop, trials=1, store=True)
                seconds[name] += time.perf_counter() - t0
                steps[name] += r.frames
                if name == "ours":
                    results.append(r)
                else:
                    a = results[-1]
                    same_variants[name] &= bool(
                        torch.equal(a.returns, r.returns) and (a.transitions == r.transitions).all()
                    )
            t0 = time.perf_counter()
            s, ret, ln = plain_loop(gym_envs, nets, results[-1].seeds[:, 0].tolist())
            seconds["plain_gymnasium"] += time.perf_counter() - t0
            steps["plain_gymnasium"] += s
            rets.append(ret)
            lens.append(ln)
        for name in seconds:
            runs[name].append(
                {
                    "steps": steps[name],
                    "episodes": N * calls,
                    "seconds": seconds[name],
                    "steps_per_s": steps[name] / seconds[name],
                }
            )
        first = first if first is not None else results[0]
        for r, ret, ln in zip(results, rets, lens):
            ours_ret = r.fitness.double().numpy()
            same &= bool(np.allclose(ours_ret, np.asarray(ret), atol=1e-3))
            max_diff = max(max_diff, float(np.abs(ours_ret - np.asarray(ret)).max()))
            same_lengths &= r.lengths[:, 0].tolist() == ln
        # naive TorchRL rollouts
        t0 = time.perf_counter()
        steps = episodes = 0
        for _ in range(calls):
            s, e = naive_torchrl(trl_env, actors)
            steps += s
            episodes += e
        dt = time.perf_counter() - t0
        runs["naive_torchrl"].append({"steps": steps, "episodes": episodes, "seconds": dt, "steps_per_s": steps / dt})

    replay = replay_check(gym_envs[0], nets, first)
    for c in variants.values():
        c.shutdown()
    for e in gym_envs:
        e.close()
    trl_env.close()
    med = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in runs.items()}
    per_repeat_ratio = [o["steps_per_s"] / p["steps_per_s"] for o, p in zip(runs["ours"], runs["plain_gymnasium"])]
    return {
        "ours_serial_env_over_plain_gymnasium": med["ours_serial_env"] / med["plain_gymnasium"],
        "ours_parallel_env_over_plain_gymnasium": med["ours_parallel_env"] / med["plain_gymnasium"],
        "variants_same_transitions_as_ours": same_variants,
        "obs_dim": obs_dim,
        "action_dim": act_dim,
        "calls_per_repeat": calls,
        "episodes_per_repeat": N * calls,
        "steps_per_s": med,
        "ours_over_plain_gymnasium": med["ours"] / med["plain_gymnasium"],
        "ours_over_naive_torchrl": med["ours"] / med["naive_torchrl"],
        "ours_over_plain_per_repeat": per_repeat_ratio,
        "mean_episode_length_ours": statistics.fmean(r["steps"] / r["episodes"] for r in runs["ours"]),
        "mean_episode_length_naive_torchrl": statistics.fmean(
            r["steps"] / r["episodes"] for r in runs["naive_torchrl"]
        ),
        "same_returns": same,
        "same_returns_note": "plain loop on ours' episode seeds vs ours' fitness; long episodes can differ because "
        "the vmapped per-individual forward and net(obs) differ by ~1 ulp and the dynamics "
        "amplify it, see replay_check",
        "replay_check": replay,
        "same_lengths": same_lengths,
        "max_abs_return_diff": max_diff,
        "runs": runs,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="2 repeats, fewer calls per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    add_device_argument(parser)  # where ours' policy runs (default auto: cuda when present)
    parser.add_argument(
        "--backend",
        choices=("core", "fast", "kernels"),
        default="fast",
        help="the population's forward: core (torch.vmap), fast (torchrl_sc.fast: batched matmuls, the default "
        "when enabled), kernels (fast with its C kernels)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.backend != "core":
        import torchrl_sc.fast

        torchrl_sc.fast.enable(kernels=args.backend == "kernels")
    device = torch.device(use_device(args.device))
    calls = {"Hopper-v5": 20, "HalfCheetah-v5": 2}
    if args.quick:
        args.repeats, calls = 2, {"Hopper-v5": 3, "HalfCheetah-v5": 1}
    out = {}
    for env_id, c in calls.items():
        res = bench_env(env_id, c, args.repeats, args.seed, device)
        res["two_process_ceiling"] = two_process_ceiling(
            env_id, 2_000 if args.quick else 20_000, 1 if args.quick else 3
        )
        out[env_id] = res
        m = res["steps_per_s"]
        print(
            f"{env_id} (policy on {device}, {args.backend} backend): ours {m['ours']:.0f} steps/s, on SerialEnv {m['ours_serial_env']:.0f}, on ParallelEnv "
            f"{m['ours_parallel_env']:.0f}, same transitions {res['variants_same_transitions_as_ours']}, plain gymnasium {m['plain_gymnasium']:.0f}, "
            f"naive TorchRL {m['naive_torchrl']:.0f}; ours/plain {res['ours_over_plain_gymnasium']:.2f}, "
            f"ours/naive {res['ours_over_naive_torchrl']:.2f}; mean episode length "
            f"{res['mean_episode_length_ours']:.0f}; same returns {res['same_returns']}; raw env steps in two "
            f"processes / one: {res['two_process_ceiling']['two_over_one']:.2f}",
            flush=True,
        )
    payload = {
        "ratio": out["Hopper-v5"]["ours_over_plain_gymnasium"],
        "ratio_definition": "Hopper-v5, n=10 actors, 1 episode each: PopulationCollector.evaluate (in-process BatchedGymEnv, "
        "the default) env-steps/s / plain per-individual gymnasium loop env-steps/s (medians); target >= 1.5 on 2 cores",
        "ours_over_naive_torchrl_hopper": out["Hopper-v5"]["ours_over_naive_torchrl"],
        "halfcheetah_ours_over_plain_gymnasium": out["HalfCheetah-v5"]["ours_over_plain_gymnasium"],
        "halfcheetah_ours_over_naive_torchrl": out["HalfCheetah-v5"]["ours_over_naive_torchrl"],
        "note": "ours and the plain gymnasium loop run the same actors (same parameters: pop.individual(i).module) "
        "and the plain loop resets each episode with the seed ours used (res.seeds), so the episodes "
        "are the same; same_returns checks ours' fitness == the plain loop's return (atol 1e-3). The "
        "naive TorchRL rollouts use the same actors but their own (seeded GymEnv) episodes. "
        "Rates are steps actually taken / seconds; ours includes assembling the stored transitions.",
        "population_size": N,
        "trials": 1,
        "repeats": args.repeats,
        "seed": args.seed,
        "threads": torch.get_num_threads(),
        "device": str(device),
        "backend": args.backend,
        **out,
    }
    path = write_result("population_eval_quick" if args.quick else "population_eval", payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
