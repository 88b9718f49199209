import copy
import logging

import pytest
import torch
from tensordict import TensorDict

from torchrl_sc import Population, backends, make_actor
from torchrl_sc.population import make_actor_net


@pytest.mark.parametrize("layer_norm", [True, False])
def test_batched_forward_matches_each_module(layer_norm):
    modules = [make_actor(7, 2, layer_norm=layer_norm) for _ in range(5)]
    pop = Population.from_modules(*modules)
    shared = torch.randn(9, 7)
    out = pop(shared)
    assert out.shape == (5, 9, 2)
    each = torch.randn(5, 4, 7)
    out_each = pop(each)
    for i, m in enumerate(modules):
        ref = m(TensorDict(observation=shared, batch_size=[9]))["action"]
        torch.testing.assert_close(out[i], ref, rtol=1e-6, atol=1e-6)
        ref_each = m(TensorDict(observation=each[i], batch_size=[4]))["action"]
        torch.testing.assert_close(out_each[i], ref_each, rtol=1e-6, atol=1e-6)
    # per_individual=False forces shared semantics even when the leading dim equals n
    five = torch.randn(5, 7)
    assert pop(five, per_individual=False).shape == (5, 5, 2)
    assert pop(five).shape == (5, 2)


def test_index_forward_and_selection():
    pop = Population.from_factory(lambda: make_actor(3, 1), 6)
    obs = torch.randn(2, 3)
    torch.testing.assert_close(
        pop(obs, index=[4, 1], per_individual=True), torch.stack([pop(obs[0])[4], pop(obs[1])[1]])
    )
    sub = pop[[4, 1]]
    assert len(sub) == 2
    torch.testing.assert_close(sub.flat(), pop.flat()[[4, 1]])
    sub.params.apply_(lambda t: t.zero_())  # a selection is a copy
    assert pop.flat().abs().sum() > 0


def test_flat_roundtrip_and_replace():
    pop = Population.from_factory(lambda: make_actor(4, 2), 3)
    flat = pop.flat()
    assert flat.shape == (3, pop.num_params)
    new = flat + torch.randn_like(flat)
    pop.set_flat(new)
    torch.testing.assert_close(pop.flat(), new)
    pop.set_flat(flat[:1] * 0, index=[2])
    assert pop.flat()[2].abs().sum() == 0
    with pytest.raises(ValueError, match="flat must have shape"):
        pop.set_flat(flat[:, :-1])
    actor = make_actor(4, 2)
    pop.replace(1, actor)
    ref = torch.cat(
        [
            p.flatten()
            for _, p in sorted(TensorDict.from_module(actor.module).items(True, True), key=lambda kv: str(kv[0]))
        ]
    )
    torch.testing.assert_close(pop.flat()[1], ref)


def test_individual_export_is_an_independent_torchrl_actor():
    pop = Population.from_factory(lambda: make_actor(5, 2), 4)
    actor = pop.individual(3)
    obs = torch.randn(6, 5)
    torch.testing.assert_close(actor(TensorDict(observation=obs, batch_size=[6]))["action"], pop(obs)[3])
    assert all(isinstance(p, torch.nn.Parameter) for p in actor.parameters())
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(1.0)
    assert not torch.allclose(actor(TensorDict(observation=obs, batch_size=[6]))["action"], pop(obs)[3])
    with pytest.raises(IndexError):
        pop.individual(4)


def test_state_dict_roundtrip_and_bad_params():
    pop = Population.from_factory(lambda: make_actor(3, 1), 3)
    before = pop.flat()
    sd = copy.deepcopy(pop.state_dict())
    pop.set_flat(torch.zeros(3, pop.num_params))
    pop.load_state_dict(sd)
    torch.testing.assert_close(pop.flat(), before)
    with pytest.raises(ValueError, match="do not match"):
        Population(make_actor_net(3, 2), pop.params)
    with pytest.raises(ValueError, match="n must be"):
        Population.from_factory(lambda: make_actor(3, 1), 0)


def test_any_architecture_runs_through_vmap(caplog):
    class SineActor(torch.nn.Module):  # a name no other test uses: the notice is once per process
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3, 2)

        def forward(self, x):
            return self.lin(x).sin()

    pop = Population.from_factory(SineActor, 4)
    with caplog.at_level(logging.INFO, logger="torchrl_sc.fast"):
        assert pop(torch.randn(3)).shape == (4, 2)
        assert pop(torch.randn(3)).shape == (4, 2)
    # the fast backend, when on, says once (an INFO line) that it does not cover this actor
    said = [r for r in caplog.records if "(SineActor) is not an nn.Sequential" in r.getMessage()]
    assert len(said) == (0 if backends.registered("population") is None else 1)
    x = torch.randn(2, 3)
    assert torch.equal(pop.batched_policy([1, 1])(x), pop(x, [1, 1], per_individual=True))
    ref = torch.stack([pop.individual(i)(x[0]) for i in range(4)])
    torch.testing.assert_close(pop(x[0]), ref)


def test_batched_policy_equals_forward_and_gathers_once():
    pop = Population.from_factory(lambda: make_actor(11, 3), 4)
    obs = torch.randn(5, 7, 11)
    index = torch.tensor([3, 0, 3, 1, 2])
    policy = pop.batched_policy(index)
    assert torch.equal(policy(obs), pop(obs, index, per_individual=True))
    assert torch.equal(pop.batched_policy()(obs[:4, 0]), pop(obs[:4, 0], per_individual=True))
    # the parameters were gathered (copied) at construction: later updates are not seen
    before = policy(obs)
    pop.set_flat(torch.zeros_like(pop.flat()))
    assert torch.equal(policy(obs), before)
    assert not torch.equal(pop.batched_policy(index)(obs), before)
