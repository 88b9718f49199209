"""``torchrl-sc report SWEEP_DIR``: ``report.md`` and its PNG figures for a sweep folder.

:func:`write_report` is the Python API, :func:`report_command` the command line's (parse,
validate everything, then write; bad input is one line and exit code 2, nothing written).
The sections are built by :mod:`~torchrl_sc.lab.report.sections`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from torchrl_sc.configs.checks import parse_int, split_command
from torchrl_sc.lab.report.runs import Run, find_runs, group_runs
from torchrl_sc.lab.report.stats import RLIABLE_HINT, ReportDependencyError

__all__ = ["REPORT_HELP", "REPORT_OPTIONS", "ReportError", "parse_report_args", "report_command", "write_report"]

REPORT_OPTIONS = {
    "out": "folder for report.md and figures/ (default: SWEEP_DIR)",
    "reps": "bootstrap resamples, an integer >= 100 (default 2000)",
    "points": "frame-grid points of the curves, an integer >= 10 (default 200)",
    "seed": "the bootstraps' random seed, an integer >= 0 (default 0)",
    "commit": "the code's commit to name in the header where the runs did not record one",
    "title": "the report's title (default: the sweep folder's name)",
}


HELP_FLAGS = ("-h", "--help")


def _help_text() -> str:
    width = max(map(len, REPORT_OPTIONS))
    options = "\n".join(f"  {key + '=':<{width + 1}}  {text}" for key, text in REPORT_OPTIONS.items())
    return (
        "usage: torchrl-sc report SWEEP_DIR [key=value ...]\n\n"
        "Write SWEEP_DIR/report.md and its figures/*.png from the run folders (config.json +\n"
        "progress.csv) under SWEEP_DIR: learning curves, frames to the paper's Table 5 target on\n"
        "the running mean of the last 10 champion tests, scores at fixed budgets with bootstrap\n"
        "CIs, the KS test on the areas under the curves (Table 4), final scores (rliable), SC\n"
        "diagnostics, wall time, FLOPs (Appendix C) and which commit wrote which frames.\n"
        'Definitions: docs/reports.md. Needs the report extra: pip install -e ".[report]".\n\n'
        f"options:\n{options}"
    )


REPORT_HELP = _help_text()


class ReportError(ValueError):
    """Bad input to the report: one line naming the parameter."""


def parse_report_args(args: list[str]) -> tuple[str, dict[str, Any]]:
    """``["SWEEP_DIR", "key=value", ...]`` -> ``(sweep_dir, keyword arguments of write_report)``.

    Args:
        args: the command line after ``report``.

    Examples:
        >>> parse_report_args(["runs/sweep", "out=/tmp/r", "reps=500"])
        ('runs/sweep', {'out_dir': '/tmp/r', 'reps': 500})
    """
    sweep_dir, pairs = split_command(args, "sweep_dir", "report SWEEP_DIR", REPORT_OPTIONS, ReportError)
    options: dict[str, Any] = {}
    for key, text in pairs:
        if key == "out":
            if not text:
                raise ReportError("out: give a folder")
            options["out_dir"] = text
        elif key in ("reps", "points", "seed"):
            options[key] = parse_int(key, text, {"reps": 100, "points": 10, "seed": 0}[key], ReportError)
        else:
            options[key] = text
    return sweep_dir, options


def _check_dependencies() -> None:
    import importlib.util

    for module in ("rliable", "matplotlib", "scipy"):
        if importlib.util.find_spec(module) is None:
            raise ReportDependencyError(f"{RLIABLE_HINT} ({module} is not installed)")


def _sweep_commits(sweep_dir: Path) -> list[str]:
    found = []
    for path in sorted(sweep_dir.glob("*.json")):
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(data, dict):  # sweep.json's history: every invocation's commit (a sweep spans days)
            entries = [data, *(h for h in data.get("history") or [] if isinstance(h, dict))]
            found += [str(e[k]) for e in entries for k in ("commit", "git_commit", "code_commit") if e.get(k)]
    return list(dict.fromkeys(found))


def _checked_input(root: Path, out_dir: str | Path | None, **numbers: int) -> list[Run]:
    """The runs under ``root``, once :func:`write_report`'s input is checked.

    Raises:
        ReportError: as :func:`write_report` says.
    """
    if not root.is_dir():
        raise ReportError(f"sweep_dir: {str(root)!r} is not a folder")
    runs = find_runs(root)
    if not runs:
        raise ReportError(f"sweep_dir: no run folder (config.json + progress.csv) under {str(root)!r}")
    out = Path(out_dir) if out_dir is not None else root
    if out.exists() and not out.is_dir():
        raise ReportError(f"out: {str(out)!r} exists and is not a folder")
    low = {"reps": 100, "points": 10, "seed": 0}
    for key, value in numbers.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < low[key]:
            raise ReportError(f"{key}: must be an integer >= {low[key]}, got {value!r}")
    return runs


def write_report(
    sweep_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    reps: int = 2000,
    points: int = 200,
    seed: int = 0,
    commit: str | None = None,
    title: str | None = None,
) -> Path:
    """Write ``report.md`` and ``figures/*.png`` for the runs under ``sweep_dir``.

    Args:
        sweep_dir: a folder with run folders (``config.json`` + ``progress.csv``) below it;
            unfinished runs are included, marked.
        out_dir: where to write (default: ``sweep_dir``); created if missing.

    Keyword Args:
        reps: bootstrap resamples (bands, IQM and probability-of-improvement CIs).
        points: frame-grid points of the plotted curves.
        seed: the bootstraps' random seed.
        commit: named in the header when the runs recorded none.
        title: the report's title.

    Returns:
        The path of ``report.md``.

    Raises:
        ReportError: ``sweep_dir`` is not a folder or holds no run folder, ``out_dir`` is a file.
        ReportDependencyError: the ``report`` extra is not installed.

    Examples:
        >>> import tempfile
        >>> write_report(tempfile.mkdtemp())
        Traceback (most recent call last):
        ...
        torchrl_sc.lab.report.document.ReportError: sweep_dir: no run folder (config.json + progress.csv) under ...
    """
    root = Path(sweep_dir)
    runs = _checked_input(root, out_dir, reps=reps, points=points, seed=seed)
    out = Path(out_dir) if out_dir is not None else root
    _check_dependencies()
    from torchrl_sc.lab.report.sections import build_report  # matplotlib: only once the input is good

    figures = out / "figures"
    try:
        figures.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ReportError(f"out: cannot create {str(figures)!r}: {err.strerror or err}") from None
    commits = [c for c in dict.fromkeys([*(c for r in runs for c in r.commits), *_sweep_commits(root)]) if c]
    text = build_report(
        root,
        group_runs(runs),
        figures,
        reps=reps,
        points=points,
        seed=seed,
        commits=commits or ([commit] if commit else []),
        commit_given=not commits and bool(commit),
        title=title or f"Sweep report: {root.resolve().name}",
    )
    path = out / "report.md"
    tmp = path.with_name(".report.md.tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def report_command(args: list[str]) -> int:
    """``torchrl-sc report SWEEP_DIR [out=DIR] [key=value ...]``: write the report, print
    where, return 0; or print a one-line error and return 2 (nothing written);
    ``--help`` (or ``-h``) prints the usage and the options and returns 0.

    Args:
        args: the command line after ``report``.

    Examples:
        >>> report_command(["no/such/sweep"])  # stderr: error: sweep_dir: 'no/such/sweep' is not a folder
        2
    """
    if args and args[0] in HELP_FLAGS:
        print(REPORT_HELP)
        return 0
    try:
        sweep_dir, options = parse_report_args(args)
        path = write_report(sweep_dir, **options)
    except (ReportError, ReportDependencyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    figures = sorted((path.parent / "figures").glob("*.png"))
    print(f"report: {path} ({len(figures)} figures in {path.parent / 'figures'})")
    return 0
