"""The lab: the experiment layer around the library, the runs rather than the algorithm.

* :mod:`torchrl_sc.lab.sweep`: grids of training runs (algos x envs x seeds x any option),
  one folder each, run as local processes or Ray tasks, resumable; the paper's experiments
  as named presets (``torchrl-sc sweep``);
* :mod:`torchrl_sc.lab.report`: a sweep's ``report.md`` and figures (``torchrl-sc report``;
  the ``report`` extra);
* :mod:`torchrl_sc.lab.provenance`: the commit, versions and sessions behind a run
  (``sessions.json``, ``sweep.json``'s history);
* :mod:`torchrl_sc.lab.runfolder`: one writer per run folder (its lock), readers of its
  growing logs, how far a run got (its checkpoints, its summary's status);
* :mod:`torchrl_sc.lab.training`: one training run's folder and life (``torchrl-sc train``):
  its name, what ``resume=`` does with it (:func:`resume_plan`), ``summary.json`` and
  ``timing.json`` (:func:`summarize`).

The lab imports the core (``torchrl_sc.configs``, the trainers, ...); the core never imports
the lab (``tests/test_lab_layer.py`` checks it), so the algorithm and its assembly stay
usable without any of this. The command line (:mod:`torchrl_sc.cli`) is where the two meet.

Every name below is imported on first use (PEP 562), as in :mod:`torchrl_sc`: the command
line's light paths (``--help``, ``sweep status``, ``sweep experiment=list``) do not load torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_sc.lazy import lazy_names

if TYPE_CHECKING:  # what static tools read; at run time the names load on first use (_EXPORTS)
    from torchrl_sc.lab.provenance import record_session, run_commits, session_ranges, source_commit
    from torchrl_sc.lab.report.document import ReportError, report_command, write_report
    from torchrl_sc.lab.report.stats import ReportDependencyError
    from torchrl_sc.lab.runfolder import complete_lines, hold_run_lock, run_lock_holder
    from torchrl_sc.lab.sweep.command import sweep_command, sweep_status
    from torchrl_sc.lab.sweep.experiments import EXPERIMENTS, Experiment
    from torchrl_sc.lab.sweep.grid import RunSpec, SweepPlan, parse_sweep_args
    from torchrl_sc.lab.sweep.progress import RunProgress, read_run
    from torchrl_sc.lab.sweep.runner import run_sweep
    from torchrl_sc.lab.training import TIMING_KEYS, ResumePlan, resume_plan, summarize, write_summary

__all__ = [
    "EXPERIMENTS",
    "TIMING_KEYS",
    "Experiment",
    "ReportDependencyError",
    "ReportError",
    "ResumePlan",
    "RunProgress",
    "RunSpec",
    "SweepPlan",
    "complete_lines",
    "hold_run_lock",
    "parse_sweep_args",
    "read_run",
    "record_session",
    "report_command",
    "resume_plan",
    "run_commits",
    "run_lock_holder",
    "run_sweep",
    "session_ranges",
    "source_commit",
    "summarize",
    "sweep_command",
    "sweep_status",
    "write_report",
    "write_summary",
]

# the module that defines each public name (kept equal to the imports above by tests/test_lab_layer.py)
_EXPORTS: dict[str, tuple[str, ...]] = {
    "torchrl_sc.lab.provenance": ("record_session", "run_commits", "session_ranges", "source_commit"),
    "torchrl_sc.lab.report.document": ("ReportError", "report_command", "write_report"),
    "torchrl_sc.lab.report.stats": ("ReportDependencyError",),
    "torchrl_sc.lab.runfolder": ("complete_lines", "hold_run_lock", "run_lock_holder"),
    "torchrl_sc.lab.sweep.command": ("sweep_command", "sweep_status"),
    "torchrl_sc.lab.sweep.experiments": ("EXPERIMENTS", "Experiment"),
    "torchrl_sc.lab.sweep.grid": ("RunSpec", "SweepPlan", "parse_sweep_args"),
    "torchrl_sc.lab.sweep.progress": ("RunProgress", "read_run"),
    "torchrl_sc.lab.sweep.runner": ("run_sweep",),
    "torchrl_sc.lab.training": ("TIMING_KEYS", "ResumePlan", "resume_plan", "summarize", "write_summary"),
}
_ORIGIN = {name: module for module, names in _EXPORTS.items() for name in names}


__getattr__, __dir__ = lazy_names(__name__, _ORIGIN, __all__, subpackages=True)
