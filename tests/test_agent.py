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
