"""The baseline controllers (P-type ILC, PD feedback), the law factory and ``pm_ilc_compare``.

Expected values are written here by hand from the laws' definitions
(``pm_ilc_controller/baselines.py`` module docstring), independently of the
code: the PD output in closed form, the P-type update over iterations with
known errors, and the convergence rate / error level each baseline's frozen-
coefficient analysis predicts on the paper's benchmark.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest

from pm_description import interface as api
from pm_ilc_tools import compare_cli
from pm_ilc_controller.simulation import simulate
from support.scenarios import case

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def pd_trial(tmp_path_factory):
    from support.trials import run_bringup

    bags = tmp_path_factory.mktemp("bags")
    # PD crosses the BLF barrier (it knows none): a comparison trial turns that fault off.
    proc = run_bringup(bags, "pd2", "--iterations", "2", "--set", "controller.law=pd",
                       "--param", "pm_ilc_controller:faults.barrier=false")
    return bags / "pd2", proc


@pytest.mark.ros
def test_controller_node_runs_the_pd_baseline_as_offline_sample_for_sample(pd_trial):
    from support.trials import check_against_offline, decode

    bag, _proc = pd_trial
    scenario = case(controller__law="pd")
    offline = simulate(scenario, 2)
    topics = decode(bag)
    check_against_offline(topics, offline, api.sample_period_ns(scenario.sample_rate),
                          scenario.nominal_pressure / 1000.0, 0, iterations=2)
    log = (bag / "logs" / "pm_ilc_controller.log").read_text()
    assert "controller.law = pd: PD feedback law (baseline, no learning)" in log
    labels = [f[0] for f in api.CONTROLLER_STATE_FIELDS]
    states = topics["/" + api.CONTROLLER_STATE.name]
    u_ilc = np.array([m.position[labels.index("u_ilc_kpa")] for m in states])
    assert not np.any(u_ilc)


@pytest.mark.ros
def test_compare_cli_reads_the_same_table_from_a_bag(pd_trial, tmp_path, capsys):
    bag, _proc = pd_trial
    assert compare_cli.main(["--bags", str(bag), "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^paper_case1\s+PD\s", out, re.M) and "rms e1 it 2" in out
    stored = list(csv.DictReader((tmp_path / "comparison.csv").open()))
    assert [(r["case"], r["law"]) for r in stored] == [("paper_case1", "pd")]
    offline = compare_cli.run_offline([case()], ["pd"], 2, log=None)[0]
    assert float(stored[0]["rms_e1_it2_m"]) == pytest.approx(offline.row_at(2)["rms_e1"],
                                                             rel=1e-9)
    assert float(stored[0]["max_gamma2_over_kb2"]) == pytest.approx(offline.max_gamma2_ratio,
                                                                    rel=1e-9)
    assert int(stored[0]["barrier_samples"]) == offline.barrier_samples
    assert stored[0]["source"] == str(bag)


@pytest.mark.ros
def test_lockstep_trial_of_the_sensitive_case_2_is_the_offline_run_bit_for_bit(tmp_path):
    """The BLF law in case 2 amplifies a last-bit difference in u to kPa within iteration 1.

    See docs/paper_decisions.md, decision 8.  The offline run passes u through the valve's
    Pa encoding as the simulator node does, so the comparison's offline and bag tables are
    the same table.
    """
    from support.trials import by_stamp, decode, run_bringup, t0_of

    run_bringup(tmp_path, "case2", "--iterations", "1", "--case", "paper_case2")
    scenario = case("paper_case2")
    offline = simulate(scenario, 1)
    topics = decode(tmp_path / "case2")
    dt_ns = api.sample_period_ns(scenario.sample_rate)
    t0 = t0_of(topics)
    stamps = [t0 + k * dt_ns for k in range(offline.samples)]
    states = by_stamp(topics["/" + api.STATE.name])
    law = by_stamp(topics["/" + api.CONTROLLER_STATE.name])
    u_label = [f[0] for f in api.CONTROLLER_STATE_FIELDS].index("u_kpa")
    x1 = np.array([states[t].position[0] for t in stamps])
    u = np.array([law[t].position[u_label] for t in stamps])
    np.testing.assert_array_equal(x1, offline.signals["x1"][0])
    np.testing.assert_array_equal(u, offline.signals["u"][0])
    assert np.ptp(u) > 50.0  # the oscillating stretches are in it (a sensitive trial)
