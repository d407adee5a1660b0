"""The layers of DESIGN.md: imports point down only. Every ``import`` of every module (top level
or inside a function) is read from the source."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
OURS = ("envs", "models", "probes", "harness", "sweeps", "reports")
ALLOWED = {
    "envs": set(),
    "models": {"envs"},
    "probes": {"models", "envs"},
    "harness": {"probes", "models", "envs"},
    "sweeps": {"harness", "probes", "models", "envs"},
    "reports": set(),
}
"""What each package may import of ours (the CLI, ``harness/cli*.py``, may import everything)."""


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", OURS)
def test_imports_point_down(package):
    bad = {}
    for path in sorted((ROOT / package).glob("*.py")):
        rel = str(path.relative_to(ROOT))
        if package == "harness" and path.name.startswith("cli"):
            continue
        wrong = (_imports(path) & set(OURS)) - ALLOWED[package] - {package}
        if wrong:
            bad[rel] = sorted(wrong)
    assert not bad, f"imports against the layers: {bad}"


def test_reports_need_no_torch():
    heavy = {"torch", "lightning"}
    for path in sorted((ROOT / "reports").glob("*.py")):
        assert not _imports(path) & heavy, path
