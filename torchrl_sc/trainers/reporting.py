"""Reporting hooks: test episodes of the champion / RL actor / CEM mean, and the
generation's metrics, progress bar and ``progress.csv``."""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.trainers import Trainer, TrainerHookBase

from torchrl_sc.collectors.population import PopulationCollector
from torchrl_sc.configs import checks
from torchrl_sc.configs.presets import TABLE2
from torchrl_sc.logs import ProgressCSV
from torchrl_sc.modules import registered_module, registered_modules
from torchrl_sc.population import Population
from torchrl_sc.trainers.hooks import EvolutionHook
from torchrl_sc.trainers.ranking import ExplorationHook, ranking_of

__all__ = ["GenerationLogHook", "TestEpisodesHook", "run_timings"]

TIMED = ("env", "surrogate", "accuracy", "updates", "evolution", "test", "logging")


def run_timings(trainer: Any) -> dict[str, float]:
    """Accumulated seconds of the run by stage (those of :data:`TIMED` that ran), summed
    over the trainer's own (``trainer.timings``: its gradient updates) and its registered
    hooks' ``timings``.

    Examples:
        >>> from types import SimpleNamespace
        >>> hook = SimpleNamespace(timings={"env": 1.5})
        >>> run_timings(SimpleNamespace(timings={"updates": 2.0}, _modules={"a": hook}))["env"]
        1.5
    """
    totals: dict[str, float] = {}
    sources = [trainer, *registered_modules(trainer, lambda m: isinstance(getattr(m, "timings", None), dict))]
    for source in sources:
        for key, value in getattr(source, "timings", {}).items():
            totals[key] = totals.get(key, 0.0) + float(value)
    return totals


