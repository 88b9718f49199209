"""A tiny custom continuous env, registered the way users register their own: importing
this module registers ``CustomPoint-v0`` (a point that moves towards the origin), so that
``gymnasium.make("tests._custom_env:CustomPoint-v0")`` and ``torchrl-sc train
env=tests._custom_env:CustomPoint-v0`` work. ``CustomFaulty-v0`` raises inside ``step``
and ``CustomNaN-v0`` returns a NaN reward, both at step ``fail_at`` (default 5)."""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np


class CustomPoint(gym.Env):
    """2-D point, action = velocity in [-1, 1]^2, reward = -distance to the origin."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, fault: str | None = None, fail_at: int = 5) -> None:
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.fault, self.fail_at = fault, fail_at
        self._pos = np.zeros(2, np.float32)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pos = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self._t = 0
        return self._pos.copy(), {}

    def step(self, action):
        self._t += 1
        if self.fault == "raise" and self._t == self.fail_at:
            raise RuntimeError("simulated physics blow-up\nsecond line of the original message")
        self._pos = np.clip(self._pos + 0.1 * np.asarray(action, np.float32), -10, 10).astype(np.float32)
        reward = -float(np.linalg.norm(self._pos))
        if self.fault == "nan" and self._t == self.fail_at:
            reward = float("nan")
        return self._pos.copy(), reward, False, False, {}


for _id, _kwargs in (
    ("CustomPoint-v0", {}),
    ("CustomFaulty-v0", {"fault": "raise"}),
    ("CustomNaN-v0", {"fault": "nan"}),
):
    if _id not in gym.registry:
        gym.register(_id, entry_point=CustomPoint, kwargs=_kwargs, max_episode_steps=50)
