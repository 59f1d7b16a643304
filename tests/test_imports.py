"""The import rules of ARCHITECTURE.md: every module imports alone, no module-level import
cycle, mcnn never imports rendering, and no salt of either package is used twice."""

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mcnn", "rendering")


def _modules() -> list[str]:
    names = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def _imports(name: str) -> set[str]:
    """The project modules ``name`` imports, at module level or inside a function (a lazy
    import hides a circle at import time; it is still a circle of the design)."""
    path = ROOT / Path(*name.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        found.update(t for t in targets if t.split(".")[0] in PACKAGES)
    known = set(_modules())
    return {t for t in found if t in known and t != name}


MODULES = _modules()


def test_no_import_cycle_between_modules():
    graph = {m: _imports(m) for m in MODULES}
    # a package's __init__ re-exporting its submodules is not a cycle of the submodules
    for m, deps in graph.items():
        graph[m] = {d for d in deps if not (m.startswith(d + ".") and d in PACKAGES + tuple(graph))}
    state: dict = {}

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                cycle = stack[stack.index(d) :] + [d] if d in stack else [m, d]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in MODULES:
        if m not in state:
            visit(m, [m])


def test_mcnn_never_imports_rendering():
    for m in MODULES:
        if m.startswith("mcnn"):
            path = ROOT / Path(*m.split("."))
            path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom):
                    assert not (node.module or "").startswith("rendering"), f"{m} imports {node.module}"
                if isinstance(node, ast.Import):
                    assert all(not a.name.startswith("rendering") for a in node.names), m


@pytest.mark.slow
def test_every_module_imports_alone():
    code = (
        "import importlib, sys\n"
        f"for name in {MODULES!r}:\n"
        "    for k in [k for k in sys.modules if k.split('.')[0] in ('mcnn', 'rendering')]:\n"
        "        del sys.modules[k]\n"
        "    importlib.import_module(name)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]


def test_no_two_salts_are_equal():
    salts = {}
    for module in ("mcnn.qmc", "rendering.salts"):
        for name, value in vars(importlib.import_module(module)).items():
            if name.startswith("SALT_"):
                salts[f"{module}.{name}"] = value
    assert len(salts) >= 6
    assert len(set(salts.values())) == len(salts), salts
