"""Analysing and replaying a recorded trial (analysis, pm_ilc_analyze, pm_replay).

One short lockstep trial (3 iterations, via pm_bringup) is recorded once per
module and reused:

* its table from the bag alone equals the offline simulation's table of the
  same scenario (to 1e-9 relative), and the controller's own iteration_summary;
* ``pm_ilc_analyze`` writes the CSV and PNGs (read back with matplotlib); two
  bags give one table with a trial column and one convergence figure;
* ``--rerun`` reproduces the recorded u, u_ilc, u_r to < 1e-9 kPa, and a
  changed gain is detected;
* a truncated copy (half the MCAP, no metadata.yaml) is reported as truncated
  and its complete iterations are still analysed; a copy without
  ``/reference`` still gives the table (no re-run); without
  ``/controller_state``, a foreign bag or a path that is no bag at all are
  refused with exit code 2 and a message naming what is missing;
* ``pm_replay`` at rate 5 delivers every message of the replayed range in order,
  at about the rate's pace, and exits by itself with code 0.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_tools.analysis import (BagAnalysisError, load_trial, rerun)
from pm_ilc_controller.metrics import COLUMNS, Limits, trial_table
from pm_bag import Rosbag2Writer, bag_info, read_bag
from pm_bringup.checks import trial_namespace
from pm_ilc_controller.simulation import simulate
from support.analysis import assert_rows_close, run_cli

ITERATIONS = 3
TRIAL = "lockstep3"
NS = trial_namespace(TRIAL)     # its topics: /lockstep3/joint_states, ...
FIGURES = ("fig_errors.png", "fig_control_first.png", "fig_control_last.png", "fig_states.png",
           "fig_energy.png")
ROOT = Path(__file__).resolve().parents[2]


pytestmark = pytest.mark.ros


# --- the recorded trial, shared by the module -----------------------------------------------

@pytest.fixture(scope="module")
def trial_bag(tmp_path_factory) -> Path:
    bags = tmp_path_factory.mktemp("bags")
    cmd = [sys.executable, "-m", "pm_bringup.bringup", "--case", "paper_case1",
           "--iterations", str(ITERATIONS), "--bags", str(bags), "--trial", TRIAL]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, f"pm_bringup failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return bags / TRIAL


@pytest.fixture(scope="module")
def recorded(trial_bag):
    return load_trial(trial_bag)


@pytest.fixture(scope="module")
def offline_table():
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    settings = scenario.controller()
    record = simulate(scenario, ITERATIONS)
    limits = Limits(settings.kb1, settings.kb2, scenario.position_limit, scenario.velocity_limit)
    return record, trial_table(record.signals, limits)


def filtered_copy(bag: Path, dest: Path, drop: set[str]) -> Path:
    """Return the bag rewritten without the topics in ``drop`` (metadata records kept)."""
    info = bag_info(bag)
    with Rosbag2Writer(dest, close_at_exit=False) as writer:
        for name, record in info["metadata"].items():
            if name != "rosbag2":
                writer.add_metadata(name, record)
        channels = {topic: writer.add_topic(topic, t["type"], t["offered_qos_profiles"])
                    for topic, t in info["topics"].items() if topic not in drop}
        for message in read_bag(bag, list(channels)):
            writer.write_channel(channels[message.topic], message.data, message.log_time_ns)
    return dest


# --- the recorded trial ---------------------------------------------------------------------

def test_table_from_the_bag_is_the_offline_table(recorded, offline_table):
    record, expected = offline_table
    assert recorded.iterations.tolist() == [1, 2, 3]
    assert recorded.lead_in_samples == 0 and not recorded.truncated
    assert recorded.notes == []
    assert recorded.present.all()
    table = recorded.table()
    # The plant was pm_sim without noise: joint_states is its true state, so the true error
    # is the offline run's too (every column, rms_e1_true included).
    assert_rows_close(table, expected, columns=[name for name, *_ in COLUMNS[1:]])
    assert all(math.isfinite(row["rms_e1_true"]) for row in table)
    assert [row["barrier_samples"] for row in table] == [0] * ITERATIONS \
        == [row["barrier_samples"] for row in expected]
    for name in ("x1", "x2", "x1r", "x2r", "u", "u_ilc", "u_r", "e1", "gamma2"):
        np.testing.assert_allclose(recorded.signals[name], record.signals[name], rtol=0,
                                   atol=1e-9, err_msg=name)
    # ... and the controller's own per-iteration summary, computed on its side
    assert recorded.summary_difference() == (0.0, ITERATIONS)


def test_the_trial_bag_stores_qos_as_rosbag2_jazzy_does(trial_bag):
    infinite = {"sec": 9223372036, "nsec": 854775807}
    for topic, meta in bag_info(trial_bag)["topics"].items():
        for profile in meta["offered_qos_profiles"]:
            assert profile["liveliness"] == "automatic", topic
            assert profile["deadline"] == profile["lifespan"] == infinite, topic


def test_the_bags_composite_energy_is_the_offline_runs(recorded, offline_table):
    from pm_ilc_tools.energy import trial_energy

    record, _ = offline_table
    offline = trial_energy(record.scenario, range(1, ITERATIONS + 1), record.signals)
    from_bag = recorded.energy()
    assert np.isfinite(from_bag.total).all()
    np.testing.assert_allclose(from_bag.total, offline.total, rtol=1e-9)
    np.testing.assert_allclose(from_bag.dissipation, offline.dissipation, rtol=1e-9)


def test_cli_writes_the_csv_and_the_figures(trial_bag, recorded, tmp_path, capsys):
    import matplotlib.image

    code, out, err = run_cli(capsys, trial_bag, "--out", tmp_path)
    assert code == 0, err
    assert f"{ITERATIONS} complete learning iterations" in out
    rows = list(csv.DictReader((tmp_path / "iterations.csv").open()))
    assert "trial" not in rows[0]
    table = recorded.table()
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3]
    for stored, row in zip(rows, table):
        assert float(stored["rms_e1_m"]) == row["rms_e1"]
        assert float(stored["margin_kb2_mps"]) == row["margin_kb2"]
    for path in [tmp_path / "fig_convergence.png"] + [tmp_path / TRIAL / f for f in FIGURES]:
        assert path.is_file() and path.stat().st_size > 10_000, path
        image = matplotlib.image.imread(path)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200, path


def test_two_bags_give_one_table_and_one_convergence_figure(trial_bag, recorded, tmp_path,
                                                            capsys):
    other = tmp_path / "second_run"
    shutil.copytree(trial_bag, other)
    code, out, err = run_cli(capsys, trial_bag, other, "--out", tmp_path / "out")
    assert code == 0, err
    rows = list(csv.DictReader((tmp_path / "out" / "iterations.csv").open()))
    assert [(r["trial"], int(r["iteration"])) for r in rows] == [
        (TRIAL, 1), (TRIAL, 2), (TRIAL, 3), ("second_run", 1), ("second_run", 2),
        ("second_run", 3)]
    assert rows[0]["rms_e1_m"] == rows[3]["rms_e1_m"]
    table_lines = [line for line in out.splitlines() if line.startswith((TRIAL, "second_run"))]
    assert len(table_lines) == 2 * ITERATIONS
    assert sorted(p.name for p in (tmp_path / "out").glob("*.png")) == ["fig_convergence.png"]
    for label in (TRIAL, "second_run"):
        assert sorted(p.name for p in (tmp_path / "out" / label).glob("*.png")) == sorted(FIGURES)


def test_rerun_reproduces_the_recorded_control_and_notices_a_changed_gain(
        trial_bag, recorded, tmp_path, capsys):
    report = rerun(recorded)
    assert [r["iteration"] for r in report.rows] == [1, 2, 3]
    assert all(r["samples"] == 1000 and r["held"] == 0 for r in report.rows)
    assert report.max_difference < 1e-9
    code, out, err = run_cli(capsys, trial_bag, "--rerun", "--no-figures", "--out", tmp_path)
    assert code == 0, err
    assert "within the tolerance" in out
    # the check can fail: the law with another learning gain is not the recorded one
    tampered = load_trial(trial_bag)
    tampered.scenario = tampered.scenario.with_values(gains__p=101.0)
    assert rerun(tampered).max_difference > 1e-3


def test_truncated_bag_is_reported_and_its_complete_iterations_analysed(
        trial_bag, recorded, tmp_path, capsys):
    cut = tmp_path / "cut"
    shutil.copytree(trial_bag, cut)
    mcap = cut / f"{TRIAL}_0.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 2])
    (cut / "metadata.yaml").unlink()
    code, out, err = run_cli(capsys, cut, "--rerun", "--no-figures", "--out", tmp_path / "out")
    assert code == 0, err
    assert "truncated" in err and "metadata.yaml is missing" in err
    assert "is incomplete" in err and "only complete iterations are analysed" in err
    truncated = load_trial(cut)
    assert truncated.truncated
    complete = truncated.iteration_count
    assert 1 <= complete < ITERATIONS
    assert_rows_close(truncated.table(), recorded.table()[:complete], rtol=0.0)
    assert f"{complete} complete learning iterations" in out


def test_without_reference_the_table_still_works_but_no_rerun(trial_bag, recorded, tmp_path):
    bag = filtered_copy(trial_bag, tmp_path / "no_reference", {f"{NS}/reference"})
    trial = load_trial(bag)
    assert any("no /reference in the bag" in note for note in trial.notes), trial.notes
    assert_rows_close(trial.table(), recorded.table(), rtol=0.0)
    np.testing.assert_allclose(trial.signals["x1r"], recorded.signals["x1r"], rtol=0,
                               atol=1e-15)
    with pytest.raises(BagAnalysisError, match="re-run needs /reference"):
        rerun(trial)


def test_without_controller_state_nothing_learning_related_is_computed(trial_bag, tmp_path,
                                                                       capsys):
    bag = filtered_copy(trial_bag, tmp_path / "no_law", {f"{NS}/controller_state"})
    code, _, err = run_cli(capsys, bag, trial_bag, "--no-figures", "--out", tmp_path / "out")
    assert code == 1, err  # one bag analysed, one skipped
    assert "no topic /controller_state" in err and "nothing learning-related" in err
    assert f"{NS}/joint_states (sensor_msgs/msg/JointState, 3000)" in err


def with_a_second_trial(bag: Path, dest: Path, offset_m: float) -> Path:
    """Return the bag with a second plant's joint_states beside each of its own.

    The second sample has the same stamp and its x1 moved by ``offset_m`` (0: an exact
    copy, as an identical second trial on the same namespace would give).
    """
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    kind = "sensor_msgs/msg/JointState"
    info = bag_info(bag)
    state_topic = f"{NS}/joint_states"
    with Rosbag2Writer(dest, close_at_exit=False) as writer:
        for name, record in info["metadata"].items():
            if name != "rosbag2":
                writer.add_metadata(name, record)
        channels = {topic: writer.add_topic(topic, t["type"], t["offered_qos_profiles"])
                    for topic, t in info["topics"].items()}
        for message in read_bag(bag, list(channels)):
            writer.write_channel(channels[message.topic], message.data, message.log_time_ns)
            if message.topic == state_topic:
                other = store.deserialize_cdr(message.data, kind)
                position = np.array(other.position, dtype=np.float64)
                position[0] += offset_m
                other = dataclasses.replace(other, position=position)
                writer.write_channel(channels[message.topic],
                                     bytes(store.serialize_cdr(other, kind)), message.log_time_ns)
    return dest


@pytest.mark.parametrize("offset_m", [1e-4, 0.0])
def test_a_bag_holding_a_second_trial_s_messages_is_refused_loudly(trial_bag, tmp_path, capsys,
                                                                   offset_m):
    bag = with_a_second_trial(trial_bag, tmp_path / "two_trials", offset_m)
    with pytest.raises(BagAnalysisError, match="holds a second trial's messages"):
        load_trial(bag)
    code, _, err = run_cli(capsys, bag, "--no-figures", "--out", tmp_path / "out")
    assert code != 0
    assert "second trial" in err and f"{NS}/joint_states" in err, err
    assert "agrees" not in err


# --- replay ---------------------------------------------------------------------------------

_STAMP = struct.Struct("<iI")


def _header_stamp(data: bytes) -> int:
    sec, nanosec = _STAMP.unpack_from(data, 4)  # CDR header, then header.stamp
    return sec * 1_000_000_000 + nanosec


def test_replay_republishes_every_message_in_order_at_the_rate(trial_bag, tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    rate = 5.0
    topics = (f"{NS}/joint_states", f"{NS}/controller_state")
    # in the recorder's receive order (log time), each message's own header stamp
    recorded = {t: list(read_bag(trial_bag, t)) for t in topics}
    expected = {t: [_header_stamp(m.data) for m in recorded[t]] for t in topics}
    log_times = {t: [m.log_time_ns for m in recorded[t]] for t in topics}
    stamps: dict[str, list[int]] = {t: [] for t in topics}

    context = Context()
    rclpy.init(context=context)
    node = Node("pm_replay_test", context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    qos = QoSProfile(depth=10_000, reliability=ReliabilityPolicy.RELIABLE)

    def collect(topic: str):
        def on_message(data: bytes) -> None:
            sec, nanosec = _STAMP.unpack_from(data, 4)  # CDR header, then header.stamp
            stamps[topic].append(sec * 1_000_000_000 + nanosec)
        return on_message

    for topic in topics:
        node.create_subscription(JointState, topic, collect(topic), qos, raw=True)
    log = (tmp_path / "replay.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pm_bag.replay_node", "--ros-args",
         "-p", f"bag:={trial_bag}", "-p", f"rate:={rate}",
         "-p", f"topics:=[{','.join(topics)}]", "-p", "start.min_subscribers:=1",
         "-p", "start.timeout:=20.0"],
        stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 40.0
        while any(len(stamps[t]) < len(expected[t]) for t in topics):
            assert time.monotonic() < deadline, (
                f"received {[len(stamps[t]) for t in topics]} of "
                f"{[len(expected[t]) for t in topics]}:\n{(tmp_path / 'replay.log').read_text()}")
            if proc.poll() is not None and proc.returncode != 0:
                pytest.fail(f"pm_replay exited {proc.returncode}:\n"
                            f"{(tmp_path / 'replay.log').read_text()}")
            executor.spin_once(timeout_sec=0.05)
        code = proc.wait(timeout=15.0)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5.0)
        log.close()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    replay_log = (tmp_path / "replay.log").read_text()
    assert code == 0, replay_log
    done = re.search(r"replay done: \d+ messages in ([\d.]+) s \(expected ([\d.]+) s; at "
                     r"most ([\d.]+) s behind the schedule\)", replay_log)
    assert done, replay_log
    took, scheduled, behind = (float(v) for v in done.groups())
    # The schedule is the bag's log time over the rate: the replay takes that long, plus
    # what it fell behind on a loaded machine (its own account), plus the last group.
    first = min(log_times[t][0] for t in topics)
    last = max(log_times[t][-1] for t in topics)
    assert scheduled == pytest.approx((last - first) * 1e-9 / rate, abs=2e-3)
    assert scheduled - 1e-3 <= took <= scheduled + behind + 0.5, replay_log
    for topic in topics:
        assert stamps[topic] == expected[topic], f"{topic}: not every message, or out of order"
    # The lockstep bag's log times are its sample times, never a stamp from outside; how
    # closely the replay keeps the rate is a figure for bench/, not a test.
    assert log_times[topics[0]] == expected[topics[0]]
    assert log_times[topics[0]][-1] - log_times[topics[0]][0] == (len(recorded[topics[0]]) - 1) \
        * 1_000_000
