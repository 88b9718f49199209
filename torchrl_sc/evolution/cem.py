"""The separable cross-entropy method of CEM-RL, on flat actor parameters.

Pourchot & Sigaud, "CEM-RL: Combining evolutionary and gradient-based methods for policy
search" (ICLR 2019), reference ``apourchot/CEM-RL`` (``ES.py: sepCEM``, ``es_grad.py``).

A diagonal Gaussian ``N(mu, diag(cov))`` over the flat parameter vector of one actor:

* ``ask(m)``: ``mu + eps * sqrt(cov)``, ``eps ~ N(0, I)``; antithetic (``eps`` and ``-eps``)
  when ``m`` is even;
* ``tell(solutions, fitness)``: the best ``parents`` (default ``n // 2``) with weights
  ``w_i = log((parents + 1) / i)`` normalised, ``mu' = sum_i w_i x_i``,
  ``cov' = (1 / parents) sum_i w_i (x_i - mu)^2 + damp``, where ``mu`` is the mean before the
  update, and ``damp <- tau * damp + (1 - tau) * damp_limit`` (``tau = 0.95``) decays towards
  its floor, so ``cov >= damp > damp_limit`` always.

Everything is one batched tensor expression over the population; :meth:`SepCEM.step`
applies a ``tell`` + ``ask`` to a :class:`~torchrl_sc.population.Population` in place so the
CEM plugs into the same evolution hook as the GAs.
"""

from __future__ import annotations

from typing import Any

import torch

from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import CEMRL, TABLE2
from torchrl_sc.devices import randn
from torchrl_sc.evolution.ga import GAResult, protect_elite
from torchrl_sc.population import Population

__all__ = ["SepCEM"]


