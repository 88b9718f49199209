"""Which slot GC's elite protection overwrites, ours against the authors' rule.

After a surrogate-ranked SSNE step, elite protection writes the recorded elite (the champion
of the latest real evaluation) over one slot of the stepped population (Wang et al., 2022,
Section 4.2.3). The two rules:

* ours (``GenerationControl.protect_elite`` -> ``replacement_slot``): the worst slot by the
  step's input fitness that does not hold a new elite copy;
* the authors' (``SERL-G.py``, ``exchange_para(self.best_actor, self.pop[worst_index])``):
  the slot of the worst input fitness, whatever the step put there.

Each trial ranks a population of ``n = 10`` by a random permutation (the surrogate's
ranking; the GA reads only ranks), runs the library's own ``ERLGeneticAlgorithm.step`` on
it (the step SERL-G runs), and records the post-step role of the slot each rule overwrites:
``elite_copy`` (a fresh copy of a new elite), ``survivor`` (a tournament winner kept in its
slot), ``child`` (a slot refilled by crossover from the unselected), ``old_elite`` (an
elite's own slot that no tournament selected: it keeps the elite, maybe mutated). What a
rule overwrites is what the protection costs: an elite copy costs nothing that is not kept
elsewhere, a survivor or a child is one selected or new individual lost.

Ratio first: the share of protections that overwrite a survivor, ours at elite fraction 0.3
over the authors'. Writes ``benchmarks/results/elite_protection_slots.json``.

Usage::

    python benchmarks/elite_protection_slots.py            # ~1 min on a quiet 2-core machine (1,000 trials per elite fraction)
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch
from _common import write_result

from torchrl_sc import Population, make_actor
from torchrl_sc.evolution.ga import ERLGeneticAlgorithm, replacement_slot

ROLES = ("elite_copy", "survivor", "child", "old_elite")


def role(slot: int, res) -> str:
    """The post-step role of ``slot`` in the GA step ``res`` (a ``GAResult``)."""
    if slot in res.elites:
        return "elite_copy"
    if slot in res.refilled:
        return "child"
    if slot in res.selected:
        return "survivor"
    return "old_elite"


def measure(elite_fraction: float, trials: int, n: int, seed: int) -> dict:
    """Role counts of the slot each rule overwrites over ``trials`` random rankings."""
    gen = torch.Generator().manual_seed(seed)
    ga = ERLGeneticAlgorithm(elite_fraction, generator=torch.Generator().manual_seed(seed + 1))
    pop = Population.from_factory(lambda: make_actor(3, 1), n)
    ours, authors = Counter(), Counter()
    for _ in range(trials):
        fitness = torch.randperm(n, generator=gen).to(torch.float64)
        res = ga.step(pop, fitness)
        ours[role(replacement_slot(fitness, res, []), res)] += 1
        authors[role(int(torch.argmin(fitness)), res)] += 1
    share = lambda c: {r: c[r] / trials for r in ROLES}
    return {"elite_fraction": elite_fraction, "trials": trials, "ours": share(ours), "authors": share(authors)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rows = [measure(e, args.trials, 10, args.seed) for e in (0.3, 0.2, 0.1)]
    for r in rows:
        print(
            f"elite fraction {r['elite_fraction']}: ours "
            + ", ".join(f"{k} {v:.3f}" for k, v in r["ours"].items())
            + " | authors "
            + ", ".join(f"{k} {v:.3f}" for k, v in r["authors"].items())
        )
    first = rows[0]
    ratio = first["ours"]["survivor"] / max(first["authors"]["survivor"], 1e-12)
    path = write_result(
        "elite_protection_slots",
        {
            "ratio": ratio,
            "ratio_is": "share of protections overwriting a tournament survivor, ours / authors, elite fraction 0.3",
            "population": 10,
            "fitness": "a uniformly random ranking per trial (the GA reads ranks only)",
            "rows": rows,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
