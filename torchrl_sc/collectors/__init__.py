"""Episodes on batched TorchRL envs: :class:`PopulationCollector` runs a population's (or
one actor's) episodes side by side, through an :class:`EnvDriver` of the env and the one
episode loop (:func:`run_episodes`), with exploration noise (:class:`OUNoise`,
:class:`GaussianNoise`).

The names load on first use (PEP 562), so ``torchrl_sc.collectors.noise`` does not import
the envs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_sc.lazy import lazy_names

if TYPE_CHECKING:
    from torchrl_sc.collectors.drivers import EnvDriver, env_driver, env_name
    from torchrl_sc.collectors.loop import EpisodeBook, PolicyFn, run_episodes
    from torchrl_sc.collectors.noise import GaussianNoise, OUNoise
    from torchrl_sc.collectors.population import EvaluationResult, PopulationCollector

_ORIGIN = {
    "EnvDriver": "drivers",
    "env_driver": "drivers",
    "env_name": "drivers",
    "EpisodeBook": "loop",
    "PolicyFn": "loop",
    "run_episodes": "loop",
    "GaussianNoise": "noise",
    "OUNoise": "noise",
    "EvaluationResult": "population",
    "PopulationCollector": "population",
}
__all__ = [
    "EnvDriver",
    "EpisodeBook",
    "EvaluationResult",
    "GaussianNoise",
    "OUNoise",
    "PolicyFn",
    "PopulationCollector",
    "env_driver",
    "env_name",
    "run_episodes",
]


__getattr__, __dir__ = lazy_names(__name__, {n: f"{__name__}.{m}" for n, m in _ORIGIN.items()}, __all__)
