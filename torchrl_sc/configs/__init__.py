"""A training run's configuration: its options, their checks and the paper's presets.

* :mod:`~torchrl_sc.configs.train`: :class:`TrainConfig`, one run (``torchrl-sc train``'s
  options), validated once (:meth:`TrainConfig.validate`);
* :mod:`~torchrl_sc.configs.options`: the option groups (``sc.``, ``pderl.``, ``cem.``,
  ``td3.``) and the family defaults;
* :mod:`~torchrl_sc.configs.algorithms`: the 13 algorithms (:data:`ALGORITHMS`: family,
  SC control, description);
* :mod:`~torchrl_sc.configs.presets`: Table 2 and Table 3 (per-env settings);
* :mod:`~torchrl_sc.configs.checks`: every value's rule and its one-line
  :class:`ConfigError`;
* :mod:`~torchrl_sc.configs.overrides`: ``key=value`` arguments into a config.

Nothing here imports torch, so the command line's light paths stay light.
"""

from torchrl_sc.configs.algorithms import ALGORITHMS, Algorithm, variant
from torchrl_sc.configs.checks import ConfigError, check, validated_by_config
from torchrl_sc.configs.options import CEMConfig, PDERLConfig, SCConfig, TD3Config
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.configs.presets import CEMRL, ENV_PRESETS, SUPPORTED_ENVS, TABLE2, EnvPreset, env_preset
from torchrl_sc.configs.train import TrainConfig, check_log_dir

__all__ = [
    "ALGORITHMS",
    "CEMRL",
    "ENV_PRESETS",
    "SUPPORTED_ENVS",
    "TABLE2",
    "Algorithm",
    "CEMConfig",
    "ConfigError",
    "EnvPreset",
    "PDERLConfig",
    "SCConfig",
    "TD3Config",
    "TrainConfig",
    "check",
    "check_log_dir",
    "env_preset",
    "parse_overrides",
    "validated_by_config",
    "variant",
]
