"""Lint as tests, as ROS 2 packages run ament_flake8 and ament_pep257.

The configuration is the repository's own (``.flake8``, ``.pydocstyle``); the
tools run over every Python file of src/, tests/ and bench/.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TREES = ("src", "tests", "bench")


def _run(tool: str, *args: str) -> subprocess.CompletedProcess[str]:
    pytest.importorskip(tool, reason=f"{tool} is in requirements.txt; run scripts/setup.sh")
    return subprocess.run([sys.executable, "-m", tool, *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_flake8_finds_nothing():
    proc = _run("flake8", *TREES)
    assert proc.returncode == 0 and not proc.stdout.strip(), \
        f"flake8 found (config: .flake8):\n{proc.stdout}{proc.stderr}"


def test_pydocstyle_finds_nothing():
    proc = _run("pydocstyle", *TREES)
    assert proc.returncode == 0 and not proc.stdout.strip(), \
        f"pydocstyle found (config: .pydocstyle, PEP 257):\n{proc.stdout}{proc.stderr}"


@pytest.mark.parametrize("tool,source,code", [
    ("flake8", "import os\n", "F401"),
    ("pydocstyle", 'def f():\n    """Returns nothing"""\n', "D401"),
])
def test_each_linter_reports_a_planted_violation(tmp_path, tool, source, code):
    """The configuration is read and the tool really checks (a broken set-up is no pass)."""
    planted = tmp_path / "planted.py"
    planted.write_text(source)
    config = ROOT / (".flake8" if tool == "flake8" else ".pydocstyle")
    args = [f"--config={config}", str(planted)]
    proc = _run(tool, *args)
    assert proc.returncode != 0 and code in proc.stdout, proc.stdout + proc.stderr
