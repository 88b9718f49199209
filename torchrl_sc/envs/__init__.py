"""Batched gymnasium envs for population evaluation: :class:`BatchedGymEnv` (``B``
sub-envs stepped in-process on shared numpy buffers), and the checks of an env id."""

from torchrl_sc.envs.batched import BatchedGymEnv, check_env_id, make_gym_env

__all__ = ["BatchedGymEnv", "check_env_id", "make_gym_env"]