class SepCEM:
    """sep-CEM as in CEM-RL's reference code (fitness is maximised).

    Args:
        mu_init: ``[num_params]`` initial mean (the reference: a freshly initialised actor).

    Keyword Args:
        population_size: samples per generation (CEM-RL: 10), at least 2 (the ``pop_size``
            rule); :meth:`from_population` takes it from the population it will step.
        sigma_init: initial *variance* of every coordinate (reference ``sigma_init``, 1e-3).
        damp: initial additive noise on the variance (1e-3).
        damp_limit: the floor ``damp`` decays towards (1e-5).
        tau: decay factor of ``damp`` (0.95), in ``[0, 1)``.
        parents: number of samples the update uses (default ``population_size // 2``).
        antithetic: mirrored sampling when the sample count is even (reference: true).
        elitism: the last sample of each ``ask`` is the best solution of the previous
            ``tell`` (reference option, off by default).
        gradient_slots: how many of the first samples receive gradient steps in CEM-RL; the
            others come first in :attr:`GAResult.replace_order` (elite protection puts the
            recorded elite there, out of reach of the gradient steps).
        generator: a :class:`torch.Generator` (on any device: samples are drawn there and
            moved to ``device``).
        device: where the mean, the variances and the samples live (default: ``mu_init``'s).

    Examples:
        >>> cem = SepCEM(torch.zeros(3), population_size=4, generator=torch.Generator().manual_seed(0))
        >>> x = cem.ask(4)
        >>> torch.allclose(x[:2], -x[2:])      # antithetic pairs around mu = 0
        True
        >>> cem.tell(x, torch.tensor([1.0, 0.0, 0.0, 0.0])).tolist()   # parents, best first
        [0, 1]
        >>> bool((cem.cov >= cem.damp).all())
        True
    """

    def __init__(
        self,
        mu_init: torch.Tensor,
        *,
        population_size: int = TABLE2.population_size,
        sigma_init: float = CEMRL.sigma_init,
        damp: float = CEMRL.damp,
        damp_limit: float = CEMRL.damp_limit,
        tau: float = CEMRL.damp_tau,
        parents: int | None = None,
        antithetic: bool = True,
        elitism: bool = False,
        gradient_slots: int = 0,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        mu_init = torch.as_tensor(mu_init, dtype=torch.float64).reshape(-1)
        if device is not None:
            mu_init = mu_init.to(device)
        # the config's rules of these values (pop_size, cem.*): the same messages
        checks.check("pop_size", population_size)
        parents = population_size // 2 if parents is None else parents
        checks.check_parents(parents, population_size)
        checks.check("cem.sigma_init", sigma_init)
        checks.check("cem.damp", damp)
        checks.check("cem.damp_limit", damp_limit)
        if not (isinstance(tau, (int, float)) and 0 <= tau < 1):
            raise ValueError(f"tau (the decay of damp): must be a number in [0, 1), got {tau!r}")
        checks.check_grad_actors(gradient_slots, population_size)
        self.num_params = mu_init.numel()
        self.population_size = population_size
        self.mu = mu_init.clone()
        self.device = mu_init.device
        self.cov = torch.full((self.num_params,), float(sigma_init), dtype=torch.float64, device=self.device)
        self.damp = float(damp)
        self.damp_limit = float(damp_limit)
        self.tau = float(tau)
        self.parents = parents
        self.antithetic = antithetic
        self.elitism = elitism
        self.gradient_slots = gradient_slots
        self.generator = generator
        w = torch.log((parents + 1) / torch.arange(1, parents + 1, dtype=torch.float64, device=self.device))
        self.weights = w / w.sum()
        self.elite: torch.Tensor | None = None
        self.elite_fitness = float("-inf")
        self.generations = 0

    @classmethod
    def from_population(cls, population: Population, **kwargs: Any) -> SepCEM:
        """A sep-CEM around ``population``'s first individual, sampling ``len(population)``
        solutions per generation on its device (CEM-RL's start: ``mu`` = a freshly
        initialised actor).

        Keyword Args:
            kwargs: those of :class:`SepCEM` but ``population_size``.

        Examples:
            >>> from torchrl_sc.population import make_actor
            >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=6)
            >>> cem = SepCEM.from_population(pop)
            >>> cem.population_size, cem.parents, cem.num_params == pop.num_params
            (6, 3, True)
        """
        kwargs.setdefault("device", population.device)
        return cls(population.flat()[0], population_size=len(population), **kwargs)

    def check_population(self, population: Population) -> int:
        """The size of a population this CEM can step: its ``population_size``.

        Args:
            population: the population to step.

        Raises:
            ValueError: another size.

        Examples:
            >>> from torchrl_sc.population import make_actor
            >>> pop = Population.from_factory(lambda: make_actor(3, 1), n=4)
            >>> SepCEM.from_population(pop).check_population(pop)
            4
        """
        n = len(population)
        if n != self.population_size:
            raise ValueError(f"population has {n} individuals, this SepCEM samples {self.population_size}")
        return n

    def sample(self, m: int) -> torch.Tensor:
        """``[m, num_params]`` samples of the current distribution (antithetic when ``m`` is
        even); does not change the state."""
        if m % 2 == 0 and self.antithetic:
            half = randn((m // 2, self.num_params), generator=self.generator, device=self.device, dtype=torch.float64)
            eps = torch.cat([half, -half])
        else:
            eps = randn((m, self.num_params), generator=self.generator, device=self.device, dtype=torch.float64)
        return self.mu + eps * self.cov.sqrt()

    def ask(self, m: int | None = None) -> torch.Tensor:
        """``m`` (default ``population_size``) candidates; the last is the previous elite
        when ``elitism`` is on."""
        m = self.population_size if m is None else m
        x = self.sample(m)
        if self.elitism and self.elite is not None:
            x[-1] = self.elite.to(self.device)
        return x

    def tell(self, solutions: torch.Tensor, fitness: torch.Tensor) -> torch.Tensor:
        """Update ``mu``, ``cov`` and ``damp`` from evaluated ``solutions`` ``[m, P]``;
        returns the indices of the parents, best first."""
        x = torch.as_tensor(solutions, dtype=torch.float64).to(self.device)
        # the ranking is host bookkeeping: the fitness stays where it is given (the CPU)
        f = torch.as_tensor(fitness, dtype=torch.float64).reshape(-1)
        if x.ndim != 2 or x.shape[1] != self.num_params or x.shape[0] != f.numel():
            raise ValueError(f"solutions must be [m, {self.num_params}] with m = len(fitness), got {tuple(x.shape)}")
        if x.shape[0] < self.parents:
            raise ValueError(f"tell needs at least parents={self.parents} solutions, got {x.shape[0]}")
        if not torch.isfinite(f).all():
            raise ValueError("fitness must be finite")
        order = torch.argsort(f, descending=True, stable=True)
        top = order[: self.parents]
        old_mu = self.mu
        self.damp = self.damp * self.tau + (1 - self.tau) * self.damp_limit
        self.mu = self.weights @ x[top]
        z = x[top] - old_mu
        self.cov = (self.weights @ (z * z)) / self.parents + self.damp
        self.elite = x[order[0]].clone()
        self.elite_fitness = float(f[order[0]])
        self.generations += 1
        return top

    @torch.no_grad()
    def step(self, population: Population, fitness: torch.Tensor, *, protect: Population | None = None) -> GAResult:
        """``tell`` with the population's flat parameters, then overwrite it with ``ask``;
        ``protect``: an elite put back afterwards (:func:`~torchrl_sc.evolution.ga.protect_elite`)."""
        n = self.check_population(population)
        top = self.tell(population.flat(), fitness).tolist()
        population.set_flat(self.ask(n).to(torch.float32))
        rest = [i for i in range(n) if i not in top]
        free = list(range(n - 1, self.gradient_slots - 1, -1)) + list(range(self.gradient_slots))
        result = GAResult(
            elite_sources=top[:1],
            elites=[],
            selected=top,
            discarded=rest,
            mutated=list(range(n)),
            replace_order=free,
        )
        return protect_elite(population, fitness, result, protect)

    def mean_population(self, population: Population) -> Population:
        """The distribution's mean as a one-individual population (CEM-RL tests ``mu``)."""
        out = population[[0]]
        out.set_flat(self.mu[None].to(torch.float32))
        return out

    def state_dict(self) -> dict:
        return {
            "mu": self.mu.clone(),
            "cov": self.cov.clone(),
            "damp": self.damp,
            "elite": None if self.elite is None else self.elite.clone(),
            "elite_fitness": self.elite_fitness,
            "generations": self.generations,
            "generator": None if self.generator is None else self.generator.get_state(),
        }

    def load_state_dict(self, state_dict: dict) -> None:
        self.mu = state_dict["mu"].to(self.device, copy=True)
        self.cov = state_dict["cov"].to(self.device, copy=True)
        self.damp = float(state_dict["damp"])
        self.elite = None if state_dict["elite"] is None else state_dict["elite"].to(self.device)
        self.elite_fitness = float(state_dict["elite_fitness"])
        self.generations = int(state_dict["generations"])
        if self.generator is not None and state_dict.get("generator") is not None:
            self.generator.set_state(state_dict["generator"])
