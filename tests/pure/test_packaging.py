"""The four ament_python packages: manifests, dependencies, a colcon build, the rig URDF."""

from __future__ import annotations

import ast
import configparser
import importlib.metadata as md
import math
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

from pm_description.plant import PhysicalParameters
from pm_description.rig import BASE_FRAME, JOINT_NAME, LOAD_FRAME, urdf_path
from pm_description.scenario import PAPER_CASES, load_scenario

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src"
PACKAGES = tuple(sorted(p.parent.name for p in SRC.glob("*/package.xml")))
URDF = SRC / "pm_description" / "urdf" / "pm_rig.urdf"

# Top-level module -> rosdep key, where they differ (ROS packages: the same name).
ROSDEP_KEY = {
    "numpy": "python3-numpy",
    "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib",
    "mcap": "python3-mcap-pip",
    "serial": "python3-serial",   # pyserial
    "distributed": "python3-distributed",  # dask.distributed (Debian's name)
    "foxglove": "python3-foxglove-sdk-pip",   # foxglove-sdk
}
# Imports a package may make without an <exec_depend>: lazy, optional back-ends only.
OPTIONAL_IMPORTS = {
    "pm_bag": {"rosbags"},  # pm_bag.decode's optional decoder (requirements.txt: tests)
}
ROS_RUNTIME = re.compile(r"^(rclpy|rosidl_.*|.*_msgs|.*_srvs|.*_interfaces)$")
# The thin ROS shell: the only modules that may import rclpy or message packages.  Every
# other module is pure (test_every_pure_module_imports_no_rclpy).
ROS_MODULES = {
    "pm_ros_common.qos", "pm_ros_common.parameters", "pm_ros_common.node_runner",
    "pm_ros_common.serialization", "pm_ros_common.reference_codec", "pm_ros_common.diagnostics",
    "pm_reference.reference_node", "pm_ilc_controller.controller_node", "pm_sim_node.sim_node",
    "pm_sim_node.plant_side", "pm_rig_driver.driver_node", "pm_bag.recorder_node",
    "pm_bag.replay_node", "pm_bringup.bringup", "pm_bringup.ctl_cli", "pm_bringup.loop_host",
    "pm_bag.rclpy_decode",  # decoding into rclpy message classes
    "pm_foxglove_bridge.bridge_node",
}


def _python_files(pkg: str) -> list[Path]:
    return sorted((SRC / pkg / pkg).rglob("*.py"))


def _catches_import_error(handler: ast.ExceptHandler) -> bool:
    if handler.type is None:
        return True
    types = handler.type.elts if isinstance(handler.type, ast.Tuple) else [handler.type]
    return any(isinstance(t, ast.Name) and t.id in ("ImportError", "ModuleNotFoundError",
                                                    "Exception") for t in types)


