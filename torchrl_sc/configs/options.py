"""The named option groups of a training run (SC, PDERL, sep-CEM, TD3) and the field helper
every option is declared with (the algorithm table is :mod:`torchrl_sc.configs.algorithms`,
the checks and their error :mod:`torchrl_sc.configs.checks`).

:class:`~torchrl_sc.configs.train.TrainConfig` holds one of each group as ``sc``, ``pderl``,
``cem`` and ``td3``; every default here comes from :mod:`torchrl_sc.configs.presets`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from torchrl_sc.configs.presets import CEMRL, TABLE2

__all__ = [
    "EVAL_OPTIONS",
    "FAMILY_DEFAULTS",
    "NESTED",
    "CEMConfig",
    "PDERLConfig",
    "SCConfig",
    "TD3Config",
    "option",
]

#: the options of ``torchrl-sc eval RUN_DIR`` (:func:`torchrl_sc.evaluate.evaluate_run`)
EVAL_OPTIONS = {
    "episodes": "test episodes, an integer >= 1 (default 10)",
    "seed": "seed of the episode seeds, an integer >= 0 (default 0)",
    "actor": "champion, rl (the RL actor) or mean (the CEM mean) (default champion)",
    "video": "true: also record one episode to RUN_DIR/videos/ (default false)",
    "video_steps": "at most this many steps in the video, an integer >= 1 (default: the env's episode limit)",
    "device": "where the actor runs, e.g. cpu or cuda (default cpu; the envs run on the CPU)",
}

# Family-dependent defaults of the shared RL settings (Table 2 for ERL / PDERL, CEM-RL's
# es_grad.py for the CEM family).
FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "erl": {
        "actor_lr": TABLE2.actor_lr,
        "critic_lr": TABLE2.critic_lr,
        "tau": TABLE2.tau,
        "batch_size": TABLE2.batch_size,
        "learning_starts": TABLE2.learning_starts,
    },
    "cem": {
        "actor_lr": CEMRL.actor_lr,
        "critic_lr": CEMRL.critic_lr,
        "tau": CEMRL.tau,
        "batch_size": CEMRL.batch_size,
        "learning_starts": CEMRL.learning_starts,
    },
}
FAMILY_DEFAULTS["pderl"] = FAMILY_DEFAULTS["erl"]


def option(default: Any, help: str, **kw: Any) -> Any:
    """A config field with its ``--help`` line (``metadata["help"]``) and any more metadata.

    Examples:
        >>> from dataclasses import dataclass, fields
        >>> @dataclass
        ... class Demo:
        ...     k: int = option(3, "an integer >= 1")
        >>> fields(Demo)[0].metadata["help"]
        'an integer >= 1'
    """
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class SCConfig:
    """Surrogate-assisted Controller settings (Section 5.2); used by the S-variants.

    Examples:
        >>> sc = SCConfig()
        >>> sc.x, sc.alpha, sc.sigma, sc.k
        (0.6, 1.0, 0.01, 50000)
    """

    x: float = option(TABLE2.gc_x, "GC: probability of a surrogate-ranked generation, in [0, 1) (paper: 0.6)")
    alpha: float = option(
        TABLE2.ic_alpha,
        "IC: candidates per generation = int(alpha * pop_size), > 0 with int(alpha * pop_size) >= 1 (paper: 1.0)",
    )
    sigma: float = option(TABLE2.ic_sigma, "IC: std of the candidates' Gaussian perturbation, > 0 (paper: 0.01)")
    k: int = option(TABLE2.eval_memory_k, "evaluation memory: the k newest replay states, >= 1 (paper: 50000)")
    elite_protection: bool = option(True, "keep the best actor of the latest real evaluation (Section 4.2.3)")
    candidates: str | None = option(
        None,
        "IC candidates: rl (perturb the RL actor), best (perturb the best actor) or distribution (sample the CEM distribution); default: distribution for CEM-RL, best on Swimmer (Appendix B), else rl",
    )
    min_real_buffer: int = option(
        TABLE2.min_real_buffer,
        "real evaluation while the buffer holds at most this many transitions, >= 0 (authors' code: 1000)",
    )
    perturb: str = option(
        "linear",
        "IC: parameters the candidates' noise perturbs: linear (Linear weights and biases, the authors' SERL-I) or all (LayerNorm too)",
    )
    track_accuracy: bool = option(
        True,
        "score what is evaluated for real with the surrogate too, for sc/spearman (Eq. 6); timed apart as time/accuracy, not part of SC's cost",
    )


@dataclass
class PDERLConfig:
    """PDERL operator settings (Table 2, PDERL rows); used by pderl / spderl-g / spderl-i."""

    memory: int = option(
        TABLE2.genetic_memory_size, "genetic memory: newest states kept per individual, >= 2 (Table 2: 8000)"
    )
    distill_epochs: int = option(TABLE2.distillation_epochs, "distillation crossover epochs, >= 1 (Table 2: 12)")
    distill_batch: int = option(TABLE2.crossover_batch_size, "distillation crossover batch size, >= 1 (Table 2: 128)")
    distill_lr: float = option(
        TABLE2.genetic_actor_lr, "genetic actor (distillation) learning rate, > 0 (Table 2: 1e-3)"
    )
    mutation_batch: int = option(
        TABLE2.mutation_batch_size, "proximal mutation batch of own states, >= 1 (Table 2: 256)"
    )
    mutation_mag: float = option(TABLE2.mutation_mag, "proximal mutation magnitude, > 0 (PDERL: 0.05)")
    pairing: str = option(
        "actor",
        "distillation pairs ranked with a new elite's slot at: actor (the elite's own fitness) or reference (PDERL's code: the overwritten individual's)",
    )


@dataclass
class CEMConfig:
    """sep-CEM settings (CEM-RL's es_grad.py); used by cemrl / scemrl-g / scemrl-i / cem."""

    sigma_init: float = option(CEMRL.sigma_init, "initial variance of every parameter, > 0 (CEM-RL: 1e-3)")
    damp: float = option(CEMRL.damp, "initial variance noise, decays towards damp_limit, > 0 (CEM-RL: 1e-3)")
    damp_limit: float = option(CEMRL.damp_limit, "floor of the variance noise, > 0 (CEM-RL: 1e-5)")
    parents: int | None = option(None, "parents of the CEM update, in [1, pop_size] (default: pop_size // 2)")
    grad_actors: int | None = option(
        None,
        "population members that take TD3 gradient steps each generation, in [0, pop_size) (default: pop_size // 2)",
    )
    elitism: bool = option(False, "the last sample is the previous best solution (CEM-RL option, off)")


@dataclass
class TD3Config:
    """TD3 settings (CEM-RL / TD3 defaults); used by the CEM family and td3."""

    policy_noise: float = option(CEMRL.policy_noise, "target policy smoothing noise std, >= 0 (TD3: 0.2)")
    noise_clip: float = option(CEMRL.noise_clip, "target policy smoothing noise clip, >= 0 (TD3: 0.5)")
    policy_delay: int = option(
        CEMRL.policy_delay, "actor and target update every this many critic updates, >= 1 (TD3: 2)"
    )
    explore_sigma: float = option(CEMRL.explore_sigma, "td3 exploration noise std, >= 0 (TD3: 0.1)")


NESTED = {"sc": SCConfig, "pderl": PDERLConfig, "cem": CEMConfig, "td3": TD3Config}
