"""FLOPs of the networks in Appendix C's convention (Table 6, Eqs. 7-9).

Appendix C counts a fully connected network's forward pass as the multiply-adds of its
linear layers, two FLOPs each, and takes the FLOPs consumed by activation functions (and
here also biases and LayerNorms) as negligible; a backward pass is twice its forward pass.
With these rules the paper's Table 6 values are those of the authors' networks on
Walker2d (17 observations, 6 actions):

* actor ``17 -> 64 -> 64 -> 6``: ``A_f = 2 * (17 * 64 + 64 * 64 + 64 * 6) = 11,136``;
* critic, the authors' two streams (:class:`~torchrl_sc.agents.ddpg.TwoStreamCritic`):
  ``C_f = 2 * (17 * 200 + 6 * 200 + 400 * 300 + 300 * 1) = 249,800`` (the text's
  ``concat(s, a) -> 400 -> 300 -> 1`` MLP would give 259,000);
* ``A_b = 2 A_f = 22,272``, ``C_b = 2 C_f = 499,600``.
"""

from __future__ import annotations

from torch import nn

__all__ = ["backward_flops", "forward_flops"]


def forward_flops(network: nn.Module) -> int:
    """Forward FLOPs of one sample through ``network`` (Appendix C): ``2 * in * out`` per
    ``nn.Linear`` it contains; biases, activations and LayerNorms are not counted.

    Every ``nn.Linear`` submodule is counted once, so a network must run each of its linear
    layers once per forward pass (true of the actors and both critics here; TorchRL
    wrappers such as ``TensorDictModule`` / ``ValueOperator`` are looked through).

    Args:
        network: the module (an actor, a critic, or any module holding ``nn.Linear`` s).

    Returns:
        FLOPs per sample.

    Examples:
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from torchrl_sc.population import make_actor
        >>> forward_flops(make_actor(17, 6))  # Table 6, A_f (Walker2d: 17 observations, 6 actions)
        11136
        >>> forward_flops(make_critic(17, 6))  # Table 6, C_f: the authors' critic
        249800
        >>> forward_flops(make_critic(17, 6, arch="text")), forward_flops(make_critic(11, 3))  # text critic; Hopper
        (259000, 246200)
    """
    if not isinstance(network, nn.Module):
        raise TypeError(f"network must be an nn.Module, got {type(network).__name__}")
    return sum(2 * m.in_features * m.out_features for m in network.modules() if isinstance(m, nn.Linear))


def backward_flops(network: nn.Module) -> int:
    """Backward FLOPs of one sample through ``network``: twice :func:`forward_flops` (Appendix
    C, after its reference [49]: the gradients w.r.t. the inputs and w.r.t. the weights).

    Args:
        network: as for :func:`forward_flops`.

    Returns:
        FLOPs per sample.

    Examples:
        >>> from torchrl_sc.agents.ddpg import make_critic
        >>> from torchrl_sc.population import make_actor
        >>> backward_flops(make_actor(17, 6)), backward_flops(make_critic(17, 6))  # Table 6, A_b and C_b
        (22272, 499600)
    """
    return 2 * forward_flops(network)
