"""A sweep's grid: ``key=a,b`` command-line options expanded into named, validated runs.

Every combination is checked by :meth:`~torchrl_sc.configs.train.TrainConfig.validate`
before anything is written; a bad value is a :class:`~torchrl_sc.configs.checks.ConfigError`
whose one line names the option, the accepted range and the run.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_sc.configs.checks import ConfigError, check
from torchrl_sc.configs.options import NESTED
from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.configs.presets import env_preset
from torchrl_sc.configs.train import TrainConfig
from torchrl_sc.lab.provenance import source_commit
from torchrl_sc.lab.sweep.experiments import EXPERIMENTS, PAPER_FRAMES, Experiment
from torchrl_sc.lab.sweep.options import read_args

__all__ = [
    "RunSpec",
    "SweepPlan",
    "check_run_folders",
    "check_same_sweep",
    "expand_grid",
    "parse_sweep_args",
    "run_name",
]

NAME_KEYS = ("env", "algo", "seed")  # always in a run's name, in this order


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep.

    Args:
        name: its folder name under the sweep folder (``{env}__{algo}__{seed}`` plus
            ``__key=value`` for every other option that varies across the sweep).
        overrides: its ``key=value`` train options, canonical (``0.60`` is ``0.6``).
    """

    name: str
    overrides: tuple[str, ...]

    @property
    def options(self) -> dict[str, str]:
        """The overrides as a ``{key: value}`` mapping."""
        return option_dict(self.overrides)


def option_dict(overrides: Iterable[str]) -> dict[str, str]:
    """``key=value`` options as ``{key: value}`` (a later key wins; ``key`` alone maps to ``""``).

    Examples:
        >>> option_dict(["frames=1000", "sc.x=0.6"])
        {'frames': '1000', 'sc.x': '0.6'}
    """
    return dict(o.split("=", 1) if "=" in o else (o, "") for o in overrides)


@dataclass
class SweepPlan:
    """A parsed, validated sweep: where it goes, its runs and how to run them."""

    sweep_dir: Path
    runs: list[RunSpec]
    blocks: list[dict[str, list[str]]]
    experiment: str | None = None
    workers: int = 1
    runner: str = "local"
    address: str | None = None
    refresh: float = 30.0
    retry_failed: bool = False
    args: list[str] = field(default_factory=list)
    budgets: dict[str, int] = field(default_factory=dict)
    configs: dict[str, dict[str, Any]] = field(default_factory=dict)

    def resume_command(self) -> str:
        """The command that continues this sweep (its options, ``sweep_dir`` explicit)."""
        args = [a for a in self.args if not a.startswith("sweep_dir=")]
        return " ".join(["torchrl-sc sweep", f"sweep_dir={self.sweep_dir}", *args])

    def to_json(self) -> dict[str, Any]:
        """What ``sweep.json`` holds: the grid, every run's options and resolved config, the commit."""
        return {
            "experiment": self.experiment,
            "grid": self.blocks,
            "sweep_options": {
                "workers": self.workers,
                "runner": self.runner,
                "address": self.address,
                "retry_failed": self.retry_failed,
            },
            "command": self.resume_command(),
            "commit": source_commit(),
            "runs": {r.name: {"options": list(r.overrides), "config": self.configs.get(r.name)} for r in self.runs},
        }


def _field_type(key: str) -> str:
    group, _, sub = key.partition(".")
    if sub and group in NESTED:
        kinds = {f.name: str(f.type) for f in dataclasses.fields(NESTED[group])}
        return kinds.get(sub, "str")
    return {f.name: str(f.type) for f in dataclasses.fields(TrainConfig)}.get(key, "str")


def _canonical(key: str, text: str) -> str:
    """``text`` as the option's parsed value would print (``0.60`` -> ``0.6``, ``yes`` -> ``true``)."""
    if text == PAPER_FRAMES and key == "frames":
        return text
    value = getattr(parse_overrides([f"{key}={text}"]), key.split(".")[0])
    if "." in key:
        value = getattr(value, key.split(".", 1)[1])
    if isinstance(value, bool):
        return "true" if value else "false"
    return "none" if value is None else str(value)


def run_name(options: dict[str, str], varying: list[str]) -> str:
    """The folder name of a run: ``{env}__{algo}__{seed}`` then ``__key=value`` for each
    option in ``varying``.

    Examples:
        >>> run_name({"env": "Hopper-v5", "algo": "erl", "seed": "1", "sc.x": "0.2"}, ["sc.x"])
        'Hopper-v5__erl__1__sc.x=0.2'
    """
    parts = [options[k] for k in NAME_KEYS] + [f"{k}={options.get(k, 'default')}" for k in varying]
    return "__".join(p.replace("/", "-").replace(":", "-") for p in parts)


