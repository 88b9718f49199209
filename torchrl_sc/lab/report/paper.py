"""The paper's published numbers that a report sets ours against (Wang et al., 2022).

Nothing here is computed: these are the values printed in the paper
(``surrogate-assisted-controller-paper.txt``; cleaned in ``reference/paper-tables.md``),
each with its table or equation.

* :data:`TABLE5_TARGETS`, :data:`TABLE5_FRAMES`: Table 5, env frames (millions) to reach the
  target score, mean of 6 runs. Reacher's target is printed as ``5`` in the text copy; the
  sign was lost (Reacher's returns are negative) and it is ``-5``.
* :data:`TABLE6`: Table 6, the symbols of Appendix C's FLOPs accounting (Walker, 3 M steps).
* :data:`TRACKER_CSV_EVERY`: not a printed number but how the authors' logged curve was
  written: their ``Tracker`` (``core/mod_utils.py`` of ShawK91/Evolutionary-Reinforcement-Learning
  and Yuxing-Wang-THU/Surrogate-assisted-ERL) keeps the running mean of the last
  ``conv_size = 10`` champion tests, is updated once per champion test (``SERL-G.py`` calls
  ``frame_tracker.update`` only in generations with a test), and appends a row to its CSV
  on every 4th update (``self.counter % 4 == 0``).
"""

from __future__ import annotations

from types import MappingProxyType

__all__ = ["TABLE5_FRAMES", "TABLE5_TARGETS", "TABLE6", "TRACKER_CSV_EVERY", "env_name"]

# Table 5: the target score per environment (the paper's env names, gym -v2)
TABLE5_TARGETS = MappingProxyType(
    {"Ant": 5000.0, "Hopper": 2500.0, "Walker2d": 2000.0, "Swimmer": 300.0, "Reacher": -5.0, "HalfCheetah": 10000.0}
)

# Table 5: frames (millions) to reach the target; DDPG and GA reach few targets and their
# cells did not survive the text copy, so they are left out
TABLE5_FRAMES = MappingProxyType(
    {
        "Ant": {"erl": 4.266, "serl-g": 1.564, "serl-i": 1.685, "pderl": 1.464, "spderl-g": 1.784, "spderl-i": 1.085},
        "Hopper": {
            "erl": 2.519,
            "serl-g": 1.073,
            "serl-i": 0.786,
            "pderl": 0.857,
            "spderl-g": 0.554,
            "spderl-i": 0.561,
        },
        "Walker2d": {
            "erl": 3.572,
            "serl-g": 0.767,
            "serl-i": 0.505,
            "pderl": 1.312,
            "spderl-g": 0.796,
            "spderl-i": 0.508,
        },
        "Swimmer": {
            "erl": 0.968,
            "serl-g": 0.516,
            "serl-i": 1.034,
            "pderl": 0.742,
            "spderl-g": 1.489,
            "spderl-i": 3.568,
        },
        "Reacher": {
            "erl": 1.051,
            "serl-g": 0.322,
            "serl-i": 0.224,
            "pderl": 0.717,
            "spderl-g": 0.513,
            "spderl-i": 0.672,
        },
        "HalfCheetah": {
            "erl": 4.092,
            "serl-g": 2.565,
            "serl-i": 1.761,
            "pderl": 2.234,
            "spderl-g": 2.153,
            "spderl-i": 2.201,
        },
    }
)

# the authors' Tracker writes its CSV (the logged curve) on every 4th champion test
TRACKER_CSV_EVERY = 4

# Table 6 (Appendix C): T, n, n_c, b, k, G, G_s, A_f, C_f, A_b, C_b
TABLE6 = MappingProxyType(
    {
        "T": 3_000_000,
        "n": 10,
        "n_c": 20,
        "b": 128,
        "k": 50_000,
        "G": 240,
        "G_s": 390,
        "A_f": 11_136,
        "C_f": 249_800,
        "A_b": 22_272,
        "C_b": 499_600,
    }
)


def env_name(env_id: str) -> str:
    """The paper's name of a gymnasium env id (``"Hopper-v5"`` -> ``"Hopper"``), the key of
    the Table 5 dicts; a custom ``module:EnvId`` keeps its id's name.

    Args:
        env_id: a gymnasium id.

    Examples:
        >>> env_name("Hopper-v5"), env_name("my_pkg.envs:Walker2d-v4"), env_name("Pendulum-v1")
        ('Hopper', 'Walker2d', 'Pendulum')
    """
    name = env_id.rsplit(":", 1)[-1].rsplit("/", 1)[-1]
    base, sep, version = name.rpartition("-v")
    return base if sep and version.isdigit() else name
