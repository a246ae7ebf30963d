#!/usr/bin/env bash
# Set up pm-ilc on this machine: .venv (Python 3.11) with requirements.txt and
# the packages of src/ installed editable, then check that it works.
#
#   scripts/setup.sh            # from anywhere; PYTHON=python3.11 by default
#
# Idempotent: a second run that finds the same inputs (requirements.txt, the
# packages' setup.py/setup.cfg/package.xml, this script, the interpreter) and a
# working venv installs nothing.  Needs the package registry only when it installs.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON="${PYTHON:-python3.11}"
VENV="$ROOT/.venv"
PIP_VERSION="26.3"   # >= 25.3: `pip install -e` is always PEP 660 (see src/*/setup.cfg)
# Dependency order (package.xml): each package after the ones it depends on.
PACKAGES=(pm_description pm_ros_common pm_reference pm_ilc_controller pm_sim_node pm_rig_driver pm_bag pm_foxglove_bridge pm_ilc_tools pm_bringup)
STAMP="$VENV/.pm-ilc-setup-stamp"

export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INPUT=1

say() { printf 'setup.sh: %s\n' "$*"; }

# --- 1. the venv -------------------------------------------------------------
if [[ -x "$VENV/bin/python" ]] && "$VENV/bin/python" -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null; then
  say "using existing $VENV ($("$VENV/bin/python" --version))"
else
  command -v "$PYTHON" >/dev/null || { say "error: $PYTHON not found (set PYTHON=/path/to/python3.11)"; exit 1; }
  "$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version' \
    || { say "error: $PYTHON is not Python 3.11"; exit 1; }
  say "creating $VENV with $("$PYTHON" --version)"
  "$PYTHON" -m venv --clear "$VENV"
fi
PY="$VENV/bin/python"

# --- 2. what the install depends on -------------------------------------------
inputs_hash() {
  {
    "$PY" --version
    echo "pip $PIP_VERSION"
    cat "$ROOT/requirements.txt" "$ROOT/scripts/setup.sh"
    for p in "${PACKAGES[@]}"; do
      cat "src/$p/setup.py" "src/$p/setup.cfg" "src/$p/package.xml"
    done
  } | sha256sum | cut -d' ' -f1
}

# --- 3. the check a working set-up passes -------------------------------------
verify() {
  "$PY" - "${PACKAGES[@]}" <<'EOF'
import importlib.metadata as md
import sys
import sysconfig
from pathlib import Path

import rclpy  # noqa: F401  (the ROS 2 wheels load)
from sensor_msgs.msg import JointState  # noqa: F401

from pm_description.rig import urdf_path
from pm_description.scenario import PAPER_CASES, paper_scenario_path

scripts = Path(sysconfig.get_path("scripts"))
for pkg in sys.argv[1:]:
    dist = md.distribution(pkg)
    __import__(pkg)
    for ep in dist.entry_points.select(group="console_scripts"):
        if not (scripts / ep.name).is_file():
            raise SystemExit(f"console script {ep.name} of {pkg} missing from {scripts}")
        print(f"  console script: {scripts / ep.name}")
    marker = Path(sys.prefix) / "share" / "ament_index" / "resource_index" / "packages" / pkg
    if not marker.is_file():
        raise SystemExit(f"{pkg} is not in the ament index of {sys.prefix}")
    for ep in dist.entry_points.select(group="console_scripts"):
        if not (Path(sys.prefix) / "lib" / pkg / ep.name).is_file():
            raise SystemExit(f"{ep.name} of {pkg} missing from {sys.prefix}/lib/{pkg}")
print(f"  ament index: {len(sys.argv) - 1} packages in {sys.prefix}")
for case in PAPER_CASES:
    print(f"  scenario {case}: {paper_scenario_path(case)}")
print(f"  rig URDF: {urdf_path()}")
print(f"  rclpy, sensor_msgs.msg.JointState: import OK")
EOF
}

want="$(inputs_hash)"
if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$want" ]] && verify >/dev/null 2>&1; then
  say "already set up (inputs unchanged); nothing installed"
  verify
  exit 0
fi

# --- 4. install ---------------------------------------------------------------
rm -f "$STAMP"
say "installing pip==$PIP_VERSION"
"$PY" -m pip install --quiet "pip==$PIP_VERSION"
say "installing requirements.txt (the ROS 2 wheels take a minute or two the first time)"
"$PY" -m pip install --quiet -r "$ROOT/requirements.txt"
editable=()
for p in "${PACKAGES[@]}"; do editable+=(-e "src/$p"); done
# The installed copies go first: when a console script moves from one package to
# another (pm_bringup left pm_ilc_controller), pip would otherwise remove the old
# package's script after writing the new one's.
"$PY" -m pip uninstall --quiet --yes "${PACKAGES[@]}" >/dev/null 2>&1 || true
say "installing ${PACKAGES[*]} (editable)"
# setuptools' editable builds print warnings for every package: shown on failure only
log="$VENV/pm-ilc-editable-install.log"
"$PY" -m pip install --quiet --no-deps "${editable[@]}" >"$log" 2>&1 \
  || { cat "$log"; say "error: installing the packages failed (log: $log)"; exit 1; }

# --- 5. the ament index ---------------------------------------------------------
# pip's editable installs carry no data_files, so nothing would tell ROS 2 tools
# (ros2 run, ros2 pkg, ament_index_python) that the packages are here.  Register
# each the way colcon's install tree does: the index marker, share/<pkg>/ with
# package.xml and its data folders, and lib/<pkg>/<executable> (where `ros2 run`
# looks), linked into the sources and the venv's console scripts.  A ROS tool
# finds them with AMENT_PREFIX_PATH=$VENV (`source .venv/bin/activate` sets it).
register_ament_index() {
  "$PY" - "$ROOT" "${PACKAGES[@]}" <<'EOF_PY'
import importlib.metadata as md
import sys
import sysconfig
from pathlib import Path

root, packages = Path(sys.argv[1]), sys.argv[2:]
prefix, scripts = Path(sys.prefix), Path(sysconfig.get_path("scripts"))
index = prefix / "share" / "ament_index" / "resource_index" / "packages"
index.mkdir(parents=True, exist_ok=True)


def link(target: Path, name: Path) -> None:
    if name.is_symlink() or name.exists():
        name.unlink()
    name.symlink_to(target)


for pkg in packages:
    source = root / "src" / pkg
    (index / pkg).write_text("")
    share = prefix / "share" / pkg
    share.mkdir(parents=True, exist_ok=True)
    link(source / "package.xml", share / "package.xml")
    for folder in ("config", "urdf"):
        if (source / folder).is_dir():
            link(source / folder, share / folder)
    lib = prefix / "lib" / pkg
    lib.mkdir(parents=True, exist_ok=True)
    for ep in md.distribution(pkg).entry_points.select(group="console_scripts"):
        link(scripts / ep.name, lib / ep.name)
EOF_PY
  # `source .venv/bin/activate` puts the venv on the ament prefix path as well
  grep -q AMENT_PREFIX_PATH "$VENV/bin/activate" || cat >>"$VENV/bin/activate" <<'EOF_SH'
# pm-ilc (scripts/setup.sh): ROS 2 tools find this venv's packages in its ament index
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
EOF_SH
}

say "registering ${PACKAGES[*]} in the venv's ament index"
register_ament_index

say "checking the installation"
verify
inputs_hash >"$STAMP"
say "done: run the tests with  .venv/bin/python -m pytest tests"
