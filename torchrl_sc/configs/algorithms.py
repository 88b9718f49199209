"""The algorithm table: every ``algo`` of the command line, its family, its parts and its SC
control, in one place (no torch needed: ``torchrl-sc --help`` reads it).

The trainers' builder (:func:`~torchrl_sc.trainers.build.make_trainer`) builds an entry
from its family (:data:`~torchrl_sc.trainers.families.FAMILIES`); the named factories
(``make_erl_trainer(control="generation")`` ...) and the config's ``algo`` check read it too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["ALGORITHMS", "Algorithm", "Control", "Family", "variant"]

Family = Literal["erl", "pderl", "cem"]
Control = Literal["generation", "individual"]


@dataclass(frozen=True)
class Algorithm:
    """One ``algo``: a family, its name, its parts, its SC control and a one-line description.

    Attributes:
        family: ``"erl"`` (SSNE GA + DDPG), ``"pderl"`` (PDERL's operators + DDPG) or
            ``"cem"`` (sep-CEM + TD3): the Table 3 column and reference code it follows.
        name: its name as the paper writes it (``"SERL-G"``, ``"CEM-RL"``): reports use it.
        description: what ``torchrl-sc --help`` says about it.
        population: evolve a population (``False``: the RL baseline alone).
        rl: train an RL agent (``False``: the EA baseline alone).
        control: ``None``, ``"generation"`` (GC, Alg. 2) or ``"individual"`` (IC, Alg. 3).

    Examples:
        >>> ALGORITHMS["serl-g"].family, ALGORITHMS["serl-g"].name, ALGORITHMS["serl-g"].control
        ('erl', 'SERL-G', 'generation')
    """

    family: Family
    name: str
    description: str
    population: bool = True
    rl: bool = True
    control: Control | None = None


ALGORITHMS: dict[str, Algorithm] = {
    "serl-i": Algorithm(
        "erl", "SERL-I", "SERL-I: ERL + individual-based control, Alg. 3 (Wang et al., 2022)", control="individual"
    ),
    "serl-g": Algorithm(
        "erl", "SERL-G", "SERL-G: ERL + generation-based control, Alg. 2 (Wang et al., 2022)", control="generation"
    ),
    "erl": Algorithm("erl", "ERL", "ERL: SSNE genetic algorithm + DDPG (Khadka & Tumer, NeurIPS 2018)"),
    "ddpg": Algorithm(
        "erl", "DDPG", "DDPG alone (Lillicrap et al., ICLR 2016), the paper's RL baseline", population=False
    ),
    "ga": Algorithm("erl", "GA", "the ERL genetic algorithm alone, the paper's EA baseline", rl=False),
    "spderl-i": Algorithm(
        "pderl",
        "SPDERL-I",
        "SPDERL-I: PDERL + individual-based control (Wang et al., 2022, Section 5)",
        control="individual",
    ),
    "spderl-g": Algorithm(
        "pderl",
        "SPDERL-G",
        "SPDERL-G: PDERL + generation-based control (Wang et al., 2022, Section 5)",
        control="generation",
    ),
    "pderl": Algorithm(
        "pderl", "PDERL", "PDERL: distillation crossover + proximal mutation + DDPG (Bodnar et al., AAAI 2020)"
    ),
    "scemrl-i": Algorithm(
        "cem",
        "SCEM-RL-I",
        "SCEM-RL-I: CEM-RL + individual-based control (Wang et al., 2022, Appendix D)",
        control="individual",
    ),
    "scemrl-g": Algorithm(
        "cem",
        "SCEM-RL-G",
        "SCEM-RL-G: CEM-RL + generation-based control (Wang et al., 2022, Appendix D)",
        control="generation",
    ),
    "cemrl": Algorithm(
        "cem",
        "CEM-RL",
        "CEM-RL: sep-CEM + TD3, half the population takes gradient steps (Pourchot & Sigaud, ICLR 2019)",
    ),
    "td3": Algorithm("cem", "TD3", "TD3 alone (Fujimoto et al., ICML 2018), CEM-RL's RL baseline", population=False),
    "cem": Algorithm("cem", "sep-CEM", "sep-CEM alone (CEM-RL's EA baseline)", rl=False),
}


def variant(family: Family, control: Control | None) -> str:
    """The ``algo`` of ``family``'s hybrid with ``control`` (``None``: the plain hybrid).

    Raises:
        ValueError: ``control`` is not ``None``, ``"generation"`` or ``"individual"``.

    Examples:
        >>> variant("pderl", "individual"), variant("cem", None)
        ('spderl-i', 'cemrl')
    """
    if control not in (None, "generation", "individual"):
        raise ValueError(f"control: must be None, 'generation' or 'individual', got {control!r}")
    for name, algo in ALGORITHMS.items():
        if algo.family == family and algo.population and algo.rl and algo.control == control:
            return name
    raise ValueError(f"family: must be one of erl, pderl, cem, got {family!r}")
