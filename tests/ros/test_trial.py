"""Whole trials through ROS: every node a separate process, recorded to a bag.

* A lockstep trial of 5 iterations reproduces the offline simulation of the
  same scenario sample for sample (u, x1, x2 within 1e-9), with exactly
  5 x 1000 state, reference and command samples of the learning iterations.
* The same from rest: the lead-in is recorded, labelled iteration 0
  (``controller_state``) and negative ``time_from_start`` (``reference``),
  and matches the offline lead-in too.
* The bag reads back with ``rosbags`` (an independent implementation) and
  with ``mcap``; topic types, counts and time range match metadata.yaml.
* A realtime trial of 2 iterations completes and reports its late-command count.
* With sensor noise and the length-only Kalman filter (the shipped
  paper_case1_length_sensor, from rest), the node's commands and the law's errors
  are the offline run's sample for sample: the simulator draws the same noise and
  the law carries the same estimator through the lead-in and the iterations.
  Its true state (``pm_sim/true_joint_states``) is the offline x1, and the true
  error ``rms_e1_true`` of ``summary.csv`` and of the bag's analysis is the
  offline run's (not the estimate's ``rms_e1``).
"""

from __future__ import annotations

import csv
import math
import re

import numpy as np
import pytest
import yaml

from pm_description import interface as api
from pm_description.scenario import load_scenario, paper_scenario_path
from support.trials import by_stamp, t0_of
from pm_bag import bag_info
from pm_bringup.checks import trial_namespace
from pm_ilc_controller.metrics import Limits, summary_rows, trial_table
from pm_ilc_controller.simulation import simulate
from pm_ilc_tools.analysis import load_trial
from support.trials import check_against_offline, decode, run_bringup

pytestmark = pytest.mark.ros

ITERATIONS = 5


@pytest.fixture(scope="module")
def lockstep_trial(tmp_path_factory):
    bags = tmp_path_factory.mktemp("bags")
    proc = run_bringup(bags, "lockstep5", "--iterations", str(ITERATIONS))
    return bags / "lockstep5", proc


def test_lockstep_trial_reproduces_the_offline_run_sample_for_sample(lockstep_trial):
    bag, proc = lockstep_trial
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    offline = simulate(scenario, ITERATIONS)
    topics = decode(bag)
    dt_ns = api.sample_period_ns(scenario.sample_rate)
    check_against_offline(topics, offline, dt_ns, scenario.nominal_pressure / 1000.0, 0)
    summaries = topics["/" + api.ITERATION_SUMMARY.name]
    assert len(summaries) == ITERATIONS
    # the printed table is the offline table, to the printed digits
    first = re.search(r"^\s+1\s+(\S+)", proc.stdout, re.M)
    assert first is not None and float(first.group(1)) == pytest.approx(
        np.sqrt(np.mean(offline.signals["e1"][0] ** 2)), rel=1e-3)
    assert "trial folder:" in proc.stdout and str(bag) in proc.stdout


def test_lockstep_trial_from_rest_records_the_labelled_lead_in(tmp_path):
    scenario = load_scenario(paper_scenario_path("paper_case1")).with_values(
        initial_state__mode="rest")
    run_bringup(tmp_path, "rest", "--iterations", str(ITERATIONS),
                "--set", "initial_state.mode=rest")
    offline = simulate(scenario, ITERATIONS)
    lead_samples = offline.lead_in["x1"].shape[0]
    assert lead_samples == 3000  # 0.75 s dwell + 1.5 s quintic + 0.75 s of orbit: whole periods
    topics = decode(tmp_path / "rest")
    check_against_offline(topics, offline, api.sample_period_ns(scenario.sample_rate),
                          scenario.nominal_pressure / 1000.0, lead_samples)


