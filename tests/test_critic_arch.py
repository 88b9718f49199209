"""The authors' two-stream critic (SERL core/ddpg.py): its architecture and its FLOPs in
Appendix C's convention (the fast paths on it: tests/test_critic_arch_fast.py)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from _helpers import randomize_layer_norm
from tensordict import TensorDict
from torch import nn
from torchrl.modules import MLP, ValueOperator

from torchrl_sc.agents.ddpg import DDPGAgent, TwoStreamCritic, make_critic
from torchrl_sc.agents.td3 import TD3Agent
from torchrl_sc.flops import backward_flops, forward_flops
from torchrl_sc.population import make_actor

OBS, ACT = 11, 3


# ---------------------------------------------------------------------------- architecture
def test_authors_critic_has_the_authors_layers_and_scaled_output():
    critic = make_critic(OBS, ACT)
    net = critic.module
    assert isinstance(critic, ValueOperator) and isinstance(net, TwoStreamCritic)
    assert list(critic.in_keys) == ["observation", "action"] and list(critic.out_keys) == ["state_action_value"]
    shapes = {name: tuple(p.shape) for name, p in net.named_parameters()}
    assert shapes == {
        "state_embed.weight": (200, OBS),
        "state_embed.bias": (200,),
        "action_embed.weight": (200, ACT),
        "action_embed.bias": (200,),
        "hidden.weight": (300, 400),
        "hidden.bias": (300,),
        "norm.weight": (300,),
        "norm.bias": (300,),
        "out.weight": (1, 300),
        "out.bias": (1,),
    }
    assert isinstance(net.norm, nn.LayerNorm) and net.norm.normalized_shape == (300,)
    # out layer x 0.1 at init: PyTorch's bound 1/sqrt(300), scaled
    bound = 1 / math.sqrt(300)
    assert net.out.weight.abs().max() <= 0.1 * bound and net.out.bias.abs().max() <= 0.1 * bound
    unscaled = make_critic(OBS, ACT, out_scale=None).module
    assert unscaled.out.weight.abs().max() > 0.1 * bound
    td = critic(TensorDict(observation=torch.zeros(4, OBS), action=torch.zeros(4, ACT), batch_size=[4]))
    assert td["state_action_value"].shape == (4, 1)


def test_two_stream_forward_is_the_hand_computation():
    torch.manual_seed(0)
    net = make_critic(OBS, ACT).module
    randomize_layer_norm(net, 0)
    s, a = torch.randn(7, OBS), torch.randn(7, ACT)
    h = torch.cat(
        [
            F.elu(s @ net.state_embed.weight.T + net.state_embed.bias),
            F.elu(a @ net.action_embed.weight.T + net.action_embed.bias),
        ],
        -1,
    )
    z = h @ net.hidden.weight.T + net.hidden.bias
    z = (z - z.mean(-1, keepdim=True)) / torch.sqrt(z.var(-1, unbiased=False, keepdim=True) + 1e-5)
    z = F.elu(z * net.norm.weight + net.norm.bias)
    expected = z @ net.out.weight.T + net.out.bias
    torch.testing.assert_close(net(s, a), expected, rtol=1e-5, atol=1e-6)


def test_critic_arguments_are_checked_and_td3_keeps_the_text_critic():
    with pytest.raises(ValueError, match=r"arch must be one of \('authors', 'text'\), got 'paper'"):
        make_critic(OBS, ACT, arch="paper")
    with pytest.raises(ValueError, match=r"^critic: must be authors or text, got 'paper'$"):
        DDPGAgent(OBS, ACT, critic="paper")
    with pytest.raises(ValueError, match="hidden must be two widths, the first even"):
        make_critic(OBS, ACT, hidden=(400, 300, 100))
    with pytest.raises(ValueError, match="hidden must be two widths, the first even"):
        make_critic(OBS, ACT, hidden=(401, 300))
    assert make_critic(OBS, ACT, hidden=(64, 32)).module.state_embed.out_features == 32
    assert isinstance(make_critic(OBS, ACT, arch="text").module, MLP)
    assert isinstance(DDPGAgent(OBS, ACT).critic.module, TwoStreamCritic)
    assert isinstance(DDPGAgent(OBS, ACT, critic="text").critic.module, MLP)
    assert isinstance(TD3Agent(OBS, ACT).loss.qvalue_network.module, MLP)  # CEM-RL unchanged


def test_flops_are_table_6s():
    assert forward_flops(make_actor(17, 6)) == 11_136  # A_f, Walker2d
    assert forward_flops(make_critic(17, 6)) == 249_800  # C_f: the authors' critic
    assert forward_flops(make_critic(11, 3)) == 246_200  # Hopper
    assert forward_flops(make_critic(17, 6, arch="text")) == 259_000
    assert (backward_flops(make_actor(17, 6)), backward_flops(make_critic(17, 6))) == (22_272, 499_600)
    with pytest.raises(TypeError, match=r"network must be an nn\.Module"):
        forward_flops("critic")