def expand_grid(blocks: list[dict[str, list[str]]]) -> list[RunSpec]:
    """The runs of grid ``blocks`` (the union of each block's cartesian product, duplicates
    dropped), named by :func:`run_name`; ``frames=paper`` becomes the env's paper budget.

    Examples:
        >>> runs = expand_grid([{"env": ["Hopper-v5"], "algo": ["erl", "serl-g"], "seed": ["0"], "sc.x": ["0.2", "0.6"]}])
        >>> [r.name for r in runs][:2]
        ['Hopper-v5__erl__0__sc.x=0.2', 'Hopper-v5__erl__0__sc.x=0.6']
        >>> runs[0].overrides
        ('env=Hopper-v5', 'algo=erl', 'seed=0', 'sc.x=0.2')
    """
    combos: list[dict[str, str]] = []
    for block in blocks:
        keys = [*NAME_KEYS, *(k for k in block if k not in NAME_KEYS)]
        for values in itertools.product(*(block[k] for k in keys)):
            combo = dict(zip(keys, values))
            if combo.get("frames") == PAPER_FRAMES:
                combo["frames"] = str(env_preset(combo["env"]).frames)
            if combo not in combos:
                combos.append(combo)
    # a key is in the names when it takes more than one value (or is absent somewhere) over
    # the explicit grid; the paper budget follows the env and needs no name of its own
    keys_seen = list(dict.fromkeys(k for b in blocks for k in b if k not in NAME_KEYS))
    varying = [
        k
        for k in keys_seen
        if len({v for b in blocks for v in b.get(k, ["<absent>"])}) > 1 and not (k == "frames" and _paper_only(blocks))
    ]
    runs = [RunSpec(run_name(c, varying), tuple(f"{k}={v}" for k, v in c.items())) for c in combos]
    return runs


def _paper_only(blocks: list[dict[str, list[str]]]) -> bool:
    return all(b.get("frames") == [PAPER_FRAMES] for b in blocks)


def _grid_blocks(sweep: dict[str, Any], train: dict[str, list[str]]) -> list[dict[str, list[str]]]:
    """The grid's blocks: the experiment's (or one), the command line's train options over
    them, the seeds, env and algo filled in, every value canonical."""
    experiment: Experiment | None = EXPERIMENTS.get(sweep.get("experiment", ""))
    seeds = sweep.get("seeds", experiment.seeds if experiment else 1)
    base = [{k: list(v) for k, v in b.items()} for b in experiment.blocks] if experiment else [{}]
    blocks = []
    for block in base:
        block |= train  # the command line replaces the preset's values
        block.setdefault("seed", [str(s) for s in range(seeds)])
        for key in ("env", "algo"):
            block.setdefault(key, [str(getattr(TrainConfig, key))])
        blocks.append(block)
    for block in blocks:  # canonical values, once per option
        for key, values in block.items():
            try:
                canon = [_canonical(key, v) for v in values]
            except ConfigError as err:
                raise ConfigError(f"{err}") from None
            if len(set(canon)) != len(canon):
                raise ConfigError(f"{key}: a value is listed twice in {','.join(values)!r}")
            block[key] = canon
    return blocks


def parse_sweep_args(args: list[str]) -> SweepPlan:
    """Parse and validate ``torchrl-sc sweep`` options; nothing is written.

    Raises:
        ConfigError: one line naming the bad option (for a train option: and the run).

    Examples:
        >>> plan = parse_sweep_args(["algo=erl,serl-g", "env=Hopper-v5", "seeds=2", "frames=3000"])
        >>> [r.name for r in plan.runs]
        ['Hopper-v5__erl__0', 'Hopper-v5__erl__1', 'Hopper-v5__serl-g__0', 'Hopper-v5__serl-g__1']
        >>> parse_sweep_args(["workers=0"])
        Traceback (most recent call last):
        ...
        torchrl_sc.configs.checks.ConfigError: workers: must be an integer >= 1, got '0'
    """
    sweep, train = read_args(args)
    blocks = _grid_blocks(sweep, train)
    sweep_dir = Path(sweep.get("sweep_dir") or Path("sweeps") / (sweep.get("experiment") or "grid")).expanduser()
    runs = expand_grid(blocks)
    plan = SweepPlan(
        sweep_dir=sweep_dir.absolute(),
        runs=runs,
        blocks=blocks,
        experiment=sweep.get("experiment"),
        workers=sweep.get("workers", 1),
        runner=sweep.get("runner", "local"),
        address=sweep.get("address"),
        refresh=sweep.get("refresh", 30.0),
        retry_failed=sweep.get("retry_failed", False),
        args=list(args),
    )
    _validate_runs(plan)
    return plan


