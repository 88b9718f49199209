"""Hides ``torchrl_sc.fast`` in every Python process the core test suite starts.

``conftest.py`` puts this folder first on ``PYTHONPATH`` when ``TORCHRL_SC_FAST=0``, so the
runs a test starts as child processes (sweeps, kill-and-resume) train on the core alone, as
the test process does, instead of on the fast backend that is installed beside it. The
interpreter's own ``sitecustomize``, if any, which this one shadows on ``sys.path``, runs
after it.
"""

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys


class NoFastBackend(importlib.abc.MetaPathFinder):
    """Makes ``torchrl_sc.fast`` unimportable, as if its folder were deleted."""

    def find_spec(self, name, path=None, target=None):
        if name == "torchrl_sc.fast" or name.startswith("torchrl_sc.fast."):
            raise ModuleNotFoundError(f"No module named {name!r} (TORCHRL_SC_FAST=0)", name=name)


# only in the core suite (its children inherit TORCHRL_SC_FAST=0), and once per process
if os.environ.get("TORCHRL_SC_FAST") == "0" and not any(type(f).__name__ == "NoFastBackend" for f in sys.meta_path):
    sys.meta_path.insert(0, NoFastBackend())


def _run_the_shadowed_sitecustomize() -> None:
    """Run the next ``sitecustomize`` on ``sys.path`` (a distribution's or the user's), as
    ``site`` would have without this folder in front."""
    here = os.path.dirname(os.path.abspath(__file__))
    rest = [p for p in sys.path if os.path.abspath(p or os.curdir) != here]
    spec = importlib.machinery.PathFinder.find_spec("sitecustomize", rest)
    if spec is not None and spec.loader is not None:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)


if __name__ == "sitecustomize":  # imported by site at start-up (conftest's runpy copy is not)
    _run_the_shadowed_sitecustomize()
