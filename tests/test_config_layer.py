"""The configs sit above the devices and the envs: ``torchrl_sc.devices`` and
``torchrl_sc.envs`` import nothing from ``torchrl_sc.configs`` (the config imports them and
passes in what they need), so there is no configs <-> devices <-> envs knot. Read from the
source with :mod:`ast`: every ``import`` / ``from ... import`` at any depth (inside
functions and ``TYPE_CHECKING`` blocks too), relative ones resolved."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "torchrl_sc"
# (importing modules, module they must not import)
RULES = [("torchrl_sc.devices", "torchrl_sc.configs"), ("torchrl_sc.envs", "torchrl_sc.configs")]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported(source: str, module: str, *, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, module)`` of every module ``source`` (the text of ``module``) imports."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".") if is_package else module.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            out += [(node.lineno, base)] + [(node.lineno, f"{base}.{a.name}") for a in node.names]
    return out


def _breaks(source: str, module: str, forbidden: str, *, is_package: bool = False) -> list[str]:
    return [
        f"{module}:{line} imports {name}"
        for line, name in imported(source, module, is_package=is_package)
        if name == forbidden or name.startswith(forbidden + ".")
    ]


def test_devices_and_envs_import_nothing_from_the_configs():
    breaks = []
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path)
        for src, dst in RULES:
            if module == src or module.startswith(src + "."):
                breaks += _breaks(path.read_text(), module, dst, is_package=path.name == "__init__.py")
    assert not breaks, "the configs depend on devices / envs, not the other way round: " + "; ".join(breaks)
    assert (PACKAGE / "devices.py").exists() and (PACKAGE / "envs").is_dir()  # the rules name real modules


@pytest.mark.parametrize(
    ("source", "module"),
    [
        ("from torchrl_sc.configs.options import DEVICE_CHOICES", "torchrl_sc.devices"),
        ("def f():\n    from torchrl_sc.configs import presets", "torchrl_sc.devices"),
        ("import torchrl_sc.configs.presets as p", "torchrl_sc.envs.batched"),
        ("from ..configs.presets import SUPPORTED_ENVS", "torchrl_sc.envs.batched"),
        ("from torchrl_sc import configs", "torchrl_sc.envs.batched"),
        ("if TYPE_CHECKING:\n    from torchrl_sc.configs.train import TrainConfig", "torchrl_sc.envs.batched"),
    ],
)
def test_the_rule_sees_an_import_added_back(source, module):
    assert _breaks(source, module, "torchrl_sc.configs")


def test_the_rule_lets_lookalikes_pass():
    source = "import torchrl_sc.configsx\nfrom torchrl_sc import faults\nfrom . import batched"
    assert not _breaks(source, "torchrl_sc.envs.batched", "torchrl_sc.configs")
