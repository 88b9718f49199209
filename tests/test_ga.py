import math
import re

import pytest
import torch

from torchrl_sc import ERLGeneticAlgorithm, Population, make_actor
from torchrl_sc.evolution.ga import num_elites
from torchrl_sc.evolution.operators import crossover_rows, ssne_mutate


def _pop(n=10, obs=6, act=2):
    return Population.from_factory(lambda: make_actor(obs, act), n)


@pytest.mark.parametrize("elite_fraction", [0.1, 0.2, 0.3])
def test_elites_survive_unchanged_and_size_is_kept(elite_fraction):
    gen = torch.Generator().manual_seed(1)
    pop = _pop()
    ga = ERLGeneticAlgorithm(elite_fraction, mutation_prob=1.0, generator=gen)
    for _ in range(20):
        fitness = torch.randn(10, generator=gen)
        before = pop.flat()
        res = ga.step(pop, fitness)
        after = pop.flat()
        assert len(pop) == 10 and after.shape == before.shape
        k = num_elites(10, elite_fraction)
        assert res.elite_sources == torch.argsort(fitness, descending=True)[:k].tolist()
        assert len(res.elites) == k and len(set(res.elites)) == k
        for src, slot in zip(res.elite_sources, res.elites):
            assert torch.equal(after[slot], before[src]), "an elite was changed or lost"
        assert not set(res.mutated) & set(res.elites), "an elite was mutated"
        # the roles partition the population
        assert set(res.elite_sources) | set(res.selected) | set(res.discarded) == set(range(10))
        assert not set(res.discarded) & (set(res.selected) | set(res.elite_sources))


def test_something_changes_outside_the_elites():
    gen = torch.Generator().manual_seed(2)
    pop = _pop()
    ga = ERLGeneticAlgorithm(0.1, mutation_prob=1.0, generator=gen)
    before = pop.flat()
    res = ga.step(pop, torch.arange(10.0))
    changed = [i for i in range(10) if not torch.equal(pop.flat()[i], before[i])]
    # the GA does work outside the elite slots: refilled and mutated individuals differ
    assert set(changed) - set(res.elites)
    assert set(res.discarded) - set(res.elites) <= set(changed) | set(res.elites)


def test_mutation_respects_the_erl_bounds():
    torch.manual_seed(0)
    n = 400
    pop = _pop(n=n, obs=11, act=3)
    before = pop.params.clone()
    gen = torch.Generator().manual_seed(3)
    ssne_mutate(pop.params, torch.ones(n, dtype=torch.bool), generator=gen)
    tensors_mutated = 0
    tensors_total = 0
    fractions = []
    for key in before.keys(True, True):
        w0, w1 = before.get(key), pop.params.get(key)
        if w0.ndim != 3:  # biases and LayerNorm are never mutated
            assert torch.equal(w0, w1), key
            continue
        numel = w0[0].numel()
        limit = math.ceil(0.1 * numel) - 1  # U{0, .., ceil(0.1 N) - 1} draws
        changed = (w0 != w1).reshape(n, -1).sum(1)
        assert int(changed.max()) <= limit, (key, int(changed.max()), limit)
        tensors_total += n
        tensors_mutated += int((changed > 0).sum())
        fractions.append((changed.float() / numel).mean())
        assert w1.abs().max() <= 1e6
    # P(tensor mutated) = P(V < 2U) = 3/4 (minus the rare zero-draw case); binomial bound
    share = tensors_mutated / tensors_total
    assert 0.65 < share < 0.80, share
    # on average at most ~ half the 10% budget is used (uniform count, draws with replacement)
    assert float(torch.stack(fractions).mean()) < 0.055


def test_mutation_mask_is_honoured():
    pop = _pop(n=6)
    before = pop.flat()
    mask = torch.tensor([True, False, True, False, False, False])
    ssne_mutate(pop.params, mask, generator=torch.Generator().manual_seed(0))
    after = pop.flat()
    for i in range(6):
        if not mask[i]:
            assert torch.equal(after[i], before[i])


def _sequential_crossover_reference(a, b, seed):
    """ERL's event-by-event loop with the same draws as crossover_rows."""
    gen = torch.Generator().manual_seed(seed)
    a, b = a.clone(), b.clone()
    P = a.batch_size[0]
    for key in a.keys(True, True):
        wa, wb = a.get(key), b.get(key)
        rows = wa.shape[1]
        max_events = 2 * rows if wa.ndim >= 3 else rows
        counts = torch.randint(max_events, (P,), generator=gen)
        event_rows = torch.randint(rows, (P, max_events), generator=gen)
        a_receives = torch.rand((P, max_events), generator=gen) < 0.5
        for p in range(P):
            for e in range(int(counts[p])):
                r = int(event_rows[p, e])
                if a_receives[p, e]:
                    wa[p, r] = wb[p, r]
                else:
                    wb[p, r] = wa[p, r]
    return a, b


def test_batched_crossover_equals_the_sequential_loop():
    pop_a, pop_b = _pop(n=4), _pop(n=4)
    ref_a, ref_b = _sequential_crossover_reference(pop_a.params, pop_b.params, seed=5)
    a, b = pop_a.params.clone(), pop_b.params.clone()
    crossover_rows(a, b, generator=torch.Generator().manual_seed(5))
    assert (a == ref_a).all() and (b == ref_b).all()
    # and something was exchanged
    assert not (a == pop_a.params).all()


def test_selection_prefers_fitter_individuals():
    gen = torch.Generator().manual_seed(0)
    ga = ERLGeneticAlgorithm(0.1, generator=gen)
    counts = torch.zeros(10)
    for _ in range(300):
        _, selected, _ = ga.select(torch.arange(10.0))
        counts[list(set(selected))] += 1
    assert counts[9] > counts[5] > counts[0]


def test_bad_arguments():
    with pytest.raises(ValueError, match=re.escape("elite_fraction: must be a number in (0, 1), got 1.0")):
        ERLGeneticAlgorithm(1.0)
    ga = ERLGeneticAlgorithm(0.25)
    # the population size is the stepped population's, checked by the pop_size rule
    with pytest.raises(ValueError, match="pop_size: must be an integer >= 2, got 1"):
        ga.step(_pop(n=1), torch.zeros(1))
    with pytest.raises(ValueError, match="fitness"):
        ga.step(_pop(n=4), torch.tensor([1.0, float("nan"), 0.0, 2.0]))
    with pytest.raises(ValueError, match="one per individual"):
        ga.step(_pop(n=5), torch.zeros(4))
