"""The shape of the code: thin nodes, no import cycle, no private name across modules.

Static checks over every module of src/ (and of tests/), read with ``ast``:
what a reviewer of a ROS 2 stack would check by hand.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src"
TESTS = ROOT / "tests"
PACKAGES = sorted(p.parent.name for p in SRC.glob("*/package.xml"))
NODE_MODULE_MAX_LINES = 300


def _module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of every package."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((SRC / pkg / pkg).rglob("*.py")):
            parts = path.relative_to(SRC / pkg).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


MODULES = _module_files()


def _resolve(module: str, node: ast.ImportFrom) -> str:
    """Return the absolute module an ImportFrom in ``module`` names."""
    if node.level == 0:
        return node.module or ""
    is_package = MODULES[module].name == "__init__.py"
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _project_imports(module: str) -> set[str]:
    """Return the project modules ``module`` imports anywhere (top level or inside a function)."""
    tree = ast.parse(MODULES[module].read_text())
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, node)
            # "from pkg import mod" imports the module pkg.mod where there is one
            targets = [f"{target}.{a.name}" if f"{target}.{a.name}" in MODULES else target
                       for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            if target and target != module:
                found.add(target)
    return found


def test_the_scan_finds_the_packages_and_their_imports():
    assert {"pm_description", "pm_ilc_controller", "pm_ros_common"} <= set(PACKAGES)
    assert "pm_ilc_controller.law" in _project_imports("pm_ilc_controller.baselines")
    assert "pm_description.scenario" in _project_imports("pm_ilc_controller.law")


def test_no_import_cycle_between_the_projects_modules():
    """A module never imports (directly or through others) one that imports it back.

    Package ``__init__`` modules are left out: importing ``pkg.mod`` runs
    ``pkg/__init__.py`` first by Python's rules, which is not a dependency of ours.
    """
    graph = {m: {t for t in _project_imports(m) if MODULES[t].name != "__init__.py"}
             for m in MODULES if MODULES[m].name != "__init__.py"}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def _private_uses(path: Path) -> list[str]:
    """``from x import _y``, ``import x._y`` and ``module._y`` for an imported module."""
    tree = ast.parse(path.read_text())
    imported_modules: set[str] = set()
    found: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module != "__future__":
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    found.append(f"line {node.lineno}: from {'.' * node.level}"
                                 f"{node.module or ''} import {alias.name}")
            if node.module and any(p.startswith("_") and not p.startswith("__")
                                   for p in node.module.split(".")):
                found.append(f"line {node.lineno}: from {node.module} import ...")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if any(p.startswith("_") and not p.startswith("__")
                       for p in alias.name.split(".")):
                    found.append(f"line {node.lineno}: import {alias.name}")
                imported_modules.add(alias.asname or alias.name.split(".")[0])
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in imported_modules and node.attr.startswith("_")
                and not node.attr.startswith("__")):
            found.append(f"line {node.lineno}: {node.value.id}.{node.attr}")
    return found


def test_no_private_name_is_imported_across_modules():
    """What one module uses of another is public: no ``_name`` crosses a module boundary.

    (Our own modules', and no library's private internals either.)
    """
    offenders = {str(path.relative_to(ROOT)): uses for path in MODULES.values()
                 if (uses := _private_uses(path))}
    assert not offenders, offenders


def test_the_private_name_check_can_fail(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import rclpy\nfrom .law import _fmt\nrclpy._rclpy_pybind11.RCLError\n")
    assert len(_private_uses(probe)) == 2


def test_every_node_module_is_a_thin_adapter():
    """A node module (``*_node.py``) adapts messages, parameters and timing to a pure core.

    At most 300 lines each; the logic lives in pure, unit-tested classes.
    """
    nodes = {name: len(path.read_text().splitlines()) for name, path in MODULES.items()
             if path.name.endswith("_node.py")}
    assert len(nodes) >= 6, nodes
    too_long = {name: lines for name, lines in nodes.items() if lines > NODE_MODULE_MAX_LINES}
    assert not too_long, f"node modules over {NODE_MODULE_MAX_LINES} lines: {too_long}"


def test_test_modules_import_no_other_test_module():
    """Tests share code through tests/support, never by importing each other."""
    test_modules = {p.stem for p in TESTS.rglob("test_*.py")}
    offenders = []
    for path in sorted(TESTS.rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                if name.split(".")[-1] in test_modules or name.split(".")[0] in test_modules:
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not offenders, offenders


def test_pure_and_ros_tests_are_apart():
    """tests/pure imports no rclpy and no message package; ROS tests live in tests/ros."""
    ros_prefixes = ("rclpy", "rosidl", "rpyutils")
    offenders = []
    for path in sorted((TESTS / "pure").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                top = name.split(".")[0]
                if top.startswith(ros_prefixes) or top.endswith(("_msgs", "_srvs")):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert not offenders, offenders
