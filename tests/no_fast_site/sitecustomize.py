"""Hides ``torchrl_sc.fast`` in every Python process the core test suite starts.

``conftest.py`` puts this folder first on ``PYTHONPATH`` when ``TORCHRL_SC_FAST=0``, so the
runs a test starts as child processes (sweeps, kill-and-resume) train on the core alone, as
the test process does, instead of on the fast backend that is installed beside it. (It
shadows any other ``sitecustomize`` of the interpreter for those processes.)
"""

import importlib.abc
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
