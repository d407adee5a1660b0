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
    "harness": {"probes", "models", "envs", "reports"},
    "sweeps": {"harness", "probes", "models", "envs", "reports"},
    "reports": set(),
}
"""What each package may import of ours (the CLI, ``harness/cli*.py``, may import everything).
``harness`` imports of ``reports`` only its schema (:data:`HARNESS_READS`)."""
HARNESS_READS = {"reports.schema"}
"""The modules of ``reports`` the harness may import: the results contract it writes."""
SWEEPS_READS = {"reports.schema", "reports.aggregate"}
"""...and the sweeps: the contract, and the one aggregation of success rates (pandas only)."""


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module.split(".")[0])
    return out


def _modules(path: Path, package: str) -> set[str]:
    """The modules of ``package`` that ``path`` imports (``from reports.schema import x``:
    ``reports.schema``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == package}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            if node.module == package:
                out |= {f"{package}.{a.name}" for a in node.names}
            elif node.module.split(".")[0] == package:
                out.add(node.module)
    return out


def _sources():
    for package in OURS:
        yield from sorted((ROOT / package).rglob("*.py"))


def test_no_relative_imports():
    """Every import names its package, so a reader (and the layer test) sees where it points."""
    bad = [str(p.relative_to(ROOT)) for p in _sources()
           for node in ast.walk(ast.parse(p.read_text()))
           if isinstance(node, ast.ImportFrom) and node.level]
    assert not bad, bad


def test_one_place_sets_the_mujoco_gl_default():
    """``MUJOCO_GL`` is read when MuJoCo is imported; ``envs/__init__.py`` sets its default, and
    every MuJoCo import of ours goes through the ``envs`` package."""
    setters = []
    for p in [*_sources(), *sorted((ROOT / "tests").glob("test_*.py")), ROOT / "noxfile.py",
              *sorted((ROOT / "docs").glob("*.py"))]:
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Constant) and node.value == "MUJOCO_GL":
                setters.append(str(p.relative_to(ROOT)))
    setters = [s for s in setters if s != "tests/test_layers.py"]  # this test names it
    assert sorted(set(setters)) == ["envs/__init__.py", "envs/libero_venv.py"], setters
    # envs/libero_venv.py only passes the value on to LIBERO's own interpreter
    assert 'os.environ["MUJOCO_GL"]' in (ROOT / "envs" / "libero_venv.py").read_text()


@pytest.mark.parametrize("package", OURS)
def test_imports_point_down(package):
    bad = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        if package == "harness" and path.name.startswith("cli"):
            continue
        wrong = (_imports(path) & set(OURS)) - ALLOWED[package] - {package}
        if package in ("harness", "sweeps") and "reports" in _imports(path):
            reads = HARNESS_READS if package == "harness" else SWEEPS_READS
            extra = _modules(path, "reports") - reads
            if extra:
                wrong = wrong | extra
        if wrong:
            bad[rel] = sorted(wrong)
    assert not bad, f"imports against the layers: {bad}"


def test_reports_need_no_torch():
    heavy = {"torch", "lightning"}
    for path in sorted((ROOT / "reports").glob("*.py")):
        assert not _imports(path) & heavy, path



def _module_graph() -> dict[str, set[str]]:
    """Our modules and, for each, the modules of ours it imports (top level or in a function)."""
    mods = {}
    for p in _sources():
        name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = p
    graph = {}
    for m, p in mods.items():
        names = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        graph[m] = {n for n in names if n in mods and n != m}
    return graph


def test_no_import_circles():
    """No module imports (even inside a function) one that imports it back, at any distance:
    the import graph of our modules has no cycle."""
    graph, state, cycles = _module_graph(), {}, []

    def visit(m, path):
        state[m] = "open"
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                cycles.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, [*path, n])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles
