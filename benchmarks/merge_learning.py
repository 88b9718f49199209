"""Merge per-run learning JSONs (``learning.py --name run_ALGO_sSEED``, possibly from
different commits) into one family file, each run tagged with the commit it ran at.

    python benchmarks/merge_learning.py --family pderl --inputs a.json b.json ... \
        --algos pderl spderl-g spderl-i --name pderl_learning

Every input is a ``learning.py`` result; its runs are taken as they are (nothing is
recomputed except the per-algorithm means), a run of the same (algo, seed) seen twice is
an error. Writes ``benchmarks/results/NAME.json`` (ratio first: mean final test return of
the first algo / random-policy return, as ``learning.py``) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from _common import write_result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--inputs", nargs="+", required=True)
    parser.add_argument("--algos", nargs="+", required=True)
    parser.add_argument("--name", required=True)
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    runs: dict[str, dict[int, dict]] = {a: {} for a in args.algos}
    rand = None
    env = frames = None
    for path in args.inputs:
        with open(path) as fh:
            data = json.load(fh)
        rand = rand or data["random_policy_return"]
        env, frames = data["env"], data["frames"]
        for algo, entry in data["algos"].items():
            if algo not in runs:
                continue
            for run in entry["runs"]:
                if run["seed"] in runs[algo]:
                    raise ValueError(f"inputs: {algo} seed {run['seed']} appears twice ({path})")
                runs[algo][run["seed"]] = {**run, "commit": data["commit"], "source": path.split("/")[-1]}
    per_algo = {}
    print(
        "| algo | seed | final champion test return | max test (biased upwards) | final CEM-mean | real frames on population eval | surrogate share | generations | wall time | commit |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for algo in args.algos:
        done = [runs[algo][s] for s in sorted(runs[algo])]
        if not done:
            continue
        final = [r["final_test_return"] for r in done]
        for r in done:
            mu = r.get("final_mu_return")
            print(
                f"| {algo} | {r['seed']} | {r['final_test_return']:.1f} | {r.get('max_test_return', r.get('best_test_return')):.1f} | "
                f"{'—' if mu is None else f'{mu:.1f}'} | {r['pop_frames']:,} | {r['surrogate_share']:.2f} | "
                f"{r['generations']} | {r['wall_time_s'] / 60:.1f} min | {r['commit'][:7]} |"
            )
        per_algo[algo] = {
            "final_test_return": {"mean": statistics.fmean(final), "std": statistics.pstdev(final), "per_seed": final},
            "pop_frames_mean": statistics.fmean(r["pop_frames"] for r in done),
            "wall_time_s_mean": statistics.fmean(r["wall_time_s"] for r in done),
            "seeds_done": [r["seed"] for r in done],
            "runs": done,
        }
    for algo, entry in per_algo.items():
        f = entry["final_test_return"]
        print(
            f"{algo}: final champion test return {f['mean']:.1f} +- {f['std']:.1f} over seeds {entry['seeds_done']}, "
            f"population frames {entry['pop_frames_mean']:,.0f}, wall {entry['wall_time_s_mean'] / 60:.1f} min"
        )
    first = next(iter(per_algo.values()))["final_test_return"]["mean"]
    payload = {
        "ratio": first / rand["mean"],
        "ratio_definition": f"mean final {next(iter(per_algo))} champion test return / mean random-policy return",
        "env": env,
        "frames": frames,
        "complete": all(len(runs[a]) >= 3 for a in args.algos),
        "random_policy_return": rand,
        "note": args.note,
        "algos": per_algo,
    }
    print(f"wrote {write_result(args.name, payload)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
