"""The lab (``torchrl_sc.lab``: sweeps, reports, provenance, run folders) is the experiment
layer over the core, and the core never imports it: no module of ``torchrl_sc`` outside
``torchrl_sc/lab/`` and the command line (``torchrl_sc/cli.py``, where the two meet) imports
``torchrl_sc.lab`` or anything under it, at the top or inside a function, absolutely or
relatively. Read from the source with :mod:`ast` (no import runs); the lab's own face loads
its names on first use, like the package's."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "torchrl_sc"
LAB = "torchrl_sc.lab"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _core_modules() -> list[Path]:
    """Every module of the package but the lab's and the command line's."""
    return sorted(
        p
        for p in PACKAGE.rglob("*.py")
        if (PACKAGE / "lab") not in p.parents and p != PACKAGE / "cli.py" and "__pycache__" not in p.parts
    )


def _imported(tree: ast.AST, module: str, *, is_package: bool) -> list[tuple[int, str]]:
    """``(line, dotted name)`` of every import in ``tree`` (the module ``module``), relative
    ones resolved, ``from a import b`` giving ``a.b`` as well as ``a``; also the constant
    arguments of ``importlib.import_module`` / ``__import__`` calls."""
    package = module if is_package else module.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                source = ".".join([*base, *([node.module] if node.module else [])])
            else:
                source = node.module or ""
            found.append((node.lineno, source))
            found += [(node.lineno, f"{source}.{a.name}") for a in node.names if a.name != "*"]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = ast.unparse(node.func)
            if func in ("importlib.import_module", "import_module", "__import__") and isinstance(
                node.args[0].value, str
            ):
                found.append((node.lineno, node.args[0].value))
    return found


def _lab_imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    module = _module_name(path)
    names = _imported(tree, module, is_package=path.name == "__init__.py")
    return [
        f"{path.relative_to(PACKAGE.parent)}:{line}: {name}"
        for line, name in names
        if name == LAB or name.startswith(LAB + ".")
    ]


def test_the_core_never_imports_the_lab():
    modules = _core_modules()
    assert PACKAGE / "export.py" in modules and len(modules) > 40  # the walk sees the core
    offenders = [hit for path in modules for hit in _lab_imports(path)]
    assert not offenders, "core modules import the lab (the experiment layer):\n" + "\n".join(offenders)


@pytest.mark.parametrize(
    "source",
    [
        "import torchrl_sc.lab.provenance",
        "from torchrl_sc.lab.runfolder import hold_run_lock",
        "from torchrl_sc import lab",
        "def f():\n    from torchrl_sc.lab import sweep\n",
        "from .lab import report",  # from torchrl_sc/x.py
        "from ..lab.sweep import grid",  # from torchrl_sc/sub/x.py
        "import importlib\nimportlib.import_module('torchrl_sc.lab.report')",
    ],
)
def test_the_rule_sees_every_form_of_import(source):
    sub = "sub/" if source.startswith("from ..") else ""
    path = PACKAGE / f"{sub}x.py"
    tree = ast.parse(source)
    names = _imported(tree, _module_name(path), is_package=False)
    assert any(n == LAB or n.startswith(LAB + ".") for _, n in names), names


def test_the_rule_lets_lookalikes_pass():
    tree = ast.parse("import torchrl_sc.labels\nfrom torchrl_sc.trainers import reporting\nfrom . import laboratory")
    names = _imported(tree, "torchrl_sc.x", is_package=False)
    assert not [n for _, n in names if n == LAB or n.startswith(LAB + ".")]


def _type_checking_imports(path: Path) -> dict[str, tuple[str, ...]]:
    tree = ast.parse(path.read_text())
    (block,) = [n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING"]
    return {n.module: tuple(a.name for a in n.names) for n in block.body if isinstance(n, ast.ImportFrom)}


def test_the_labs_lazy_table_matches_its_static_imports_and_all():
    import torchrl_sc.lab as lab

    assert _type_checking_imports(PACKAGE / "lab" / "__init__.py") == lab._EXPORTS
    names = [n for names in lab._EXPORTS.values() for n in names]
    assert len(names) == len(set(names)) and sorted(names) == sorted(lab.__all__)
    for name in lab.__all__:
        assert getattr(lab, name) is getattr(importlib.import_module(lab._ORIGIN[name]), name)
    assert lab.sweep is importlib.import_module("torchrl_sc.lab.sweep")  # a subpackage, on first use
    with pytest.raises(AttributeError, match=r"module 'torchrl_sc\.lab' has no attribute 'no_such_name'"):
        lab.no_such_name  # noqa: B018


def test_importing_the_lab_loads_no_torch():
    script = (
        "import sys, torchrl_sc.lab, torchrl_sc.lab.sweep\n"
        "print([m for m in ('torch', 'tensordict', 'torchrl') if m in sys.modules])"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr
