import pytest
import torch
from _helpers import replay_batch
from tensordict import TensorDict

from torchrl_sc import DDPGAgent, make_critic


def _batch(n=64, obs=5, act=2):
    return replay_batch(n, obs, act)


def test_update_moves_networks_and_targets_by_tau():
    agent = DDPGAgent(5, 2, tau=0.01)
    loss = agent.loss
    actor0 = loss.actor_network_params.clone()
    critic0 = loss.value_network_params.clone()
    target_critic0 = loss.target_value_network_params.clone()
    agent.update(_batch())
    critic1 = loss.value_network_params
    assert not (actor0 == loss.actor_network_params).all()
    assert not (critic0 == critic1).all()
    # soft update: target <- (1 - tau) target + tau * online (after the step)
    expected = target_critic0.apply(lambda t, o: 0.99 * t + 0.01 * o, critic1)
    for key in expected.keys(True, True):
        torch.testing.assert_close(loss.target_value_network_params.get(key), expected.get(key))
    assert agent.stepper.num_updates == 1


def test_actor_loss_does_not_train_the_critic():
    agent = DDPGAgent(5, 2, critic_lr=1e-30)
    out = agent.loss(_batch())
    agent.critic_optim.zero_grad()
    out["loss_actor"].backward()
    grads = [p.grad for p in agent.loss.value_network_params.values(True, True)]
    assert all(g is None or g.abs().sum() == 0 for g in grads)


def test_critic_shape_and_scaled_output():
    q = make_critic(4, 2)
    td = q(TensorDict(observation=torch.zeros(3, 4), action=torch.zeros(3, 2), batch_size=[3]))
    assert td["state_action_value"].shape == (3, 1)


@pytest.mark.slow
def test_compiled_ddpg_update_matches_eager():
    torch.manual_seed(0)
    eager = DDPGAgent(5, 2)
    fast = DDPGAgent(5, 2, compile=True)
    fast.loss.load_state_dict(eager.loss.state_dict())
    for _ in range(3):
        batch = _batch(64)
        a = eager.update(batch.clone())
        b = fast.update(batch.clone())
        torch.testing.assert_close(a["loss_value"], b["loss_value"], rtol=1e-4, atol=1e-5)
    for x, y in zip(
        eager.loss.actor_network_params.values(True, True), fast.loss.actor_network_params.values(True, True)
    ):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-6)


def _manual_update(agent, batch, actor_clip):
    """One DDPG update written out: the TorchRL loss, the summed backward, the critic's
    gradient norm clipped at 10 and the actor's at ``actor_clip`` (PDERL's ddpg.py), both
    Adam steps, then the soft target update."""
    losses = agent.loss(batch)
    (losses["loss_actor"] + losses["loss_value"]).backward()
    torch.nn.utils.clip_grad_norm_(list(agent.loss.value_network_params.values(True, True)), 10.0)
    torch.nn.utils.clip_grad_norm_(list(agent.loss.actor_network_params.values(True, True)), actor_clip)
    agent.critic_optim.step()
    agent.actor_optim.step()
    agent.actor_optim.zero_grad(set_to_none=True)
    agent.critic_optim.zero_grad(set_to_none=True)
    agent.target_updater.step()


@pytest.mark.parametrize("backend", ["core", None])
def test_actor_gradient_clipping_is_pderls(backend):
    # a clip far below the actor's gradient norm, so that clipping changes Adam's steps
    torch.manual_seed(0)
    clipped = DDPGAgent(5, 2, actor_grad_clip=1e-4, backend=backend)
    by_hand = DDPGAgent(5, 2, backend="core")
    unclipped = DDPGAgent(5, 2, backend=backend)
    by_hand.load_state_dict(clipped.state_dict())
    unclipped.load_state_dict(clipped.state_dict())
    for i in range(20):
        batch = replay_batch(64, 5, 2, seed=i)
        clipped.update(batch.clone())
        unclipped.update(batch.clone())
        _manual_update(by_hand, batch.clone(), 1e-4)
    got, want = clipped.loss.actor_network_params, by_hand.loss.actor_network_params
    free = unclipped.loss.actor_network_params
    for key in want.keys(True, True):
        torch.testing.assert_close(got.get(key), want.get(key), rtol=1e-4, atol=1e-6)
    assert any(not torch.allclose(free.get(k), want.get(k), rtol=1e-4, atol=1e-6) for k in want.keys(True, True)), (
        "the clip changed nothing: the test would pass without it"
    )


def test_pderl_family_clips_the_actor_and_erl_does_not():
    from torchrl_sc.configs.overrides import parse_overrides
    from torchrl_sc.trainers.build import make_trainer

    clips = {}
    for algo in ("pderl", "spderl-i", "erl", "serl-g"):
        cfg = parse_overrides([f"algo={algo}", "env=Hopper-v5", "frames=100", "pop_size=3", "progress_bar=false"])
        stepper = make_trainer(cfg.validate().resolved(), run_dir=None).agent.stepper
        clips[algo] = (stepper.actor_grad_clip, stepper.critic_grad_clip)
    assert clips == {"pderl": (10.0, 10.0), "spderl-i": (10.0, 10.0), "erl": (None, 10.0), "serl-g": (None, 10.0)}
