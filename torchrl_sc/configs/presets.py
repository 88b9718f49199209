"""The paper's hyperparameters (Wang et al., 2022, Tables 2 and 3) in one place.

Table 2 holds for every environment; Table 3 varies per environment and per hybrid family.
Every default elsewhere in the library is read from here, so a reader who wants to know
"what does SERL use on Hopper" finds one answer.

Where the authors' published scripts differ from the paper's tables (see the
implementation-details tables of ``docs/erl.md`` and ``docs/sc.md``), the *paper* value is used; the script value is kept in
:data:`SERL_SCRIPT_OVERRIDES` for those who want to reproduce the scripts exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = [
    "CEMRL",
    "ENV_PRESETS",
    "SERL_SCRIPT_OVERRIDES",
    "SUPPORTED_ENVS",
    "TABLE2",
    "EnvPreset",
    "Family",
    "env_preset",
]

Family = Literal["erl", "pderl"]


@dataclass(frozen=True)
class Table2:
    """Table 2: hyperparameters shared by all environments."""

    actor_hidden: tuple[int, ...] = (64, 64)
    critic_hidden: tuple[int, ...] = (400, 300)
    actor_lr: float = 5e-5
    critic_lr: float = 5e-4
    buffer_size: int = 1_000_000
    batch_size: int = 128
    gamma: float = 0.99
    tau: float = 0.001
    population_size: int = 10
    mutation_prob: float = 0.9
    mutation_strength: float = 0.1
    # PDERL rows (used by the PDERL family)
    genetic_memory_size: int = 8_000
    crossover_batch_size: int = 128
    mutation_batch_size: int = 256
    genetic_actor_lr: float = 1e-3
    distillation_epochs: int = 12
    # PDERL's proximal mutation magnitude (``run_pderl.py -mut_mag``, default and paper value)
    mutation_mag: float = 0.05
    # SC settings, Section 5.2
    eval_memory_k: int = 50_000
    gc_x: float = 0.6
    ic_alpha: float = 1.0
    ic_sigma: float = 0.01
    # Authors' code (ERL ddpg.py): OU exploration noise and the frames budget.
    ou_theta: float = 0.15
    ou_sigma: float = 0.2
    ou_scale: float = 0.3
    critic_grad_clip: float = 10.0
    # PDERL's ddpg.py clips the actor's gradient norm at 10 as well (ERL and the SERL scripts
    # clip only the critic's).
    pderl_actor_grad_clip: float = 10.0
    # ERL starts gradient updates once the buffer holds more than 5 batches.
    learning_starts: int = 5 * 128
    # ERL's ratio of gradient updates to collected frames
    updates_per_frame: float = 1.0
    # The authors' SERL scripts: real evaluation while the buffer holds <= 1,000
    # transitions; each champion tested with 5 episodes; the logged score is the running
    # mean of the last 10 tests (their Tracker's conv_size).
    min_real_buffer: int = 1_000
    test_episodes: int = 5
    final_window: int = 10


TABLE2 = Table2()


@dataclass(frozen=True)
class CEMRLDefaults:
    """CEM-RL's settings (``apourchot/CEM-RL``, ``es_grad.py`` with ``--use_td3``) for the
    CEM family: TD3 (Fujimoto et al., 2018) and sep-CEM."""

    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    tau: float = 0.005
    batch_size: int = 100
    learning_starts: int = 10_000
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    explore_sigma: float = 0.1
    sigma_init: float = 1e-3
    damp: float = 1e-3
    damp_limit: float = 1e-5
    damp_tau: float = 0.95  # decay of damp towards damp_limit (ES.py's tau)


CEMRL = CEMRLDefaults()


@dataclass(frozen=True)
class EnvPreset:
    """Table 3 row: elite fraction, trials per individual and sync period for one env.

    Args:
        elite_fraction: share of the population kept as elites (ERL's ``elite_fraction``).
        trials: episodes per individual in a real evaluation; fitness is their mean.
        sync_period: every ``sync_period`` generations the RL actor is copied in.
        frames: the paper's full training budget (6M for Ant/HalfCheetah, 3M otherwise).
        swimmer_candidates_from_best: Appendix B, IC candidates mutate the best actor.
    """

    elite_fraction: float
    trials: int
    sync_period: int
    frames: int
    candidates: Literal["rl", "best"] = "rl"


# Table 3. Keys are gymnasium v5 ids; the paper used gym v2 (same tasks, v5 fixes bugs).
ENV_PRESETS: dict[str, dict[Family, EnvPreset]] = {
    "Ant-v5": {
        "erl": EnvPreset(0.3, 1, 1, 6_000_000),
        "pderl": EnvPreset(0.2, 1, 1, 6_000_000),
    },
    "Hopper-v5": {
        "erl": EnvPreset(0.3, 5, 1, 3_000_000),
        "pderl": EnvPreset(0.2, 3, 1, 3_000_000),
    },
    "Walker2d-v5": {
        "erl": EnvPreset(0.2, 3, 1, 3_000_000),
        "pderl": EnvPreset(0.2, 5, 1, 3_000_000),
    },
    "Swimmer-v5": {
        "erl": EnvPreset(0.1, 1, 10, 3_000_000, candidates="best"),
        "pderl": EnvPreset(0.1, 1, 10, 3_000_000, candidates="best"),
    },
    "Reacher-v5": {
        "erl": EnvPreset(0.1, 1, 10, 3_000_000),
        "pderl": EnvPreset(0.1, 1, 10, 3_000_000),
    },
    "HalfCheetah-v5": {
        "erl": EnvPreset(0.1, 1, 1, 6_000_000),
        "pderl": EnvPreset(0.1, 1, 10, 6_000_000),
    },
}

SUPPORTED_ENVS: tuple[str, ...] = tuple(ENV_PRESETS)

# The authors' SERL-G.py / SERL-I.py disagree with Table 3 on Reacher (elite 0.2, trials 5,
# sync 1). Kept for exact script reproduction; not used by default.
SERL_SCRIPT_OVERRIDES: dict[str, EnvPreset] = {
    "Reacher-v5": EnvPreset(0.2, 5, 1, 3_000_000),
}


def env_preset(env_id: str, family: Family = "erl") -> EnvPreset:
    """Return the Table 3 row for ``env_id``.

    Environments outside the paper fall back to the Hopper row's structure with
    ``elite_fraction=0.1, trials=1, sync_period=1`` (ERL's generic defaults).

    Examples:
        >>> env_preset("Hopper-v5").trials
        5
    """
    rows = ENV_PRESETS.get(env_id)
    if rows is None:
        return EnvPreset(0.1, 1, 1, 1_000_000)
    return rows[family]
