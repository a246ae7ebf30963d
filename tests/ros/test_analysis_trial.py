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
from pm_ilc_controller.metrics import Limits, trial_table
from pm_bag import Rosbag2Writer, bag_info, read_bag
from pm_ilc_controller.simulation import simulate
from support.analysis import assert_rows_close, run_cli

ITERATIONS = 3
TRIAL = "lockstep3"
FIGURES = ("fig_errors.png", "fig_control_first.png", "fig_control_last.png", "fig_states.png")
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
    assert_rows_close(recorded.table(), expected)
    for name in ("x1", "x2", "x1r", "x2r", "u", "u_ilc", "u_r", "e1", "gamma2"):
        np.testing.assert_allclose(recorded.signals[name], record.signals[name], rtol=0,
                                   atol=1e-9, err_msg=name)
    # ... and the controller's own per-iteration summary, computed on its side
    assert recorded.summary_difference() == (0.0, ITERATIONS)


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
    bag = filtered_copy(trial_bag, tmp_path / "no_reference", {"/reference"})
    trial = load_trial(bag)
    assert any("no /reference in the bag" in note for note in trial.notes), trial.notes
    assert_rows_close(trial.table(), recorded.table(), rtol=0.0)
    np.testing.assert_allclose(trial.signals["x1r"], recorded.signals["x1r"], rtol=0,
                               atol=1e-15)
    with pytest.raises(BagAnalysisError, match="re-run needs /reference"):
        rerun(trial)


def test_without_controller_state_nothing_learning_related_is_computed(trial_bag, tmp_path,
                                                                       capsys):
    bag = filtered_copy(trial_bag, tmp_path / "no_law", {"/controller_state"})
    code, _, err = run_cli(capsys, bag, trial_bag, "--no-figures", "--out", tmp_path / "out")
    assert code == 1, err  # one bag analysed, one skipped
    assert "no topic /controller_state" in err and "nothing learning-related" in err
    assert "/joint_states (sensor_msgs/msg/JointState, 3000)" in err


# --- replay ---------------------------------------------------------------------------------

_STAMP = struct.Struct("<iI")


def test_replay_republishes_every_message_in_order_at_the_rate(trial_bag, tmp_path):
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    rate = 5.0
    topics = ("/joint_states", "/controller_state")
    expected = {t: [m.log_time_ns for m in read_bag(trial_bag, t)] for t in topics}
    stamps: dict[str, list[int]] = {t: [] for t in topics}
    arrivals: dict[str, list[float]] = {t: [] for t in topics}

    context = Context()
    rclpy.init(context=context)
    node = Node("pm_replay_test", context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    qos = QoSProfile(depth=10_000, reliability=ReliabilityPolicy.RELIABLE)

    def collect(topic: str):
        def on_message(data: bytes) -> None:
            arrivals[topic].append(time.monotonic())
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
    # The schedule is the bag's time over the rate: the replay takes that long, plus
    # what it fell behind on a loaded machine (its own account), plus the last group.
    first = min(expected[t][0] for t in topics)
    last = max(expected[t][-1] for t in topics)
    assert scheduled == pytest.approx((last - first) * 1e-9 / rate, abs=2e-3)
    assert scheduled - 1e-3 <= took <= scheduled + behind + 0.5, replay_log
    for topic in topics:
        assert stamps[topic] == expected[topic], f"{topic}: not every message, or out of order"
    # Paced, not flooded: the replay waits for each message's time (bag time / rate), so
    # the arrivals cannot come faster than that. How close to the rate a loaded machine
    # keeps up is a wall-clock figure, which no test asserts (an upper bound here failed
    # beside other suites).
    bag_span = (expected[topics[0]][-1] - expected[topics[0]][0]) * 1e-9
    replay_span = arrivals[topics[0]][-1] - arrivals[topics[0]][0]
    assert replay_span >= 0.5 * bag_span / rate, replay_span
    # arrival time against bag time: slope 1 / rate, and never below half of it
    slope = np.polyfit(np.asarray(expected[topics[0]]) * 1e-9, arrivals[topics[0]], 1)[0]
    assert slope >= 0.5 / rate, slope
