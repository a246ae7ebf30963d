"""The true error of a node trial: which topic carries the true state, and rms_e1_true from it.

``metrics.true_error_rms`` against a closed form (RMS of a cos over whole
periods); the interface's rule (``true_state_spec``); the analysis and
bring-up's ``recorded_true_errors`` on bags written from an offline run, where
the offline run's own ``rms_e1_true`` is the answer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pm_bringup.bringup import recorded_true_errors
from pm_description import interface as api
from pm_description.scenario import SIM_NODE, load_scenario, paper_scenario_path
from pm_ilc_controller.metrics import Limits, trial_table, true_error_rms
from pm_ilc_controller.simulation import simulate
from pm_ilc_tools.analysis import load_trial
from support.offline_bag import write_offline_bag

DT_NS = 1_000_000
T0_NS = 5_000_000_000
N = 8


def _cos_trial(amplitudes: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps, true x1 and the period's x1r where iteration i's error is a_i cos(2 pi k / N)."""
    x1r = np.sin(2 * np.pi * np.arange(N) / N) * 1e-2 + 3e-3
    stamps, x1 = [], []
    for i, a in enumerate(amplitudes):
        for k in range(N):
            stamps.append(T0_NS + (i * N + k) * DT_NS)
            x1.append(x1r[k] + a * math.cos(2 * math.pi * k / N))
    return np.array(stamps), np.array(x1), x1r


def test_true_error_rms_is_the_rms_of_a_cos_over_whole_periods():
    amplitudes = [4e-4, -2.5e-5, 1e-6]
    stamps, x1, x1r = _cos_trial(amplitudes)
    order = np.random.default_rng(3).permutation(stamps.size)   # stamp order does not matter
    rows = true_error_rms(stamps[order], x1[order], T0_NS, DT_NS, x1r)
    assert list(rows) == [1, 2, 3]
    for i, a in enumerate(amplitudes, start=1):   # sum of cos^2 over a period is N/2
        assert rows[i] == pytest.approx(abs(a) / math.sqrt(2), rel=1e-12)


def test_true_error_rms_leaves_out_the_lead_in_off_grid_and_incomplete_iterations():
    stamps, x1, x1r = _cos_trial([4e-4, 3e-4, 2e-4, 1e-4])
    # lead-in samples (n < 0) and a stamp between two samples change nothing
    extra_stamps = [T0_NS - 2 * DT_NS, T0_NS - DT_NS, T0_NS + DT_NS // 2]
    x1 = x1.copy()
    x1[2 * N + 5] = math.nan                      # iteration 3: one sample unknown
    keep = np.ones(stamps.size, dtype=bool)
    keep[3 * N + 1] = False                       # iteration 4: one sample missing
    rows = true_error_rms(np.concatenate([stamps[keep], extra_stamps, stamps[:1]]),
                          np.concatenate([x1[keep], [1.0, 1.0, 1.0], x1[:1]]),
                          T0_NS, DT_NS, x1r)
    assert list(rows) == [1, 2]                   # a repeated stamp counts once
    assert rows[1] == pytest.approx(4e-4 / math.sqrt(2), rel=1e-12)


def test_true_error_rms_refuses_arrays_it_cannot_pair():
    with pytest.raises(ValueError, match=r"stamps \(\(3,\)\) and x1_true \(\(2,\)\)"):
        true_error_rms([0, 1, 2], [0.0, 1.0], 0, DT_NS, [0.0])
    with pytest.raises(ValueError, match="N = 0"):
        true_error_rms([0], [0.0], 0, DT_NS, [])


def test_the_true_state_is_pm_sims_own_topic_with_noise_joint_states_without_none_on_a_rig():
    assert api.true_state_spec(True, True) is api.TRUE_STATE
    assert api.true_state_spec(True, False) is api.STATE
    assert api.true_state_spec(False, True) is None and api.true_state_spec(False, False) is None
    # under the simulator's node name (REP 144: its ~/true_joint_states), recorded as every
    # contract topic is, and no loop topic (it is published only with noise)
    assert api.TRUE_STATE.name == f"{SIM_NODE}/true_joint_states"
    assert api.TRUE_STATE in api.TOPICS and api.TRUE_STATE not in api.LOOP_TOPICS
    assert (api.TRUE_STATE.type_name, api.TRUE_STATE.qos) == (api.STATE.type_name, api.STATE.qos)


def _offline_rows(scenario, iterations):
    settings = scenario.controller()
    record = simulate(scenario, iterations)
    return trial_table(record.signals, Limits(settings.kb1, settings.kb2,
                                              scenario.position_limit, scenario.velocity_limit))


@pytest.mark.parametrize("case", ["paper_case1_length_sensor", "paper_case1"])
def test_analysis_and_bringup_report_the_offline_true_error_of_a_simulated_trial(tmp_path, case):
    scenario = load_scenario(paper_scenario_path(case))
    iterations = 2
    expected = [row["rms_e1_true"] for row in _offline_rows(scenario, iterations)]
    namespace = "/t1"
    bag = write_offline_bag(tmp_path / "sim", scenario, iterations, namespace=namespace,
                            plant="sim")
    trial = load_trial(bag)
    table = trial.table()
    assert [row["rms_e1_true"] for row in table] == expected   # the same floats, same function
    assert recorded_true_errors(bag, scenario, True, namespace) == trial.true_errors
    assert list(trial.true_errors) == [1, 2]
    if scenario.noise().enabled:
        # joint_states is the measurement there (offset, support.offline_bag): not the truth
        measured = trial.signals["x1"][0] - trial.signals["x1r"][0]
        assert np.sqrt(np.mean(measured ** 2)) != pytest.approx(expected[0], rel=1e-5)
    # a rig (the driver; its sim_status is not pm_sim's) has no true state
    assert recorded_true_errors(bag, scenario, False, namespace) == {}


def test_a_bag_without_the_simulators_status_has_no_true_error(tmp_path):
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    bag = write_offline_bag(tmp_path / "unknown", scenario, 1)
    trial = load_trial(bag)
    assert math.isnan(trial.table()[0]["rms_e1_true"]) and not trial.true_errors
    assert any("rms_e1_true is NaN: the plant was no simulator" in n for n in trial.notes)


def test_the_trial_s_metadata_names_the_plant_when_no_sim_status_was_recorded(tmp_path):
    """A bag cut before pm_sim's first sim_status: the recorder's metadata says "sim"."""
    scenario = load_scenario(paper_scenario_path("paper_case1_length_sensor"))
    expected = [row["rms_e1_true"] for row in _offline_rows(scenario, 1)]
    bag = write_offline_bag(tmp_path / "named", scenario, 1, plant="sim", sim_status=False)
    assert [row["rms_e1_true"] for row in load_trial(bag).table()] == expected
    # without the metadata's word nothing says the plant was simulated
    unnamed = write_offline_bag(tmp_path / "unnamed", scenario, 1, plant="sim",
                                plant_metadata="", sim_status=False)
    assert math.isnan(load_trial(unnamed).table()[0]["rms_e1_true"])
    # and a rig named there has no true state, whatever the bag holds
    rig = write_offline_bag(tmp_path / "rig", scenario, 1, plant="sim", plant_metadata="rig")
    assert math.isnan(load_trial(rig).table()[0]["rms_e1_true"])
