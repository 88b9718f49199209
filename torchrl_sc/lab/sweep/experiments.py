"""Named experiments: the paper's studies (Wang et al., 2022) as sweep grids.

Each :class:`Experiment` is one or more grid blocks (``key -> values``); the sweep is the
union of their cartesian products. Budgets are the paper's (Section 5.1 / Table 2 notes:
6 M frames on Ant and HalfCheetah, 3 M elsewhere, from
:data:`~torchrl_sc.configs.presets.ENV_PRESETS`) and 6 seeds (Section 5.3), unless the
command line says otherwise: ``frames=``, ``seeds=`` / ``seed=``, ``env=`` and any other
option replace the preset's value in every block.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EXPERIMENTS", "PAPER_ENVS", "PAPER_FRAMES", "Experiment", "experiment_lines"]

PAPER_ENVS: tuple[str, ...] = ("Ant-v5", "Hopper-v5", "Walker2d-v5", "Swimmer-v5", "Reacher-v5", "HalfCheetah-v5")
PAPER_FRAMES = "paper"
"""The ``frames`` value that means: the paper's budget for the run's env (Table 3 presets)."""

_NOISY = ("Hopper-v5", "Walker2d-v5")  # the two envs of the parameter studies (Figs. 6, 7)


@dataclass(frozen=True)
class Experiment:
    """One study of the paper as a sweep.

    Args:
        name: the ``experiment=`` name.
        summary: one line for ``torchrl-sc sweep experiment=list``.
        source: the figure / table of the paper it reproduces.
        blocks: grid blocks, ``{option: values}``; the runs are the union of their products.
        seeds: seeds per combination (the paper: 6 runs).

    Examples:
        >>> exp = EXPERIMENTS["elite-protection"]
        >>> exp.blocks[0]["sc.elite_protection"], exp.seeds
        (('true', 'false'), 6)
    """

    name: str
    summary: str
    source: str
    blocks: tuple[dict[str, tuple[str, ...]], ...]
    seeds: int = 6


def _block(**axes: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    return {key.replace("__", "."): values for key, values in axes.items()} | {"frames": (PAPER_FRAMES,)}


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment(
            "paper-main",
            "ERL vs SERL-G vs SERL-I on the six MuJoCo envs, paper budgets",
            "Fig. 5, Tables 4 and 5",
            (_block(env=PAPER_ENVS, algo=("erl", "serl-g", "serl-i")),),
        ),
        Experiment(
            "x-sweep",
            "SERL-G with x = 0.2, 0.4, 0.6, 0.8 on Hopper and Walker2d",
            "Fig. 6, first row (left)",
            (_block(env=_NOISY, algo=("serl-g",), sc__x=("0.2", "0.4", "0.6", "0.8")),),
        ),
        Experiment(
            "alpha-sigma",
            "SERL-I with alpha = 0.5 .. 2.0 (sigma 0.01), and sigma = 0.005, 0.02 (alpha 1.0), Hopper and Walker2d",
            "Fig. 6, first row (right); the sigma block is not in the paper",
            (
                _block(env=_NOISY, algo=("serl-i",), sc__alpha=("0.5", "1.0", "1.5", "2.0"), sc__sigma=("0.01",)),
                _block(env=_NOISY, algo=("serl-i",), sc__alpha=("1.0",), sc__sigma=("0.005", "0.02")),
            ),
        ),
        Experiment(
            "k-sweep",
            "SERL-G (x = 0.6) and SERL-I (alpha = 1.0) with k = 5,000 .. 50,000 on Hopper and Walker2d",
            "Fig. 6, second row; the k values are ours (the text gives only k <= 50,000)",
            (_block(env=_NOISY, algo=("serl-g", "serl-i"), sc__k=("5000", "10000", "25000", "50000")),),
        ),
        Experiment(
            "elite-protection",
            "SERL-G and SERL-I with and without elite protection on Hopper and Walker2d",
            "Fig. 7 (x = 0.6, alpha = 1.0, k = 50,000)",
            (_block(env=_NOISY, algo=("serl-g", "serl-i"), sc__elite_protection=("true", "false")),),
        ),
        Experiment(
            "ic-candidates",
            "SERL-I and SPDERL-I with IC's candidates from the RL actor or the best actor, on Swimmer",
            "Fig. 12, Appendix B",
            (_block(env=("Swimmer-v5",), algo=("serl-i", "spderl-i"), sc__candidates=("rl", "best")),),
        ),
        Experiment(
            "pderl",
            "PDERL vs SPDERL-G vs SPDERL-I on the six MuJoCo envs, paper budgets",
            "Fig. 5, Tables 4 and 5 (PDERL columns)",
            (_block(env=PAPER_ENVS, algo=("pderl", "spderl-g", "spderl-i")),),
        ),
        Experiment(
            "cemrl",
            "CEM-RL vs SCEM-RL-G vs SCEM-RL-I on Ant, HalfCheetah and Walker2d",
            "Fig. 13, Appendix D",
            (_block(env=("Ant-v5", "HalfCheetah-v5", "Walker2d-v5"), algo=("cemrl", "scemrl-g", "scemrl-i")),),
        ),
    )
}


def experiment_lines() -> list[str]:
    """One line per named experiment (``torchrl-sc sweep experiment=list``).

    Examples:
        >>> experiment_lines()[0].split()[0]
        'paper-main'
    """
    width = max(len(name) for name in EXPERIMENTS)
    return [f"{e.name:<{width}}  {e.summary} [{e.source}]" for e in EXPERIMENTS.values()]
