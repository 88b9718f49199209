"""How well IC's surrogate preselects, at one checkpoint of a run (Alg. 3).

At the checkpoint, the script builds the pool the next generation's preselection would rank:
the GA population plus ``int(alpha * n)`` perturbations of the RL actor. For an IC run
(SERL-I, SPDERL-I, SCEM-RL-I) that is the run's own control, with its own generator, so these
are the candidates that generation would have drawn. For another run of the ERL or PDERL
family (ERL, SERL-G, PDERL, SPDERL-G) it is the IC that run would have had: the run's ``sc``
options, its RL critic and replay buffer (SERL-G: its control's surrogate). It scores the pool
with the surrogate (Eq. 5 over the k latest replay states, as IC does) and evaluates every
member for real (``trials`` episodes each, test episodes: nothing is stored). Then:

- ``ratio``: the mean real return of the ``n - 1`` members the surrogate keeps (``n`` without
  elite protection) over that of as many an oracle (real fitness) would keep. 1.0:
  preselection lost nothing.
- the same mean for as many members drawn at random (its expectation: the pool's mean), the
  baseline a useless surrogate would match;
- Spearman's rho (Eq. 6) over the whole, unfiltered pool (Fig. 3's quantity), over the kept
  members (what the run's ``sc/spearman`` logs for IC: a range the surrogate already
  filtered) and within the GA population and the candidates;
- per member: surrogate fitness, real return, whether it is a candidate, whether kept, and
  ``copy_of``: the first member with bit-identical parameters (itself when none is earlier).
  The GA's elite copies and the clones its draw left unmutated are such copies; their real
  returns differ only by the test episodes' noise.

The run is not continued and its folder is not written to (the trainer is built without a
run folder). Result: ``benchmarks/results/paper/<sweep>/ic_pool_probe/<run>__<frames>.json``
(``--out`` to name another path below ``benchmarks/results``).

Usage (from a folder outside the repository: mujoco writes ``MUJOCO_LOG.TXT`` there)::

    python benchmarks/ic_pool_probe.py runs/hopper-1m/Hopper-v5__serl-i__0
    python benchmarks/ic_pool_probe.py --figure benchmarks/results/paper/hopper-1m/ic_pool_probe

A checkpoint written by an older commit is loaded with this checkout's code: the JSON
records both (``checkpoint_commit`` from the run's ``sessions.json``, ``commit``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, write_result


def _round(values, digits: int) -> list[float]:
    return [round(float(v), digits) for v in values]


def copy_of(flat: torch.Tensor) -> list[int]:
    """For each row of ``flat`` (``[members, num_params]``), the index of the first row equal
    to it bit for bit.

    Examples:
        >>> import torch
        >>> copy_of(torch.tensor([[1.0, 2.0], [3.0, 4.0], [1.0, 2.0], [3.0, 4.5]]))
        [0, 1, 0, 3]
    """
    first: dict[bytes, int] = {}
    return [first.setdefault(row.numpy().tobytes(), i) for i, row in enumerate(flat.detach().cpu())]


def probe(run_dir: Path, trials: int | None, seed: int) -> dict:
    import torch

    from torchrl_sc.checkpoint import latest_checkpoint
    from torchrl_sc.configs.train import TrainConfig
    from torchrl_sc.control.base import agent_critic_fitness
    from torchrl_sc.control.individual import IndividualControl
    from torchrl_sc.fitness.rank import spearman
    from torchrl_sc.trainers.build import make_control, make_trainer

    cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text())).validate().resolved()
    own = cfg.algo.endswith("-i")
    if (not own and cfg.family not in ("erl", "pderl")) or cfg.algo in ("ga", "ddpg"):
        raise SystemExit(
            f"error: run_dir: {run_dir} is a {cfg.algo} run; the probe needs an IC run or a run of the ERL or "
            "PDERL family with a population and an RL actor"
        )
    torch.set_num_threads(cfg.threads)
    checkpoint = latest_checkpoint(run_dir)
    trainer = make_trainer(cfg, run_dir=None)
    trainer.load_from_file(checkpoint)
    ranking = trainer.ranking
    if own:
        control = trainer.control
    else:  # the IC this run's config would have built, on its critic and replay buffer (SERL-G: its surrogate)
        control = make_control(cfg, "individual")
        control.critic_fitness = getattr(trainer.control, "critic_fitness", None) or agent_critic_fitness(
            trainer.agent, trainer.replay_buffer, control.k
        )
        control.set_actor(ranking.population)
        control.rl_actor = trainer.agent.actor
    assert isinstance(control, IndividualControl), type(control)
    champion = ranking.record.champion
    if champion is None:
        raise SystemExit(f"error: run_dir: {run_dir}'s checkpoint has no real evaluation yet (no champion to protect)")
    population = ranking.population
    n = len(population)
    # as IndividualControl.forward: perturb the RL actor, or the champion ("best")
    candidates = control.make_candidates(population, control.rl_actor if control.candidates == "rl" else champion)
    pool = population.cat(candidates)
    trials = trials or cfg.trials
    t0 = time.perf_counter()
    q = control.surrogate(pool)
    real = ranking.collector.evaluate(pool, trials, store=False).fitness.to(q.device)
    rl_real = float(ranking.collector.rollout(trainer.agent.actor, trials, store=False).fitness[0])
    seconds = time.perf_counter() - t0
    keep = n - 1 if control.elite_protection else n  # and the recorded elite joins them: Alg. 3, lines 5-7
    kept = torch.zeros(len(pool), dtype=torch.bool)
    kept[torch.argsort(q, descending=True, stable=True)[:keep]] = True
    oracle = torch.argsort(real, descending=True, stable=True)[:keep]
    g = torch.Generator().manual_seed(seed)
    random_means = [float(real[torch.randperm(len(pool), generator=g)[:keep]].mean()) for _ in range(2000)]
    is_candidate = torch.arange(len(pool)) >= n
    sessions = json.loads((run_dir / "sessions.json").read_text()) if (run_dir / "sessions.json").exists() else []
    return {
        "ratio": float(real[kept].mean() / real[oracle].mean()),
        "ratio_definition": "mean real return of the n - 1 pool members the surrogate keeps (n without elite protection) / of as many an oracle keeps",
        "kept_mean_real": float(real[kept].mean()),
        "oracle_mean_real": float(real[oracle].mean()),
        "random_mean_real": float(sum(random_means) / len(random_means)),
        "spearman_pool": spearman(q, real),
        "spearman_kept": spearman(q[kept], real[kept]),
        "spearman_population": spearman(q[:n], real[:n]),
        "spearman_candidates": spearman(q[n:], real[n:]),
        "kept_candidates": int(kept[n:].sum()),
        "rl_actor_real": rl_real,
        "run": run_dir.name,
        "control": "the run's own" if own else "built for the probe (the run has no IC)",
        "checkpoint": checkpoint.name,
        "frames": int(trainer.collected_frames),
        "checkpoint_commit": sessions[-1].get("commit") if sessions else None,
        "n": n,
        "candidates": len(candidates),
        "trials": trials,
        "k": cfg.sc.k,
        "sigma": cfg.sc.sigma,
        "candidates_from": control.candidates,
        "elite_protection": bool(control.elite_protection),
        "members": {
            "surrogate": _round(q, 4),
            "real": _round(real, 2),
            "candidate": is_candidate.tolist(),
            "kept": kept.tolist(),
            "copy_of": copy_of(pool.flat()),
        },
        "seconds": round(seconds, 1),
    }


def figure(folder: Path) -> Path:
    """``folder/ic_pool_probe.png``: one panel per probe JSON in ``folder``, surrogate fitness
    (x) against real return (y) of the pool, the population and the candidates apart, the
    kept members ringed."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    results = sorted((json.loads(p.read_text()) for p in folder.glob("*.json")), key=lambda r: (r["run"], r["frames"]))
    if not results:
        raise SystemExit(f"error: --figure: no probe JSON in {folder}")
    cols = min(len(results), 3)
    rows = -(-len(results) // cols)
    fig = Figure(figsize=(5.2 * cols, 4.2 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, r in zip(axes, results):
        m = r["members"]
        for candidate, colour, label in ((False, "tab:blue", "population"), (True, "tab:orange", "RL actor + noise")):
            pts = [(q, v) for q, v, c in zip(m["surrogate"], m["real"], m["candidate"]) if c == candidate]
            ax.scatter(*zip(*pts), color=colour, s=28, label=label, zorder=2)
        kept = [(q, v) for q, v, k in zip(m["surrogate"], m["real"], m["kept"]) if k]
        ax.scatter(
            *zip(*kept), facecolors="none", edgecolors="k", s=90, lw=1.2, label="kept by the surrogate", zorder=3
        )
        ax.set_title(
            f"{r['run']} at {r['frames'] / 1e6:.2f} M\nkept/oracle {r['ratio']:.2f}, rho(pool) {r['spearman_pool']:+.2f}",
            fontsize=9,
        )
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.set_xlabel("surrogate fitness (Eq. 5)")
        ax.set_ylabel("real return (test episodes)")
        ax.grid(alpha=0.3)
    for ax in axes[len(results) :]:
        ax.set_visible(False)
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle(
        "IC's preselection pool at a checkpoint: the n - 1 the surrogate keeps (ringed; the recorded elite joins them) "
        "vs their real return",
        fontsize=11,
    )
    path = folder / "ic_pool_probe.png"
    fig.savefig(path, dpi=110)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "run_dir", type=Path, nargs="?", help="a run folder with a checkpoint (IC, or the ERL / PDERL family)"
    )
    parser.add_argument("--figure", type=Path, default=None, help="instead: draw the probe JSONs of this folder")
    parser.add_argument("--trials", type=int, default=None, help="episodes per member (default: the run's trials)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random-preselection baseline")
    parser.add_argument("--out", default=None, help="result name below benchmarks/results (no .json)")
    args = parser.parse_args(argv)
    if args.figure is not None:
        print(figure(args.figure))
        return 0
    if args.run_dir is None:
        parser.error("run_dir: give a run folder (or --figure FOLDER)")
    run_dir = args.run_dir.resolve()
    if not (run_dir / "config.json").is_file():
        parser.error(f"run_dir: {run_dir} holds no config.json")
    if args.trials is not None and args.trials < 1:
        parser.error(f"--trials: must be an integer >= 1, got {args.trials}")
    result = probe(run_dir, args.trials, args.seed)
    name = args.out or f"paper/{run_dir.parent.name}/ic_pool_probe/{run_dir.name}__{result['frames']}"
    (RESULTS / name).parent.mkdir(parents=True, exist_ok=True)
    path = write_result(name, dict(result))
    print(
        f"{path}: kept/oracle {result['ratio']:.3f} (kept {result['kept_mean_real']:.1f}, oracle "
        f"{result['oracle_mean_real']:.1f}, random {result['random_mean_real']:.1f}); rho pool "
        f"{result['spearman_pool']:+.2f}, kept {result['spearman_kept']:+.2f}; {result['kept_candidates']} of "
        f"{result['n'] - 1} kept are candidates; RL actor {result['rl_actor_real']:.1f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
