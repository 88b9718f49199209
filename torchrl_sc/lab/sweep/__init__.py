"""Sweeps: grids of training runs (algos x envs x seeds x any option), one folder each,
run as local processes or Ray tasks, resumable; the paper's experiments as named presets.
"""

from torchrl_sc.lab.sweep.command import sweep_command, sweep_status
from torchrl_sc.lab.sweep.experiments import EXPERIMENTS, Experiment
from torchrl_sc.lab.sweep.grid import RunSpec, SweepPlan, expand_grid, parse_sweep_args, run_name
from torchrl_sc.lab.sweep.progress import RunProgress, format_table, read_run
from torchrl_sc.lab.sweep.runner import decide, run_sweep

__all__ = [
    "EXPERIMENTS",
    "Experiment",
    "RunProgress",
    "RunSpec",
    "SweepPlan",
    "decide",
    "expand_grid",
    "format_table",
    "parse_sweep_args",
    "read_run",
    "run_name",
    "run_sweep",
    "sweep_command",
    "sweep_status",
]