class TestEpisodesHook(TrainerHookBase):
    """``post_steps_log``: test episodes of the champion and of the RL actor.

    Each champion (the best individual of a real evaluation) is tested once, at the first
    due generation after the evaluation that made it, as in the authors' SERL scripts:
    a surrogate-ranked generation makes no champion and re-tests none, so variants with
    more generations per frame (GC) do not get more draws of the same champion. The RL
    actor (without noise) and, for CEM, the search distribution's mean change every
    generation and are tested at every due generation. Each test is the mean return of
    ``episodes`` episodes (ERL / the paper: 5) on a separate :class:`PopulationCollector`;
    test episodes are not stored and not counted as training frames. Logs
    ``eval/champion_return``, ``eval/rl_return``, ``eval/mu_return`` and
    ``eval/final_score``: the mean of the latest ``final_window`` champion tests (the
    authors' ``Tracker`` averages the last 10), the run's headline score.

    The champion is the trainer's :class:`~torchrl_sc.trainers.ranking.RankHook`'s record
    (for RL alone, without a ranking, the RL actor is the champion).

    Args:
        collector: a :class:`PopulationCollector` reserved for tests.

    Keyword Args:
        rl_actor: the RL actor (``None`` for EA alone).
        episodes: test episodes per policy.
        every: test period in generations (the last generation is always due).
        mean_policy: returns the search distribution's mean as a one-individual
            population (CEM: logged as ``eval/mu_return``, CEM-RL's reported score).
        final_window: champion tests averaged into ``eval/final_score``.

    Examples:
        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> trainer.train()
        >>> len(trainer.test_hook.champion_tests) >= 1, trainer.test_hook.final_score is not None
        (True, True)
    """

    __test__ = False  # not a pytest test class, whatever its name

    def __init__(
        self,
        collector: PopulationCollector,
        *,
        rl_actor: TensorDictModule | None = None,
        episodes: int = TABLE2.test_episodes,
        every: int = 1,
        mean_policy: Callable[[], Population] | None = None,
        final_window: int = TABLE2.final_window,
    ) -> None:
        checks.check("test_episodes", episodes)
        checks.check("eval_every", every)
        if final_window < 1:
            raise ValueError(f"final_window must be >= 1, got {final_window}")
        self.collector = collector
        self.rl_actor = rl_actor
        self.episodes = episodes
        self.every = every
        self.mean_policy = mean_policy
        self.final_window = final_window
        self.trainer: Any = None
        self.generation = 0
        self.frames = 0  # test-episode frames: never training frames
        self.history: list[dict[str, float]] = []
        self.champion_tests: list[float] = []
        self.tested_champion_generation = 0
        self.last: dict[str, float] = {}
        self.timings: dict[str, float] = defaultdict(float)

    def due(self) -> bool:
        last_gen = self.trainer is not None and self.trainer.collected_frames >= self.trainer.total_frames
        return self.generation % self.every == 0 or last_gen

    @property
    def final_score(self) -> float | None:
        """Mean of the latest ``final_window`` champion tests (``None`` before the first)."""
        if not self.champion_tests:
            return None
        window = self.champion_tests[-self.final_window :]
        return float(sum(window) / len(window))

    @property
    def max_champion_return(self) -> float | None:
        """The highest champion test (biased upwards as a score: a maximum of noisy tests)."""
        return max(self.champion_tests) if self.champion_tests else None

    def run(self) -> dict[str, float]:
        """Run the due test episodes now and return ``{metric: value}``: the champion's
        only if it has not been tested yet."""
        ranking = ranking_of(self.trainer) if self.trainer is not None else None
        record = ranking.record if ranking is not None else None
        out: dict[str, float] = {}
        t0 = time.perf_counter()
        frames = 0
        if record is not None and record.champion is not None and record.generation > self.tested_champion_generation:
            res = self.collector.evaluate(record.champion, self.episodes, store=False)
            out["eval/champion_return"] = float(res.fitness[0])
            self.tested_champion_generation = record.generation
            frames += res.frames
        if self.rl_actor is not None:
            res = self.collector.rollout(self.rl_actor, self.episodes, store=False)
            out["eval/rl_return"] = float(res.fitness[0])
            frames += res.frames
            if record is None or record.champion is None:  # RL alone: the RL actor is the champion
                out["eval/champion_return"] = out["eval/rl_return"]
        if self.mean_policy is not None:
            res = self.collector.evaluate(self.mean_policy(), self.episodes, store=False)
            out["eval/mu_return"] = float(res.fitness[0])
            frames += res.frames
        self.timings["test"] += time.perf_counter() - t0
        self.frames += frames
        return out

    def __call__(self, batch: TensorDictBase) -> dict[str, Any] | None:
        self.generation += 1
        if not self.due():
            return None
        out = self.run()
        self.last = out
        champ = out.get("eval/champion_return")
        if champ is not None:
            self.champion_tests.append(champ)
            out["eval/final_score"] = self.final_score  # type: ignore[assignment]
        row = {"generation": self.generation, **out}
        if self.trainer is not None:
            row["frames"] = self.trainer.collected_frames
        self.history.append(row)
        if champ is not None and self.trainer is not None and self.trainer.progress_bar:
            self.trainer._pbar_str["test"] = champ  # type: ignore[attr-defined]
        return dict(out)

    def register(self, trainer: Trainer, name: str = "test_episodes") -> None:
        self.trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        return {
            "collector": self.collector.state_dict(),
            "generation": self.generation,
            "frames": self.frames,
            "champion_tests": list(self.champion_tests),
            "tested_champion_generation": self.tested_champion_generation,
            "history": list(self.history),
            "timings": dict(self.timings),
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.collector.load_state_dict(state_dict["collector"])
        self.generation = int(state_dict["generation"])
        self.frames = int(state_dict["frames"])
        self.timings.clear()
        self.timings.update(state_dict["timings"])
        self.champion_tests = [float(v) for v in state_dict["champion_tests"]]
        self.tested_champion_generation = int(state_dict["tested_champion_generation"])
        self.history = list(state_dict["history"])


class GenerationLogHook(TrainerHookBase):
    """``post_steps_log``: the generation's metrics, the progress bar and a CSV curve.

    Metric names are fixed: ``train/frames``, ``train/generation``, ``train/pop_frames``,
    ``train/rl_frames``, ``train/updates``, ``train/real`` (1 when the generation was
    ranked by real episodes, 0 when by the surrogate), ``pop/best_fitness`` and
    ``pop/mean_fitness`` (real episode returns: only in generations ranked for real),
    ``sc/best_q`` and ``sc/mean_q`` (surrogate fitness, mean Q-values, where a control
    computed it), ``rl/explore_return``, ``rl/elite_rate``, ``rl/selected_rate``,
    ``rl/discarded_rate``, ``time/{env,surrogate,accuracy,updates,evolution,test,logging,total}``
    (accumulated seconds) and ``time/fps``.

    The CSV row (:class:`~torchrl_sc.logs.ProgressCSV`) has the same split:
    ``real`` (1 / 0), ``best_fitness`` (real, empty in a surrogate generation) and ``best_q``
    (surrogate, empty where none was computed). The progress bar shows the latest real ``best`` and, with a control, the surrogate
    generations' share ``sur``.

    It reads the generation from the trainer's hooks (found among its registered modules):
    the ranking (:class:`~torchrl_sc.trainers.ranking.RankHook`: fitness, real or
    surrogate, ``sc/*``), the exploration episodes, the evolution step (RL roles), the
    other hooks' ``metrics`` and everyone's ``timings`` (:func:`run_timings`).

    Keyword Args:
        csv_path: where to write one row per generation (``None``: no file).
        test_hook: the :class:`TestEpisodesHook` whose latest results go in the CSV row.

    Examples:
        >>> from torchrl_sc import make_erl_trainer
        >>> trainer = make_erl_trainer(env="Hopper-v5", frames=100, pop_size=3, progress_bar=False)
        >>> trainer.train()
        >>> trainer.log_hook.generation >= 1, trainer.log_hook.csv is None  # no run folder: no progress.csv
        (True, True)
    """

    def __init__(self, *, csv_path: str | Path | None = None, test_hook: TestEpisodesHook | None = None) -> None:
        self.csv = ProgressCSV(csv_path) if csv_path is not None else None
        self.test_hook = test_hook
        self.trainer: Any = None
        self.generation = 0
        self.timings: dict[str, float] = defaultdict(float)
        self.t_start = time.perf_counter()
        self.total_pop_frames = 0
        self.total_rl_frames = 0
        self.last_real_best: float | None = None

    def __call__(self, batch: TensorDictBase) -> dict[str, Any]:
        t0 = time.perf_counter()
        self.generation += 1
        trainer = self.trainer
        ranking = ranking_of(trainer)
        exploration = registered_module(trainer, lambda m: isinstance(m, ExplorationHook))
        evolution = registered_module(trainer, lambda m: isinstance(m, EvolutionHook))
        td = ranking.td if ranking is not None else None
        real = td is None or bool(td.get("real").all())
        self.total_pop_frames += ranking.frames if ranking is not None else 0
        self.total_rl_frames += exploration.frames if exploration is not None else 0
        frames = trainer.collected_frames
        elapsed = self.elapsed()
        metrics: dict[str, Any] = {
            "train/frames": frames,
            "train/generation": self.generation,
            "train/pop_frames": self.total_pop_frames,
            "train/rl_frames": self.total_rl_frames,
            "train/real": int(real),
            "time/total": elapsed,
            "time/fps": frames / max(elapsed, 1e-9),
            # TorchRL's count of optimisation steps (no public accessor): one per gradient update
            "train/updates": int(getattr(trainer, "_optim_count", 0)),
        }
        spent = run_timings(trainer)
        for key in TIMED:
            metrics[f"time/{key}"] = spent.get(key, 0.0)
        if td is not None and real:
            fitness = td.get("fitness")
            self.last_real_best = float(fitness.max())
            metrics["pop/best_fitness"] = self.last_real_best
            metrics["pop/mean_fitness"] = float(fitness.mean())
        if td is not None and "surrogate_fitness" in td.keys():
            sf = td.get("surrogate_fitness")
            q = sf[torch.isfinite(sf)]  # IC: an unscored elite is NaN
            if q.numel():
                metrics["sc/best_q"] = float(q.max())
                metrics["sc/mean_q"] = float(q.mean())
        if exploration is not None and exploration.explore_return is not None:
            metrics["rl/explore_return"] = exploration.explore_return
        for module in registered_modules(trainer, lambda m: isinstance(getattr(m, "metrics", None), dict)):
            metrics.update(module.metrics)
        roles = evolution.rl_roles if evolution is not None else {}
        total_roles = sum(roles.values())
        if total_roles:
            for role, count in roles.items():
                metrics[f"rl/{role}_rate"] = count / total_roles
        if trainer.progress_bar:
            self._show(trainer._pbar_str, metrics)  # type: ignore[attr-defined]
        self._write_csv(metrics)
        self.timings["logging"] += time.perf_counter() - t0
        return metrics

    def elapsed(self) -> float:
        """Wall-clock seconds of the run so far, over all its sessions (resumes included)."""
        return time.perf_counter() - self.t_start

    def _show(self, bar: dict[str, Any], metrics: dict[str, Any]) -> None:
        """The progress bar's generation, latest real ``best`` and surrogate share ``sur``."""
        bar["gen"] = self.generation
        if self.last_real_best is not None:
            bar["best"] = self.last_real_best
        if "sc/surrogate_share" in metrics:
            bar["sur"] = float(metrics["sc/surrogate_share"])

    def _write_csv(self, metrics: dict[str, Any]) -> None:
        if self.csv is None:
            return
        hook = self.test_hook
        tested = hook is not None and hook.history and hook.history[-1]["generation"] == hook.generation
        self.csv.write(metrics, hook.last if tested else {})  # type: ignore[union-attr]

    def close(self) -> None:
        if self.csv is not None:
            self.csv.close()

    def register(self, trainer: Trainer, name: str = "generation_log") -> None:
        self.trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_op("shutdown", self.close)
        trainer.register_module(name, self)

    def state_dict(self) -> dict[str, Any]:
        csv_size = self.csv.size() if self.csv is not None else None
        return {
            "generation": self.generation,
            "timings": dict(self.timings),
            "pop_frames": self.total_pop_frames,
            "rl_frames": self.total_rl_frames,
            "last_real_best": self.last_real_best,
            "elapsed": time.perf_counter() - self.t_start,
            "csv_size": csv_size,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore the totals and the wall clock; ``progress.csv`` continues from the
        checkpoint's row (later rows, written by a killed run, are dropped)."""
        self.generation = int(state_dict["generation"])
        self.timings.clear()
        self.timings.update(state_dict["timings"])
        self.total_pop_frames = int(state_dict["pop_frames"])
        self.total_rl_frames = int(state_dict["rl_frames"])
        self.last_real_best = state_dict.get("last_real_best")
        self.t_start = time.perf_counter() - float(state_dict.get("elapsed", 0.0))
        if self.csv is not None:
            self.csv.resume(state_dict.get("csv_size"))
