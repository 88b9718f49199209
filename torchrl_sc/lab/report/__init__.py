"""``torchrl-sc report``: a sweep's ``report.md`` and figures.

:func:`write_report` (Python) and :func:`report_command` (``torchrl-sc report SWEEP_DIR
[out=DIR] [key=value ...]``); the statistics are pure functions in
:mod:`~torchrl_sc.lab.report.stats`, Appendix C's accounting in
:mod:`~torchrl_sc.lab.report.accounting`, the paper's numbers in :mod:`~torchrl_sc.lab.report.paper`.
Needs the ``report`` extra (matplotlib, rliable).
"""

from torchrl_sc.lab.report.document import ReportError, parse_report_args, report_command, write_report
from torchrl_sc.lab.report.stats import ReportDependencyError

__all__ = ["ReportDependencyError", "ReportError", "parse_report_args", "report_command", "write_report"]
