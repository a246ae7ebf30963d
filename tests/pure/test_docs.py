"""The figures and tables committed under docs/ come from the commands that made them."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from pm_description.scenario import PAPER_CASES, load_scenario, paper_scenario_path
from pm_ilc_controller.metrics import Limits, trial_table
from pm_ilc_controller.simulation import simulate

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("case", PAPER_CASES)
def test_docs_offline_tables_are_what_pm_ilc_offline_computes_now(case):
    """docs/offline/<case>/iterations.csv is `pm_ilc_offline --out docs/offline`'s output."""
    path = ROOT / "docs" / "offline" / case / "iterations.csv"
    rows = list(csv.DictReader(path.open()))
    scenario = load_scenario(paper_scenario_path(case))
    settings = scenario.controller()
    record = simulate(scenario, len(rows))
    fresh = trial_table(record.signals, Limits(settings.kb1, settings.kb2,
                                               scenario.position_limit, scenario.velocity_limit))
    for stored, now in zip(rows, fresh):
        assert int(stored["iteration"]) == now["iteration"]
        np.testing.assert_allclose(float(stored["rms_e1_m"]), now["rms_e1"], rtol=1e-12)
        np.testing.assert_allclose(float(stored["max_gamma2_mps"]), now["max_gamma2"], rtol=1e-12)
        np.testing.assert_allclose(float(stored["max_u_kPa"]), now["max_u"], rtol=1e-12)


def test_every_test_the_readme_fault_table_names_exists():
    """README "Faults and safety": each row cites a test; a renamed or deleted test fails here."""
    import ast
    import re

    readme = (ROOT / "README.md").read_text()
    table = readme.split("## Faults and safety", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) > 10
    defined: dict[str, set[str]] = {}
    for path in (ROOT / "tests").rglob("test_*.py"):
        tree = ast.parse(path.read_text())
        defined[path.name] = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    cited = 0
    for row in rows[1:]:
        for file, name in re.findall(r"(test_\w+\.py)::(test_\w+)", row):
            assert name in defined[file], f"README cites {file}::{name}, which does not exist"
            cited += 1
        for name in re.findall(r"`(test_\w+)`", row):   # a bare name: any test file
            assert any(name in names for names in defined.values()), name
            cited += 1
    assert cited >= len(rows) - 1
