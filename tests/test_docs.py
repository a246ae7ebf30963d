"""The figures and tables committed under docs/ come from the commands that made them."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from pm_description.scenario import PAPER_CASES, load_scenario, paper_scenario_path
from pm_ilc_controller.metrics import Limits, trial_table
from pm_ilc_controller.simulation import simulate

ROOT = Path(__file__).resolve().parents[1]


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
