"""Which parents PDERL's distillation children get, ours (``pderl.pairing=actor``) against
PDERL's code (``pderl.pairing=reference``).

PDERL fills each unselected slot with the distillation child of a pair of (new elites +
selected), the pairs ranked by their fitness sum. After the elites are copied, a new elite's
slot holds the elite, and the elite itself usually stays where it was (a tournament of 3
over 10, drawn 8 times, selects the best individual at least once with probability
1 - (1 - 0.271)^8 = 0.92). The two rules rank that slot by:

* ``actor`` (this library's default, ``docs/pderl.md`` difference 1): the elite's own
  fitness, so the best elite's copy and the elite itself are the top pair: a child of one
  actor, a near-copy of the elite (only the distillation loss's ``mean(pi^2)`` term moves
  it) before mutation;
* ``reference`` (PDERL's ``SSNE.epoch``, ``sort_groups_by_fitness(new_elitists + offsprings,
  fitness_evals)``): the fitness of the individual the copy overwrote (an unselected one,
  low), so the copies' pairs rank last.

Each trial draws a fitness (standard normal, ``n = 10``), runs the library's own
``PDERLGeneticAlgorithm`` selection, elite copies and ``distillation_pairs`` (no network is
trained: the pairs do not depend on it) and records, per child: whether its two parents are
one actor, and which way (an elite's copy and the elite, or one slot twice: the selected
list's duplicated entry), whether both are elites; per generation: the distinct pairs of
different actors among its children.

Ratio first: distinct pairs of different actors per generation, ``actor`` over
``reference``. Writes ``benchmarks/results/pderl_pairing.json``.

Usage::

    python benchmarks/pderl_pairing.py            # ~30 s on a 2-core machine (4,000 trials)
"""

from __future__ import annotations

import argparse

import torch
from _common import write_result

from torchrl_sc.agents.ddpg import make_critic
from torchrl_sc.evolution.pderl import PDERLGeneticAlgorithm

RULES = ("actor", "reference")


def measure(pairing: str, trials: int, n: int, elite_fraction: float, seed: int) -> dict:
    """Parent statistics of ``trials`` PDERL selections under ``pairing``; the same draws
    (selections and fitness) for every rule."""
    gen = torch.Generator().manual_seed(seed)
    ga = PDERLGeneticAlgorithm(
        elite_fraction, make_critic(3, 1), pairing=pairing, generator=torch.Generator().manual_seed(seed + 1)
    )  # type: ignore[arg-type]
    children = one_slot = copy_and_elite = elite_pairs = distinct = generations = 0
    for _ in range(trials):
        fitness = torch.randn(n, generator=gen, dtype=torch.float64)
        elites, selected, unselected = ga.select(fitness)
        offspring, pool = list(selected), list(unselected)
        slots = ga.elite_slots(elites, pool, offspring)
        if not pool:
            continue
        actor = list(range(n))  # which actor each slot holds after the elite copies
        for slot, elite in zip(slots, elites):
            actor[slot] = elite
        pairs = ga.distillation_pairs(fitness, elites, slots, offspring)
        slot_pairs = [pairs[i % len(pairs)] for i in range(len(pool))]
        chosen = [tuple(sorted((actor[a], actor[b]))) for a, b in slot_pairs]
        generations += 1
        children += len(chosen)
        one_slot += sum(a == b for a, b in slot_pairs)
        copy_and_elite += sum(a != b and actor[a] == actor[b] for a, b in slot_pairs)
        elite_pairs += sum(a != b and {a, b} <= set(elites) for a, b in chosen)
        distinct += len({c for c in chosen if c[0] != c[1]})
    return {
        "generations_with_children": generations,
        "children_per_generation": children / generations,
        "share_children_of_one_actor": (one_slot + copy_and_elite) / children,
        "share_children_of_an_elites_copy_and_the_elite": copy_and_elite / children,
        "share_children_of_one_slot_twice": one_slot / children,
        "share_children_of_two_elites": elite_pairs / children,
        "distinct_pairs_of_different_actors_per_generation": distinct / generations,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=4000)
    parser.add_argument("--pop-size", type=int, default=10)
    parser.add_argument("--elite-fraction", type=float, default=0.2, help="Table 3, PDERL on Hopper / Walker2d")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rows = {rule: measure(rule, args.trials, args.pop_size, args.elite_fraction, args.seed) for rule in RULES}
    key = "distinct_pairs_of_different_actors_per_generation"
    for rule, r in rows.items():
        print(
            f"{rule:9s}: {r['children_per_generation']:.2f} children/generation, "
            f"{r['share_children_of_one_actor']:.1%} of one actor ({r['share_children_of_an_elites_copy_and_the_elite']:.1%} "
            f"an elite's copy and the elite, {r['share_children_of_one_slot_twice']:.1%} one slot twice), "
            f"{r['share_children_of_two_elites']:.1%} of two elites, "
            f"{r[key]:.2f} distinct pairs of different actors per generation"
        )
    path = write_result(
        "pderl_pairing",
        {
            "ratio": rows["actor"][key] / rows["reference"][key],
            "ratio_is": f"{key}: pairing=actor over pairing=reference",
            "rules": rows,
            "trials": args.trials,
            "pop_size": args.pop_size,
            "elite_fraction": args.elite_fraction,
            "seed": args.seed,
            "fitness": "standard normal per trial, the same draws for both rules",
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
