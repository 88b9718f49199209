"""Appendix C's FLOPs accounting: the paper's Eqs. 7-9 with Table 6, and the FLOPs a run
actually spent, counted from its logs.

Eq. 7 (ERL): ``F_ERL = T (A_f + b (2 A_f + 3 C_f + C_b + A_b))``: one actor forward per
env step, and per env step one DDPG update of a batch of ``b``: critic loss (target actor
and target critic forwards, critic forward and backward) and actor loss (actor and critic
forwards, actor backward). SC adds surrogate evaluations: ``k`` states, each one actor and
one critic forward (Eq. 5), per individual scored.

The paper prints Eq. 8 as ``F_SERL(I) = F_ERL + G_s n k (A_f + C_f)`` and Eq. 9 as
``F_SERL(G) = F_ERL + G n_c k (A_f + C_f)``. Against the definitions these labels are
swapped: the generation-based control (SERL-G, Alg. 2) scores the ``n`` individuals of a
whole generation with the surrogate in the ``G_s`` generations it chooses to (probability
``x``), while the individual-based control (SERL-I, Alg. 3) scores ``n_c = n + alpha n``
candidates with the surrogate in *every* generation ``G`` and evaluates all generations
for real. Table 6's ``G_s = 390 > G = 240`` fits this too: surrogate generations cost no
frames, so SERL-G runs more generations in 3 M frames than SERL-I. :func:`paper_flops`
gives both readings.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from torchrl_sc.lab.report.paper import TABLE6
from torchrl_sc.lab.report.runs import Run

__all__ = [
    "UnknownEnvSizes",
    "erl_flops",
    "network_flops",
    "paper_flops",
    "run_flops",
    "surrogate_counts",
    "surrogate_flops",
]

# the algorithms whose RL agent is DDPG (Eq. 7's update cost); CEM-RL's TD3 is not in Appendix C
_DDPG = {"erl", "serl-g", "serl-i", "ddpg", "pderl", "spderl-g", "spderl-i"}
_NO_RL = {"ga", "cem"}
_GC = {"serl-g", "spderl-g", "scemrl-g"}
_IC = {"serl-i", "spderl-i", "scemrl-i"}


def erl_flops(frames: float, updates: float, *, b: int, A_f: float, C_f: float, A_b: float, C_b: float) -> float:
    """Eq. 7 with the updates counted apart: ``frames A_f + updates b (2 A_f + 3 C_f +
    C_b + A_b)`` (the paper has ``updates = frames = T``).

    Args:
        frames: env steps (one actor forward each).
        updates: DDPG updates of a batch of ``b``.

    Keyword Args:
        b, A_f, C_f, A_b, C_b: Table 6's symbols.

    Examples:
        >>> erl_flops(1, 1, b=1, A_f=1, C_f=10, A_b=2, C_b=20)  # 1 + (2 + 30 + 20 + 2)
        55.0
    """
    return float(frames * A_f + updates * b * (2 * A_f + 3 * C_f + C_b + A_b))


def surrogate_flops(individual_states: float, *, A_f: float, C_f: float) -> float:
    """Surrogate evaluations (Eq. 5): one actor and one critic forward per individual and
    state: ``individual_states (A_f + C_f)``.

    Examples:
        >>> surrogate_flops(10 * 50_000, A_f=11_136, C_f=249_800)
        130468000000.0
    """
    return float(individual_states * (A_f + C_f))


def paper_flops(table: Mapping[str, float] = TABLE6) -> dict[str, float]:
    """Eqs. 7-9 with Table 6's values: ``F_ERL``; ``G_s n k`` and ``G n_c k`` surrogate
    terms and the totals, under the paper's labels and the corrected ones.

    Args:
        table: the symbols (default: Table 6).

    Returns:
        ``{"F_ERL", "eq8_surrogate", "eq9_surrogate", "F_eq8", "F_eq9"}``: Eq. 8 is
        ``F_ERL + G_s n k (A_f + C_f)`` (printed as SERL-I, by definition SERL-G), Eq. 9
        ``F_ERL + G n_c k (A_f + C_f)`` (printed as SERL-G, by definition SERL-I).

    Examples:
        >>> f = paper_flops()
        >>> f"{f['F_ERL']:.4e}", f"{f['F_eq8']:.4e}", f"{f['F_eq9']:.4e}"
        ('4.9675e+14', '5.4764e+14', '5.5938e+14')
    """
    t = table
    base = erl_flops(t["T"], t["T"], b=t["b"], A_f=t["A_f"], C_f=t["C_f"], A_b=t["A_b"], C_b=t["C_b"])
    eq8 = surrogate_flops(t["G_s"] * t["n"] * t["k"], A_f=t["A_f"], C_f=t["C_f"])
    eq9 = surrogate_flops(t["G"] * t["n_c"] * t["k"], A_f=t["A_f"], C_f=t["C_f"])
    return {"F_ERL": base, "eq8_surrogate": eq8, "eq9_surrogate": eq9, "F_eq8": base + eq8, "F_eq9": base + eq9}


class UnknownEnvSizes(LookupError):
    """A run's env sizes are unknown: no exported model yet, and its env does not load here."""