def ray_device(device: str) -> str:
    """The device a run of a Ray sweep gets: its task reserves one GPU for ``cuda`` and none
    otherwise, and Ray hides the GPUs from a task that reserved none, so ``auto`` runs on the
    CPU there; the task sees only its own GPU, so ``cuda:N`` for N > 0 cannot exist.

    Raises:
        ConfigError: ``cuda:N`` with N > 0.

    Examples:
        >>> ray_device("auto"), ray_device("cuda:0")
        ('cpu', 'cuda:0')
    """
    if device.startswith("cuda:") and device != "cuda:0":
        raise ConfigError(f"device: with runner=ray each run's task sees its one GPU only; use cuda, got {device!r}")
    return "cpu" if device == "auto" else device


def _validate_runs(plan: SweepPlan) -> None:
    """Every run's options through TrainConfig's checks (and its resolved config and budget).

    With ``runner=ray`` a run's device is checked where its task runs (the driver may have
    no GPU, its workers do): here only its spelling, and :func:`ray_device`."""
    on_ray = plan.runner == "ray"
    checked: dict[tuple[str, ...], tuple[dict[str, Any], int]] = {}
    for run in plan.runs:
        key = tuple(o for o in run.overrides if not o.startswith("seed="))
        if key not in checked:  # the seed changes nothing that validate() checks beyond its range
            try:
                cfg = parse_overrides([*run.overrides, f"log_dir={plan.sweep_dir}", "progress_bar=false"])
                cfg = cfg.validate(device_here=not on_ray).resolved(device_here=not on_ray)
                if on_ray:
                    cfg = dataclasses.replace(cfg, device=ray_device(cfg.device))
            except ConfigError as err:
                raise ConfigError(f"{err} (run {run.name})") from None
            checked[key] = (cfg.to_dict(), cfg.frames)
        config, frames = checked[key]
        seed = int(run.options["seed"])
        try:
            check("seed", seed)  # the one rule of TrainConfig's seed
        except ConfigError as err:
            raise ConfigError(f"{err} (run {run.name})") from None
        plan.configs[run.name] = config | {"seed": seed}
        plan.budgets[run.name] = frames


def check_same_sweep(plan: SweepPlan) -> None:
    """A sweep folder holds one grid: re-running may add runs, never change or drop one.

    Raises:
        ConfigError: ``sweep.json`` there lists a run this plan lacks, or gives it other options.
    """
    path = plan.sweep_dir / "sweep.json"
    if not path.exists():
        if plan.sweep_dir.exists() and not plan.sweep_dir.is_dir():
            raise ConfigError(f"sweep_dir: must be a folder, got {str(plan.sweep_dir)!r}: it is a file")
        return
    try:
        old = json.loads(path.read_text())["runs"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"sweep_dir: {path} cannot be read ({err})") from None
    mine = {r.name: list(r.overrides) for r in plan.runs}
    for name, entry in old.items():
        if name not in mine:
            raise ConfigError(
                f"sweep_dir: {plan.sweep_dir} holds another sweep (its run {name} is not in this grid); "
                "give another sweep_dir, or the same grid (a re-run may only add runs)"
            )
        if option_dict(entry.get("options", [])) != option_dict(mine[name]):  # the same options in any order
            raise ConfigError(
                f"sweep_dir: {plan.sweep_dir} holds run {name} with options {' '.join(entry.get('options', []))}, "
                f"this grid gives it {' '.join(mine[name])}; give another sweep_dir"
            )


def _shown(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return "none" if value is None else str(value)


def check_run_folders(plan: SweepPlan) -> None:
    """A run folder already in the sweep folder must hold the run its name stands for: every
    option of the grid equal in its ``config.json`` (so that a folder moved in from
    elsewhere, or left by an older grid, is never resumed as another run).

    Raises:
        ConfigError: the first run folder whose ``config.json`` gives an option another value.
    """
    for run in plan.runs:
        path = plan.sweep_dir / run.name / "config.json"
        if not path.is_file():
            continue
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise ConfigError(f"sweep_dir: {path} cannot be read ({err}); move the folder away") from None
        resolved = plan.configs.get(run.name, {})
        for key, value in run.options.items():
            group, _, sub = key.partition(".")
            have = config.get(group, {}).get(sub) if sub else config.get(key)
            # config.json holds the resolved values (device=auto: the device it picked)
            want = resolved.get(group, {}).get(sub, value) if sub else resolved.get(key, value)
            if _shown(have) != _shown(want):
                raise ConfigError(
                    f"sweep_dir: {path.parent} holds a run with {key}={_shown(have)}, this grid gives it {key}={_shown(want)}; "
                    "move the folder away or give another sweep_dir"
                )