def _is_optional(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    """Return True for an import in the body of a ``try`` that catches its failure."""
    child, parent = node, parents.get(node)
    while parent is not None:
        if (isinstance(parent, ast.Try) and child in parent.body
                and any(_catches_import_error(h) for h in parent.handlers)):
            return True
        child, parent = parent, parents.get(parent)
    return False


def _imports(path: Path) -> set[str]:
    """Top-level modules a file imports for sure (optional, guarded imports left out)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    parents = {c: p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        if not _is_optional(node, parents):
            found.update(n.split(".")[0] for n in names)
    return found


def _third_party(pkg: str) -> dict[str, list[str]]:
    """Third-party top-level module -> the files of ``pkg`` that import it."""
    out: dict[str, list[str]] = {}
    for path in _python_files(pkg):
        for mod in _imports(path):
            if mod in sys.stdlib_module_names or mod in ("__future__", pkg):
                continue
            out.setdefault(mod, []).append(str(path.relative_to(ROOT)))
    return out


def _setup_version(pkg: str) -> str:
    match = re.search(r"version\s*=\s*['\"]([^'\"]+)['\"]", (SRC / pkg / "setup.py").read_text())
    assert match, f"{pkg}/setup.py sets no version"
    return match.group(1)


# --- manifests ------------------------------------------------------------------------------

@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_xml_is_format_3_and_matches_setup_py(pkg):
    manifest = parse_package(str(SRC / pkg / "package.xml"))
    manifest.validate()
    assert manifest.name == pkg
    assert manifest.package_format == 3
    assert [e.content for e in manifest.exports if e.tagname == "build_type"] == ["ament_python"]
    assert manifest.version == _setup_version(pkg)
    assert "python3-pytest" in {d.name for d in manifest.test_depends}
    assert (SRC / pkg / "resource" / pkg).is_file()
    assert (SRC / pkg / pkg / "__init__.py").is_file()


@pytest.mark.parametrize("pkg", PACKAGES)
def test_exec_depends_cover_every_third_party_import(pkg):
    manifest = parse_package(str(SRC / pkg / "package.xml"))
    declared = {d.name for d in manifest.exec_depends}
    missing = {mod: files for mod, files in _third_party(pkg).items()
               if ROSDEP_KEY.get(mod, mod) not in declared
               and mod not in OPTIONAL_IMPORTS.get(pkg, ())}
    assert not missing, (f"{pkg}/package.xml lacks <exec_depend> for "
                         + ", ".join(f"{ROSDEP_KEY.get(m, m)} (imported by {', '.join(f)})"
                                     for m, f in sorted(missing.items())))


def test_import_scan_sees_imports():
    """The scan behind the dependency tests finds what the core really imports."""
    assert {"numpy", "yaml"} <= set(_third_party("pm_description"))
    assert {"numpy", "pm_description"} <= set(_third_party("pm_ilc_controller"))


def _module_name(path: Path) -> str:
    pkg = path.relative_to(SRC).parts[0]
    return f"{pkg}.{path.stem}" if path.stem != "__init__" else pkg


def test_every_pure_module_imports_no_rclpy():
    """A pure core and a thin ROS shell: only the modules in ROS_MODULES may import ROS.

    Statically (no rclpy, rosidl or message package among a module's imports) and
    for real: importing every other module in a fresh interpreter loads no rclpy.
    """
    pure = [p for pkg in PACKAGES for p in _python_files(pkg) if _module_name(p) not in ROS_MODULES]
    assert len(pure) > 30
    assert ROS_MODULES <= {_module_name(p) for pkg in PACKAGES for p in _python_files(pkg)}, \
        "ROS_MODULES names a module that no longer exists"
    for path in pure:
        ros = {m for m in _imports(path) if ROS_RUNTIME.match(m)}
        assert not ros, f"{path.relative_to(ROOT)} imports ROS: {sorted(ros)}"
    modules = [_module_name(p) for p in pure]
    probe = subprocess.run(
        [sys.executable, "-c",
         "import importlib, sys\n"
         f"for name in {modules!r}: importlib.import_module(name)\n"
         "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rpyutils')))"],
        capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.strip() == "[]", f"importing the pure modules loaded {probe.stdout}"
    manifest = parse_package(str(SRC / "pm_description" / "package.xml"))
    core = _python_files("pm_description")
    core_deps = {ROSDEP_KEY.get(m, m) for p in core for m in _imports(p)
                 if m not in sys.stdlib_module_names and m not in ("__future__", "pm_description")}
    assert core_deps == {"python3-numpy", "python3-yaml"}
    assert core_deps <= {d.name for d in manifest.exec_depends}


def test_setup_sh_installs_every_package_after_its_dependencies():
    match = re.search(r"^PACKAGES=\(([^)]*)\)", (ROOT / "scripts" / "setup.sh").read_text(), re.M)
    order = match.group(1).split()
    assert sorted(order) == sorted(PACKAGES)
    for i, pkg in enumerate(order):
        deps = {d.name for d in parse_package(str(SRC / pkg / "package.xml")).exec_depends}
        assert deps & set(PACKAGES) <= set(order[:i]), f"{pkg} is installed before {deps}"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_setup_cfg_puts_colcon_scripts_in_lib_pkg(pkg):
    cfg = configparser.ConfigParser()
    cfg.read(SRC / pkg / "setup.cfg")
    assert cfg["develop"]["script_dir"] == f"$base/lib/{pkg}"
    assert cfg["install"]["install_scripts"] == f"$base/lib/{pkg}"


def test_pip_install_puts_console_scripts_on_the_venv_path():
    """After scripts/setup.sh (pip install -e), the scripts are in the venv's bin/."""
    scripts = Path(sysconfig.get_path("scripts"))
    names = {ep.name for pkg in PACKAGES for ep in md.distribution(pkg).entry_points
             if ep.group == "console_scripts"}
    assert "pm_ilc_offline" in names
    for name in names:
        assert (scripts / name).is_file(), f"{name} not in {scripts}"


_AMENT_PROBE = """
import json, os, sys
from ament_index_python.packages import (get_package_prefix, get_package_share_directory,
                                         get_packages_with_prefixes)
found = get_packages_with_prefixes()
out = {}
for pkg in sys.argv[1:]:
    prefix = get_package_prefix(pkg)          # what `ros2 run` and `ros2 pkg prefix` ask
    lib = os.path.join(prefix, "lib", pkg)    # where `ros2 run PKG EXE` looks for EXE
    out[pkg] = {"indexed": pkg in found, "prefix": prefix,
                "share": get_package_share_directory(pkg),
                "executables": sorted(n for n in os.listdir(lib)
                                      if os.access(os.path.join(lib, n), os.X_OK))
                               if os.path.isdir(lib) else []}
print(json.dumps(out))
"""


def ament_index_view(prefixes: list[Path], env: dict[str, str] | None = None) -> dict:
    """Return what ament_index_python (and so ``ros2 run``/``ros2 pkg``) sees of our packages."""
    import json

    run_env = dict(env or os.environ, AMENT_PREFIX_PATH=os.pathsep.join(map(str, prefixes)))
    probe = subprocess.run([sys.executable, "-c", _AMENT_PROBE, *PACKAGES], env=run_env,
                           capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    return json.loads(probe.stdout)


def _console_scripts(pkg: str) -> list[str]:
    return sorted(ep.name for ep in md.distribution(pkg).entry_points
                  if ep.group == "console_scripts")


def test_setup_sh_registers_every_package_in_the_venv_ament_index():
    """After scripts/setup.sh, ``ros2 run PKG EXE`` finds every executable.

    With AMENT_PREFIX_PATH=venv.
    """
    view = ament_index_view([Path(sys.prefix)])
    for pkg in PACKAGES:
        entry = view[pkg]
        assert entry["indexed"] and Path(entry["prefix"]) == Path(sys.prefix), entry
        assert (Path(entry["share"]) / "package.xml").read_bytes() == \
            (SRC / pkg / "package.xml").read_bytes()
        assert entry["executables"] == _console_scripts(pkg), (pkg, entry)
    assert "pm_bringup" in view["pm_bringup"]["executables"]


# --- colcon build -----------------------------------------------------------------------

def _source_files() -> set[tuple[Path, int]]:
    """Build artifacts in src/ (others may edit sources meanwhile: those are not compared)."""
    artifacts = {"build", "dist", "install", "log", ".eggs"}
    return {(p, p.stat().st_mtime_ns) for p in SRC.rglob("*")
            if artifacts & set(p.relative_to(SRC).parts)
            or any(part.endswith(".egg-info") for part in p.parts)}


@pytest.mark.slow
def test_colcon_build_installs_every_package(tmp_path):
    colcon = shutil.which("colcon", path=str(Path(sys.executable).parent))
    assert colcon, f"colcon not installed beside {sys.executable} (requirements.txt)"
    env = dict(os.environ, COLCON_HOME=str(tmp_path / "colcon_home"))
    install = tmp_path / "install"
    before = _source_files()
    proc = subprocess.run(
        [colcon, "--log-base", str(tmp_path / "log"), "build",
         "--base-paths", str(SRC), "--build-base", str(tmp_path / "build"),
         "--install-base", str(install), "--event-handlers", "console_direct-",
         "desktop_notification-", "terminal_title-"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output
    assert f"{len(PACKAGES)} packages finished" in output, output
    assert "doesn't explicitly install" not in output, output  # colcon-ros's fallbacks unused

    pyver = f"python{sys.version_info.major}.{sys.version_info.minor}"
    for pkg in PACKAGES:
        prefix = install / pkg
        share = prefix / "share" / pkg
        assert (share / "package.xml").is_file()
        assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / pkg).is_file()
        for yaml_file in (SRC / pkg / "config").glob("*.yaml"):
            assert (share / "config" / yaml_file.name).is_file(), yaml_file.name
        site = prefix / "lib" / pyver / "site-packages"
        assert (site / pkg / "__init__.py").is_file()
        egg_info = [p for p in site.glob(f"{pkg}-*.egg-info")]
        assert egg_info, f"no egg-info for {pkg} in {site}"
        eps = configparser.ConfigParser()
        eps.read(egg_info[0] / "entry_points.txt")
        scripts = list(eps["console_scripts"]) if eps.has_section("console_scripts") else []
        for name in scripts:
            exe = prefix / "lib" / pkg / name
            assert exe.is_file() and os.access(exe, os.X_OK), exe
            assert not (prefix / "bin" / name).exists()
        if pkg == "pm_ilc_tools":
            assert "pm_ilc_offline" in scripts
    assert (install / "pm_description" / "share" / "pm_description" / "config"
            / "paper_case1.yaml").is_file()
    assert (install / "pm_description" / "share" / "pm_description" / "urdf"
            / URDF.name).is_file()
    assert _source_files() == before, "colcon build wrote into src/"

    # The install tree works on its own, as `source install/setup.bash` would set it up.
    run_env = dict(os.environ,
                   PYTHONPATH=os.pathsep.join(str(install / p / "lib" / pyver / "site-packages")
                                              for p in PACKAGES),
                   AMENT_PREFIX_PATH=os.pathsep.join(str(install / p) for p in PACKAGES))
    probe = subprocess.run(
        [sys.executable, "-c",
         "import pm_description, pm_ilc_controller\n"
         "from pm_description.rig import urdf_path\n"
         "from pm_description.scenario import paper_scenario_path\n"
         "print(pm_description.__file__); print(pm_ilc_controller.__file__)\n"
         "print(urdf_path()); print(paper_scenario_path('paper_case1'))"],
        env=run_env, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    module_a, module_b, urdf, scenario = probe.stdout.split()
    assert Path(module_a).is_relative_to(install) and Path(module_b).is_relative_to(install)
    assert Path(urdf).read_bytes() == URDF.read_bytes()
    assert Path(scenario).read_bytes() == (SRC / "pm_description" / "config"
                                           / "paper_case1.yaml").read_bytes()
    # The ament index of the install tree: every package, its executables where ros2 run looks.
    view = ament_index_view([install / p for p in PACKAGES], run_env)
    for pkg in PACKAGES:
        entry = view[pkg]
        assert entry["indexed"] and Path(entry["prefix"]) == install / pkg, entry
        assert (Path(entry["share"]) / "package.xml").is_file()
        assert entry["executables"] == _console_scripts(pkg), (pkg, entry)
    offline = subprocess.run([str(install / "pm_ilc_tools" / "lib" / "pm_ilc_tools"
                                  / "pm_ilc_offline"), "--help"],
                             env=run_env, capture_output=True, text=True, timeout=60)
    assert offline.returncode == 0 and "usage" in offline.stdout, offline.stderr


# --- the rig URDF ---------------------------------------------------------------------------

def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split()]


def test_urdf_joint_matches_the_scenario_constraints():
    robot = ET.parse(URDF).getroot()
    assert robot.tag == "robot"
    links = {link.get("name"): link for link in robot.findall("link")}
    joints = robot.findall("joint")
    moving = [j for j in joints if j.get("type") != "fixed"]
    assert [j.get("name") for j in moving] == [JOINT_NAME]
    joint = moving[0]
    assert joint.get("type") == "prismatic"
    assert joint.find("parent").get("link") == BASE_FRAME
    assert joint.find("child").get("link") == LOAD_FRAME
    assert _floats(joint.find("axis").get("xyz")) == [0.0, 0.0, 1.0]  # contraction lifts

    # one tree rooted at the muscle's anchor
    children = [j.find("child").get("link") for j in joints]
    assert set(links) == {BASE_FRAME, *children} and len(children) == len(set(children))

    limit = joint.find("limit")
    for case in PAPER_CASES:
        scenario = load_scenario(SRC / "pm_description" / "config" / f"{case}.yaml")
        assert float(limit.get("lower")) == -scenario.position_limit
        assert float(limit.get("upper")) == scenario.position_limit
        assert float(limit.get("velocity")) == scenario.velocity_limit
    phys = PhysicalParameters()
    f_p0 = phys.force_slope * phys.nominal_pressure + phys.force_offset
    assert math.isclose(float(limit.get("effort")), f_p0, rel_tol=1e-9)


def test_urdf_load_is_the_35_newton_mass():
    load = next(link for link in ET.parse(URDF).getroot().findall("link")
                if link.get("name") == LOAD_FRAME)
    inertial = load.find("inertial")
    m = float(inertial.find("mass").get("value"))
    assert math.isclose(m, 35.0 / 9.80665, rel_tol=1e-12)
    assert math.isclose(m, PhysicalParameters().mass, rel_tol=1e-12)
    # a solid cylinder of the drawn size, about its centre
    cyl = load.find("visual/geometry/cylinder")
    r, h = float(cyl.get("radius")), float(cyl.get("length"))
    inertia = {k: float(v) for k, v in inertial.find("inertia").attrib.items()}
    assert math.isclose(inertia["ixx"], m * (3 * r * r + h * h) / 12, rel_tol=1e-9)
    assert math.isclose(inertia["iyy"], inertia["ixx"], rel_tol=1e-12)
    assert math.isclose(inertia["izz"], m * r * r / 2, rel_tol=1e-9)
    assert inertia["ixy"] == inertia["ixz"] == inertia["iyz"] == 0.0
    assert inertial.find("origin").get("xyz") == load.find("visual/origin").get("xyz")


def test_urdf_path_finds_the_shipped_file():
    assert urdf_path().read_bytes() == URDF.read_bytes()