def test_lockstep_trial_with_noise_and_the_length_estimator_is_the_offline_run(tmp_path):
    path = paper_scenario_path("paper_case1_length_sensor")
    scenario = load_scenario(path).with_values(initial_state__mode="rest")
    iterations = 2
    run_bringup(tmp_path, "noisy", "--scenario", str(path), "--iterations", str(iterations),
                "--set", "initial_state.mode=rest")
    offline = simulate(scenario, iterations)
    lead = offline.lead_in["x1"].shape[0]
    topics = decode(tmp_path / "noisy")
    dt_ns, p0 = api.sample_period_ns(scenario.sample_rate), scenario.nominal_pressure / 1000.0
    t0 = t0_of(topics)
    stamps = [t0 + j * dt_ns for j in range(-lead, iterations * offline.samples)]
    commands = by_stamp(topics["/" + api.PRESSURE_COMMAND.name])
    law = by_stamp(topics["/" + api.CONTROLLER_STATE.name])
    states = by_stamp(topics["/" + api.STATE.name])
    assert sorted(commands) == stamps
    e1_at = [f[0] for f in api.CONTROLLER_STATE_FIELDS].index("e1_m")
    u = np.array([commands[t].fluid_pressure / 1000.0 - p0 for t in stamps])
    e1 = np.array([law[t].position[e1_at] for t in stamps])
    x1 = np.array([states[t].position[0] for t in stamps])
    s = offline.signals
    assert np.max(np.abs(u - np.concatenate([offline.lead_in["u"], s["u"].ravel()]))) < 1e-9
    assert np.max(np.abs(e1 - np.concatenate([offline.lead_in["e1"], s["e1"].ravel()]))) < 1e-9
    # the samples the node got are noisy (10 um); the law's e1 is the estimate's
    true_x1 = np.concatenate([offline.lead_in["x1"], s["x1"].ravel()])
    assert 5e-6 < np.std(x1 - true_x1) < 2e-5
    assert np.max(np.abs(e1 - (x1 - np.concatenate([offline.lead_in["x1r"],
                                                   s["x1r"].ravel()])))) > 1e-6
    # The simulator publishes its true state (noise on), stamp for stamp with joint_states:
    # the offline run's x1 exactly.
    true_states = by_stamp(topics["/" + api.TRUE_STATE.name.rsplit("/", 1)[-1]])
    assert sorted(true_states) == sorted(states) == stamps
    assert [true_states[t].name for t in stamps[:1]] == [[api.JOINT_NAME]]
    assert np.array_equal([true_states[t].position[0] for t in stamps], true_x1)
    # ... so summary.csv and the analysis of the bag report the offline run's true error, not
    # the error of the estimate the law used (the controller's own summary has NaN there).
    offline_rows = trial_table(s, Limits(scenario.controller().kb1, scenario.controller().kb2,
                                         scenario.position_limit, scenario.velocity_limit))
    expected = [row["rms_e1_true"] for row in offline_rows]
    with (tmp_path / "noisy" / "summary.csv").open() as f:
        summary = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in summary] == list(range(1, iterations + 1))
    assert [float(r["rms_e1_true_m"]) for r in summary] == pytest.approx(expected, rel=1e-9)
    for r in summary:
        assert abs(float(r["rms_e1_true_m"]) - float(r["rms_e1_m"])) > 1e-3 * float(r["rms_e1_m"])
    assert all(math.isnan(r["rms_e1_true"])
               for r in by_stamp_summaries(topics["/" + api.ITERATION_SUMMARY.name]))
    analysed = load_trial(tmp_path / "noisy").table()
    assert [r["rms_e1_true"] for r in analysed] == pytest.approx(expected, rel=1e-9)
    assert [r["rms_e1"] for r in analysed] == pytest.approx(
        [float(r["rms_e1_m"]) for r in summary], rel=1e-9)


def test_bag_reads_back_with_rosbags_and_matches_metadata(lockstep_trial):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    bag, _ = lockstep_trial
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap"
    declared = {t["topic_metadata"]["name"]: (t["topic_metadata"]["type"], t["message_count"])
                for t in meta["topics_with_message_count"]}
    ns = trial_namespace(bag.name)
    expected = {f"{ns}/{spec.name}": spec.type_name for spec in api.TOPICS
                if spec is not api.CLOCK}
    assert {name: kind for name, (kind, _) in declared.items()} == expected
    store = get_typestore(Stores.ROS2_JAZZY)
    counts: dict[str, int] = {name: 0 for name in declared}  # a topic may have no message
    first = last = None
    with Reader(bag) as reader:
        for conn in reader.connections:
            assert conn.msgtype == declared[conn.topic][0]
        for conn, stamp, raw in reader.messages():
            counts[conn.topic] += 1
            first = stamp if first is None else min(first, stamp)
            last = stamp if last is None else max(last, stamp)
            if conn.topic == f"{ns}/{api.STATE.name}" and counts[conn.topic] == 1:
                msg = store.deserialize_cdr(raw, conn.msgtype)
                assert list(msg.name) == [api.JOINT_NAME]
    assert counts == {name: count for name, (_, count) in declared.items()}
    assert first == meta["starting_time"]["nanoseconds_since_epoch"]
    assert last - first == meta["duration"]["nanoseconds"]
    info = bag_info(bag)  # the mcap reader's view
    assert info["complete"]
    assert {t: v["message_count"] for t, v in info["topics"].items()} == counts
    assert info["start_time_ns"] == first and info["end_time_ns"] == last
    # 5 x 1000 loop samples of each kind
    for spec in api.LOOP_TOPICS:
        assert counts[f"{ns}/{spec.name}"] == ITERATIONS * 1000
    scenario_record = info["metadata"]["pm_ilc.scenario"]
    assert "paper_case1" in scenario_record["yaml"]


def test_realtime_trial_completes_and_reports_late_commands(tmp_path):
    # This test is about realtime timing and its accounting.  On a loaded 2-core machine
    # a late loop can reach the barrier, and the controller's barrier fault would then
    # (rightly) stop the trial: tests/test_faults.py tests that; here it is off, and the
    # loop runs as docs/rig.md advises for a shared machine (SCHED_FIFO; without the
    # privilege the nodes say so and run normally).
    proc = run_bringup(tmp_path, "rt", "--iterations", "2", "--clock-mode", "realtime",
                       "--param", "pm_ilc_controller:faults.barrier=false",
                       "--rt-priority", "10")
    match = re.search(r"late commands (\d+), missing commands (\d+) \(realtime\)", proc.stderr)
    assert match, proc.stderr[-2000:]
    topics = decode(tmp_path / "rt")
    status = topics["/" + api.SIM_STATUS.name][-1].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert values["clock_mode"] == "realtime"
    assert int(values["late_commands"]) == int(match.group(1))
    assert len(topics["/" + api.ITERATION_SUMMARY.name]) == 2


def by_stamp_summaries(messages: list) -> list[dict]:
    """Every row the controller's iteration_summary messages carry."""
    return [row for msg in messages for row in summary_rows(msg.status)]
