"""The model-management strategies of SC (Section 4.2): when to trust the surrogate.

* :class:`GenerationControl` (Alg. 2): with probability ``x`` a whole generation is ranked
  by the surrogate instead of the environment; elite protection after such a generation.
* :class:`IndividualControl` (Alg. 3, Appendix B): ``int(alpha * n)`` candidates around
  the RL actor (or the best actor, or samples of CEM's distribution); the surrogate keeps
  the best ``n - 1`` of population + candidates, the recorded elite is added, and that
  population is evaluated for real.

Both are TensorDict modules over a population TensorDict (:func:`population_td`), usable
in a :class:`~tensordict.nn.TensorDictSequential` before
:class:`~torchrl_sc.fitness.episodes.EpisodeFitness`: the sequence every trainer ranks its
population with (``control.register(trainer)`` puts the control in it). Not attaching one
gives the plain hybrid.
"""

from torchrl_sc.control.base import SurrogateControl, population_td
from torchrl_sc.control.generation import GenerationControl
from torchrl_sc.control.individual import IndividualControl, Preselection

__all__ = [
    "GenerationControl",
    "IndividualControl",
    "Preselection",
    "SurrogateControl",
    "population_td",
]
