"""Exploration noise for the RL actor's episodes, batched over the running episodes.

Both noises act in the actor's action space ``[-1, 1]``: :class:`PopulationCollector` adds
them to the actor's output, clips to ``[-1, 1]`` and then maps onto the env's bounds.
"""

from __future__ import annotations

import torch

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import CEMRL, TABLE2

__all__ = ["GaussianNoise", "OUNoise"]


class OUNoise:
    """Ornstein-Uhlenbeck exploration noise as in ERL's ``ddpg.OUNoise``.

    ``x <- x + theta * (mu - x) + sigma * N(0, 1)``, returned as ``scale * x``, one process
    per running episode (batched). ERL never resets the process; here it is reset at the
    start of every episode (the usual DDPG convention), see the implementation notes.

    Args:
        action_dim: action size.

    Keyword Args:
        theta, sigma, scale, mu: OU parameters (ERL: 0.15, 0.2, 0.3, 0).
        generator: a :class:`torch.Generator`.

    Examples:
        >>> noise = OUNoise(3)
        >>> noise.reset(2)
        >>> noise.sample(torch.ones(2, dtype=torch.bool)).shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        action_dim: int,
        *,
        theta: float = TABLE2.ou_theta,
        sigma: float = TABLE2.ou_sigma,
        scale: float = TABLE2.ou_scale,
        mu: float = 0.0,
        generator: torch.Generator | None = None,
    ) -> None:
        self.action_dim = action_dim
        self.theta, self.sigma, self.scale, self.mu = theta, sigma, scale, mu
        self.generator = generator
        self.state = torch.full((1, action_dim), mu)

    def reset(self, batch: int, mask: torch.Tensor | None = None) -> None:
        """Reset all ``batch`` processes, or only those where ``mask`` is true."""
        if mask is None or self.state.shape[0] != batch:
            self.state = torch.full((batch, self.action_dim), self.mu)
        else:
            self.state[mask] = self.mu

    def sample(self, active: torch.Tensor) -> torch.Tensor:
        """Advance the processes of the ``active`` episodes and return ``scale * x``."""
        z = torch.randn(self.state.shape, generator=self.generator)
        new = self.state + self.theta * (self.mu - self.state) + self.sigma * z
        self.state = torch.where(active[:, None], new, self.state)
        return self.scale * self.state

    def state_dict(self) -> dict:
        """The processes' values and the generator's state (checkpoints)."""
        return {"state": self.state.clone(), "generator": _generator_state(self.generator)}

    def load_state_dict(self, state_dict: dict) -> None:
        self.state = state_dict["state"].clone()
        _set_generator_state(self.generator, state_dict["generator"])


class GaussianNoise:
    """Gaussian exploration noise ``N(0, sigma^2)`` per action entry (TD3, CEM-RL's
    ``GaussianNoise``; TD3 paper: ``sigma = 0.1``). Same interface as :class:`OUNoise`.

    Examples:
        >>> noise = GaussianNoise(3, sigma=0.1)
        >>> noise.reset(2)
        >>> noise.sample(torch.ones(2, dtype=torch.bool)).shape
        torch.Size([2, 3])
    """

    def __init__(
        self, action_dim: int, *, sigma: float = CEMRL.explore_sigma, generator: torch.Generator | None = None
    ) -> None:
        checks.check("td3.explore_sigma", sigma)  # the config's rule of this value
        self.action_dim = action_dim
        self.sigma = sigma
        self.generator = generator
        self.batch = 1

    def reset(self, batch: int, mask: torch.Tensor | None = None) -> None:
        """Gaussian noise has no state: only the batch size is recorded."""
        self.batch = batch

    def sample(self, active: torch.Tensor) -> torch.Tensor:
        """One ``N(0, sigma^2)`` draw per action entry of each of the ``[B]`` episodes."""
        return self.sigma * torch.randn((active.shape[0], self.action_dim), generator=self.generator)

    def state_dict(self) -> dict:
        """The generator's state (checkpoints)."""
        return {"batch": self.batch, "generator": _generator_state(self.generator)}

    def load_state_dict(self, state_dict: dict) -> None:
        self.batch = int(state_dict["batch"])
        _set_generator_state(self.generator, state_dict["generator"])


def _generator_state(generator: torch.Generator | None) -> torch.Tensor | None:
    return None if generator is None else generator.get_state()


def _set_generator_state(generator: torch.Generator | None, state: torch.Tensor | None) -> None:
    if generator is not None and state is not None:
        generator.set_state(state)
