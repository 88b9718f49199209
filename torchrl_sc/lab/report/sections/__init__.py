"""The sections of ``report.md``: markdown tables and embedded figures, one module per topic.

* :mod:`~torchrl_sc.lab.report.sections.header`: the sweep folder, commits, groups and status;
* :mod:`~torchrl_sc.lab.report.sections.glance`: the headline numbers of every section, one
  column per group (what the README's Results tables copy);
* :mod:`~torchrl_sc.lab.report.sections.curves`: learning curves and final scores;
* :mod:`~torchrl_sc.lab.report.sections.statistics`: Table 5 on the running mean, scores at
  fixed budgets, Table 4's KS test;
* :mod:`~torchrl_sc.lab.report.sections.diagnostics`: SC diagnostics and the RL actor;
* :mod:`~torchrl_sc.lab.report.sections.costs`: wall time and FLOPs (Appendix C);
* :mod:`~torchrl_sc.lab.report.sections.provenance`: which code wrote which frames;
* :mod:`~torchrl_sc.lab.report.sections.build`: :func:`build_report`, all of them in order;
* :mod:`~torchrl_sc.lab.report.sections.markdown`: :func:`table` and the number formats.
"""

from torchrl_sc.lab.report.sections.build import build_report
from torchrl_sc.lab.report.sections.markdown import table

__all__ = ["build_report", "table"]
