"""Reading a sweep folder: its run folders and their logs, grouped into replicates.

A *run folder* holds ``config.json`` and ``progress.csv`` (``torchrl-sc train`` writes it);
a *sweep folder* is any folder with run folders somewhere below it. Runs are grouped by
env, algorithm and every option that differs between runs of that env and algorithm
(seeds and bookkeeping options such as ``log_dir`` aside): the seeds of a group are its
replicates. Unfinished runs (no ``summary.json`` with ``"status": "completed"``, e.g. one
still being written) are read as far as they go; a half-written last CSV line (no newline yet) is skipped.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_sc.configs.algorithms import ALGORITHMS, variant
from torchrl_sc.lab.provenance import run_commits
from torchrl_sc.lab.runfolder import complete_lines

_log = logging.getLogger(__name__)

__all__ = ["Group", "Run", "find_runs", "group_runs"]

# options that say where and how a run was logged or executed, not what it computed
BOOKKEEPING = frozenset(
    {
        "seed",
        "log_dir",
        "logger",
        "progress_bar",
        "checkpoint_every",
        "threads",
        "device",
        "backend",
        "fast",  # run folders written before backend= replaced fast=
        "native_kernels",
        "compile",
    }
)


def _float(text: str) -> float:
    try:
        return float(text) if text != "" else math.nan
    except ValueError:
        return math.nan


def _finished_text(path: Path) -> str:
    """A log's finished lines ("" when it cannot be read): a line still being written is
    left out, even one cut inside its last field."""
    try:
        return complete_lines(path.read_text(errors="replace"))
    except OSError:
        return ""


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


@dataclass
class Run:
    """One run folder's logs.

    Attributes:
        path: the run folder.
        config: its ``config.json``.
        summary: its ``summary.json`` (``None`` while it runs).
        timing: its ``timing.json`` (``None`` while it runs).

    Examples:
        >>> Run(Path("r"), {"env": "Hopper-v5", "algo": "erl", "seed": 1, "frames": 100}).label
        'Hopper-v5 erl seed 1'
    """

    path: Path
    config: dict[str, Any]
    summary: dict[str, Any] | None = None
    timing: dict[str, Any] | None = None
    _scalars: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    @classmethod
    def load(cls, path: str | Path) -> Run:
        """Read the run folder ``path`` (``config.json`` must parse)."""
        p = Path(path)
        config = _read_json(p / "config.json")
        if config is None:
            raise ValueError(f"{p}/config.json cannot be read")
        return cls(p, config, _read_json(p / "summary.json"), _read_json(p / "timing.json"))

    @property
    def env(self) -> str:
        return str(self.config.get("env", "?"))

    @property
    def algo(self) -> str:
        return str(self.config.get("algo", "?"))

    @property
    def seed(self) -> int:
        return int(self.config.get("seed", 0))

    @property
    def label(self) -> str:
        return f"{self.env} {self.algo} seed {self.seed}"

    @property
    def budget(self) -> int:
        """The frames the run was configured for."""
        return int(self.config.get("frames", 0))

    @property
    def status(self) -> str:
        """``completed``, ``interrupted``, ``failed`` (from ``summary.json``) or ``running``
        (no summary yet: in progress, or killed without one)."""
        return str(self.summary.get("status", "running")) if self.summary else "running"

    @property
    def resumed_since_summary(self) -> bool:
        """``progress.csv`` was written after ``summary.json``: a session resumed the run
        since its last summary (which, with ``timing.json``, is the previous session's)."""
        try:
            return (self.path / "progress.csv").stat().st_mtime > (self.path / "summary.json").stat().st_mtime
        except OSError:
            return False

    @property
    def finished(self) -> bool:
        return self.status == "completed"

    @property
    def commits(self) -> list[str]:
        """The code's commits where the run recorded them: every session's from
        ``sessions.json`` (:func:`torchrl_sc.lab.provenance.record_session`), else a ``commit`` /
        ``git_commit`` in ``config.json``, ``summary.json`` or ``timing.json``."""
        found = run_commits(self.path)
        if found:
            return found
        for data in (self.config, self.summary or {}, self.timing or {}):
            for key in ("commit", "git_commit", "code_commit"):
                if data.get(key):
                    return [str(data[key])]
        return []

    def options(self) -> dict[str, Any]:
        """The flattened config (``sc.x``, ...) without :data:`BOOKKEEPING` options."""
        return {k: v for k, v in _flatten(self.config).items() if k not in BOOKKEEPING}

    @cached_property
    def progress(self) -> dict[str, np.ndarray]:
        """``progress.csv`` as float columns (empty cells NaN); rows that do not parse, and
        a last line without its newline (a run writing it), are skipped."""
        rows: list[dict[str, str]] = []
        reader = csv.DictReader(io.StringIO(_finished_text(self.path / "progress.csv")))
        fields = reader.fieldnames or []
        for row in reader:
            if None in row or any(row.get(k) is None for k in fields):
                continue
            if not row.get("frames") or math.isnan(_float(row["frames"])):
                continue
            rows.append(row)
        return {k: np.array([_float(r[k]) for r in rows], dtype=float) for k in fields}

    @property
    def frames(self) -> int:
        """Training frames reached (the last ``progress.csv`` row)."""
        f = self.progress.get("frames")
        return int(f[-1]) if f is not None and f.size else 0

    def curve(self, column: str) -> tuple[np.ndarray, np.ndarray]:
        """``(frames, values)`` of a ``progress.csv`` column, empty cells dropped."""
        f, v = self.progress.get("frames"), self.progress.get(column)
        if f is None or v is None:
            return np.empty(0), np.empty(0)
        keep = np.isfinite(v)
        return f[keep], v[keep]

    def scalar(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(steps, values)`` of ``scalars/<name>.csv`` (rows ``step,value``: the step is
        the frame count); empty when the run did not log it."""
        if name not in self._scalars:
            steps, values = [], []
            for row in csv.reader(io.StringIO(_finished_text(self.path / "scalars" / f"{name}.csv"))):
                if len(row) == 2:
                    s, v = _float(row[0]), _float(row[1])
                    if math.isfinite(s):
                        steps.append(s)
                        values.append(v)
            self._scalars[name] = (np.array(steps, dtype=float), np.array(values, dtype=float))
        return self._scalars[name]


@dataclass
class Group:
    """The replicates (seeds) of one env, algorithm and set of options.

    Attributes:
        env: gymnasium id.
        algo: algorithm.
        options: the options that tell this group from the others of its env and algo.
        runs: its runs, by seed.

    Examples:
        >>> Group("Hopper-v5", "serl-g", (("sc.x", 0.2),), []).label
        'serl-g sc.x=0.2'
    """

    env: str
    algo: str
    options: tuple[tuple[str, Any], ...]
    runs: list[Run]

    @property
    def label(self) -> str:
        return " ".join([self.algo, *(f"{k}={v}" for k, v in self.options)])

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]

    @property
    def finished(self) -> bool:
        return all(r.finished for r in self.runs)

    @property
    def reference(self) -> str:
        """The ``algo`` whose plain group this group's final scores are compared with: its
        family's hybrid without SC, as Table 4 pairs them (ERL for ERL, SERL-G/I, DDPG and the
        GA; PDERL for SPDERL-G/I; CEM-RL for SCEM-RL-G/I, TD3 and sep-CEM). An ``algo`` outside
        the algorithm table is compared with ERL.

        Examples:
            >>> Group("Hopper-v5", "spderl-i", (), []).reference, Group("Hopper-v5", "td3", (), []).reference
            ('pderl', 'cemrl')
        """
        spec = ALGORITHMS.get(self.algo)
        return variant(spec.family, None) if spec else "erl"

    @property
    def baseline(self) -> bool:
        """A family's plain hybrid (ERL, PDERL or CEM-RL, without options): the reference of
        its family's probability of improvement (:attr:`reference`)."""
        return self.algo == self.reference and not self.options


def find_runs(sweep_dir: str | Path) -> list[Run]:
    """Every run folder under ``sweep_dir`` (itself included), sorted by path; folders
    inside a run folder (``checkpoints/``, ...) are not searched.

    Args:
        sweep_dir: the sweep folder.

    Examples:
        >>> import tempfile
        >>> find_runs(tempfile.mkdtemp())
        []
    """
    root = Path(sweep_dir)
    runs: list[Run] = []
    stack = [root]
    while stack:
        d = stack.pop()
        if (d / "config.json").is_file() and (d / "progress.csv").is_file():
            try:
                runs.append(Run.load(d))
            except ValueError as err:  # a config.json being written, or damaged: say so, go on
                _log.warning("skipping run folder %s: %s", d, err)
            continue
        try:
            stack.extend(sorted((p for p in d.iterdir() if p.is_dir() and not p.is_symlink()), reverse=True))
        except OSError:
            continue
    return sorted(runs, key=lambda r: str(r.path))


def _defaults() -> dict[str, Any]:
    """``TrainConfig``'s defaults, flattened like :meth:`Run.options` (``None``: resolved per
    env from the presets)."""
    from torchrl_sc.configs.train import TrainConfig  # torch-free

    return _flatten(TrainConfig().to_dict())


def _hashable(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def group_runs(runs: list[Run]) -> list[Group]:
    """Group ``runs`` into replicates: same env, same algo, and the same value of every
    option that varies between runs of that env and algo (an option missing from some runs'
    ``config.json``, written before it existed, counts as its default there; one without a
    default, resolved from the presets, varies only if the runs that have it disagree).

    Args:
        runs: from :func:`find_runs`.

    Examples:
        >>> cfg = lambda s, x: {"env": "Hopper-v5", "algo": "serl-g", "seed": s, "sc": {"x": x}}
        >>> runs = [Run(Path(str(i)), cfg(s, x)) for i, (s, x) in enumerate([(0, 0.2), (1, 0.2), (0, 0.6)])]
        >>> [(g.label, g.seeds) for g in group_runs(runs)]
        [('serl-g sc.x=0.2', [0, 1]), ('serl-g sc.x=0.6', [0])]
    """
    by_pair: dict[tuple[str, str], list[Run]] = {}
    for r in runs:
        by_pair.setdefault((r.env, r.algo), []).append(r)
    groups: list[Group] = []
    defaults = _defaults()
    for (env, algo), members in by_pair.items():
        opts = [r.options() for r in members]
        keys = sorted({k for o in opts for k in o})
        # a key only some runs have (an option added by a later commit of a sweep that spans
        # commits): those without it ran with its default, where it has one; where it has
        # none (resolved from the presets), they match any value
        opts = [{k: o.get(k, defaults.get(k)) for k in keys if k in o or defaults.get(k) is not None} for o in opts]
        varying = [k for k in keys if len({repr(o[k]) for o in opts if k in o}) > 1]
        split: dict[tuple, list[Run]] = {}
        for r, o in zip(members, opts):
            split.setdefault(tuple((k, _hashable(o.get(k))) for k in varying), []).append(r)
        for options, rs in split.items():
            groups.append(Group(env, algo, options, sorted(rs, key=lambda r: (r.seed, str(r.path)))))
    return sorted(groups, key=lambda g: (g.env, _algo_order(g.algo), repr(g.options)))


# the paper's order: baselines, then ERL and its S-variants, PDERL's, CEM-RL's
_ORDER = [
    "ddpg",
    "td3",
    "ga",
    "cem",
    "erl",
    "serl-g",
    "serl-i",
    "pderl",
    "spderl-g",
    "spderl-i",
    "cemrl",
    "scemrl-g",
    "scemrl-i",
]


def _algo_order(algo: str) -> int:
    return _ORDER.index(algo) if algo in _ORDER else len(_ORDER)