def _env_dims(run: Run) -> tuple[int, int]:
    for name in ("champion.json", "rl_actor.json"):
        try:
            arch = json.loads((run.path / name).read_text())["architecture"]
            return int(arch["obs_dim"]), int(arch["action_dim"])
        except (OSError, ValueError, KeyError, TypeError):
            continue
    from torchrl_sc.envs.batched import check_env_id  # no exported model yet: the env's spaces

    try:
        return check_env_id(run.env)
    except ValueError as err:  # a user's module:Env, or MuJoCo, missing where the report runs
        raise UnknownEnvSizes(f"{run.path.name}: {err}") from None


def network_flops(config: Mapping[str, Any], obs_dim: int, action_dim: int) -> dict[str, int]:
    """``A_f, C_f, A_b, C_b`` of the networks ``config`` builds (:mod:`torchrl_sc.flops` on
    :func:`~torchrl_sc.actors.make_actor` and :func:`~torchrl_sc.agents.ddpg.make_critic`).

    Args:
        config: a run's ``config.json`` (``layer_norm``, ``critic``).
        obs_dim, action_dim: the env's sizes.

    Examples:
        >>> network_flops({"critic": "authors"}, 17, 6)  # Walker2d: Table 6
        {'A_f': 11136, 'C_f': 249800, 'A_b': 22272, 'C_b': 499600}
    """
    from torchrl_sc.actors import make_actor
    from torchrl_sc.agents.ddpg import make_critic
    from torchrl_sc.flops import backward_flops, forward_flops

    actor = make_actor(obs_dim, action_dim, layer_norm=bool(config.get("layer_norm", True)))
    critic = make_critic(obs_dim, action_dim, arch=config.get("critic", "authors"))
    return {
        "A_f": forward_flops(actor),
        "C_f": forward_flops(critic),
        "A_b": backward_flops(actor),
        "C_b": backward_flops(critic),
    }


def surrogate_counts(run: Run) -> dict[str, float]:
    """Surrogate work of a run from ``progress.csv``: generations ranked by the surrogate
    (GC: ``real = 0``, ``n`` individuals each) or preselected by it (IC: real generations
    with a surrogate ``best_q``, ``n + int(alpha n)`` individuals each), and the accuracy
    tracking (Eq. 6; not part of SC: GC scores the ``n`` of a real generation, IC the
    elite); each over ``min(k, states in the buffer)`` states, the buffer holding the
    frames up to the previous generation.

    Returns:
        ``{"generations", "sc_generations", "sc_individual_states", "accuracy_individual_states"}``.
    """
    p = run.progress
    frames, real, best_q = p.get("frames"), p.get("real"), p.get("best_q")
    out = {"generations": 0.0, "sc_generations": 0.0, "sc_individual_states": 0.0, "accuracy_individual_states": 0.0}
    if frames is None or real is None or best_q is None or frames.size == 0:
        return out
    sc = run.config.get("sc") or {}
    n = int(run.config.get("pop_size", 10))
    k = int(sc.get("k", TABLE6["k"]))
    buffer = np.minimum(np.concatenate([[0.0], frames[:-1]]), float(run.config.get("buffer_size", np.inf)))
    states = np.minimum(buffer, k)
    scored = np.isfinite(best_q)
    out["generations"] = float(frames.size)
    if run.algo in _GC:
        sur = real == 0
        out["sc_generations"] = float(sur.sum())
        out["sc_individual_states"] = float((states[sur] * n).sum())
        out["accuracy_individual_states"] = float((states[(real == 1) & scored] * n).sum())
    elif run.algo in _IC:
        pre = (real == 1) & scored
        n_c = n + int(float(sc.get("alpha", 1.0)) * n)
        out["sc_generations"] = float(pre.sum())
        out["sc_individual_states"] = float((states[pre] * n_c).sum())
        out["accuracy_individual_states"] = float(states[pre].sum()) if sc.get("track_accuracy", True) else 0.0
    return out


def run_flops(run: Run) -> dict[str, Any] | None:
    """The FLOPs ``run`` spent so far, in Appendix C's convention: real frames (one actor
    forward each, test episodes not counted, as Eq. 7's ``T``), DDPG updates (Eq. 7's
    bracket per update, from ``progress.csv``'s ``updates``), SC's surrogate evaluations and,
    apart, the accuracy tracking (:func:`surrogate_counts`). ``None`` for the CEM-RL family
    (TD3 is not in Appendix C); PDERL's genetic operators (distillation, proximal
    mutation) are not counted.

    Args:
        run: a run.

    Raises:
        UnknownEnvSizes: a running run that exported no model yet, whose env does not load here.
    """
    if run.algo not in _DDPG and run.algo not in _NO_RL:
        return None
    net = network_flops(run.config, *_env_dims(run))
    p = run.progress
    updates = float(p["updates"][-1]) if "updates" in p and p["updates"].size else 0.0
    b = int(run.config.get("batch_size", TABLE6["b"]))
    frames = float(run.frames)
    acting = frames * net["A_f"]
    learning = erl_flops(0, updates, b=b, **net) if run.algo not in _NO_RL else 0.0
    counts = surrogate_counts(run)
    sc = surrogate_flops(counts["sc_individual_states"], A_f=net["A_f"], C_f=net["C_f"])
    accuracy = surrogate_flops(counts["accuracy_individual_states"], A_f=net["A_f"], C_f=net["C_f"])
    return {
        **net,
        "frames": frames,
        "updates": updates,
        "b": b,
        **counts,
        "acting": acting,
        "learning": learning,
        "surrogate": sc,
        "accuracy": accuracy,
        "total": acting + learning + sc,
    }
