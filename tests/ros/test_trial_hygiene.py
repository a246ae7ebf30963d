"""A trial from outside: a second trial beside it, and parameters set at runtime.

docs/faults.md, "A trial's processes and files".

* two ``pm_bringup`` on one domain, side by side, each in its own namespace: both
  reproduce the offline run sample for sample; two with the same trial name are
  refused, each naming the other's nodes;
* pm_reference, pm_sim and pm_recorder read their parameters once, at start-up:
  ``ros2 param set`` on them is refused (read-only descriptors), where it used to
  answer "successful" and change nothing.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
# The imports below need rclpy, so they follow the skip (E402).

from rcl_interfaces.srv import DescribeParameters, SetParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from pm_description import interface as api  # noqa: E402
from pm_description.scenario import load_scenario, paper_scenario_path  # noqa: E402
from pm_ilc_controller.simulation import simulate  # noqa: E402
from support.node_processes import DT_NS, PARAMS, Process, child_env  # noqa: E402
from support.trials import by_stamp, decode, t0_of  # noqa: E402

pytestmark = pytest.mark.ros


def _call(executor: Any, client: Any, request: Any, what: str) -> Any:
    assert client.wait_for_service(timeout_sec=30.0), f"no {what} service"
    future = client.call_async(request)
    deadline = time.monotonic() + 30.0
    while not future.done():
        assert time.monotonic() < deadline, f"{what} did not answer"
        executor.spin_once(timeout_sec=0.05)
    return future.result()


@pytest.mark.parametrize("module,node_name,parameter,value,extra", [
    ("pm_reference.reference_node", "pm_reference", "liveliness.lease", 0.5, ()),
    ("pm_reference.reference_node", "pm_reference", "trajectory.amplitude", 0.001, ()),
    ("pm_sim_node.sim_node", "pm_sim", "lockstep.stall_warning", 1.0, ()),
    ("pm_sim_node.sim_node", "pm_sim", "plant.benchmark.a", 1.0, ()),
    ("pm_bag.recorder_node", "pm_recorder", "record.clock", True, ("bag.folder:={bag}",)),
])
def test_a_parameter_the_node_reads_only_at_start_up_is_refused_at_runtime(
        context: Any, tmp_path: Path, module: str, node_name: str, parameter: str,
        value: Any, extra: tuple[str, ...]):
    args = ["--ros-args", "--params-file", str(PARAMS)]
    for item in extra:
        args += ["-p", item.format(bag=tmp_path / "bag")]
    proc = Process(module, args, tmp_path)
    node = Node("pm_param_prober", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        setter = node.create_client(SetParameters, f"/{node_name}/set_parameters")
        describer = node.create_client(DescribeParameters, f"/{node_name}/describe_parameters")
        request = SetParameters.Request()
        request.parameters = [Parameter(parameter, value=value).to_parameter_msg()]
        (result,) = _call(executor, setter, request, f"{node_name}/set_parameters").results
        assert not result.successful, f"{node_name} accepted {parameter} = {value!r}"
        assert "read-only" in result.reason and parameter in result.reason, result.reason
        (described,) = _call(executor, describer, DescribeParameters.Request(names=[parameter]),
                             f"{node_name}/describe_parameters").descriptors
        assert described.read_only and "start-up" in described.description
        assert proc.proc.poll() is None, proc.output()
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        proc.stop()


def _bringup(bags: Path, trial: str, iterations: int) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "pm_bringup.bringup", "--case", "paper_case1",
                             "--bags", str(bags), "--trial", trial,
                             "--iterations", str(iterations)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=child_env())


def _finish(procs: list[subprocess.Popen[str]], timeout: float) -> list[tuple[int, str, str]]:
    results = []
    try:
        for proc in procs:
            out, err = proc.communicate(timeout=timeout)
            results.append((proc.returncode, out, err))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return results


def test_two_trials_side_by_side_each_reproduce_the_offline_run(tmp_path: Path):
    iterations = 2
    procs = [_bringup(tmp_path / "a", "left", iterations),
             _bringup(tmp_path / "b", "right", iterations)]
    results = _finish(procs, 300.0)
    for code, out, err in results:
        assert code == 0, out[-2000:] + err[-3000:]
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    offline = simulate(scenario, iterations)
    dt_ns = api.sample_period_ns(scenario.sample_rate)
    p0_kpa = scenario.nominal_pressure / 1000.0
    for bag in (tmp_path / "a" / "left", tmp_path / "b" / "right"):
        # The loop itself, sample for sample: every state and every command, nothing of
        # the other trial (the reference node may skip a sample on a starved machine).
        topics = decode(bag)
        states = by_stamp(topics["/" + api.STATE.name])
        commands = by_stamp(topics["/" + api.PRESSURE_COMMAND.name])
        t0 = t0_of(topics)
        learning = [t0 + j * dt_ns for j in range(iterations * offline.samples)]
        assert sorted(states) == learning and sorted(commands) == learning, bag
        x1 = np.array([states[t].position[0] for t in learning])
        u = np.array([commands[t].fluid_pressure / 1000.0 - p0_kpa for t in learning])
        assert np.max(np.abs(x1 - offline.signals["x1"].ravel())) < 1e-9
        assert np.max(np.abs(u - offline.signals["u"].ravel())) < 1e-9


def _wait_for_iteration(proc: subprocess.Popen[str], folder: Path) -> None:
    log = folder / "logs" / "pm_ilc_controller.log"
    deadline = time.monotonic() + 120.0
    while not (log.exists() and ": iteration " in log.read_text()):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the trial did not reach iteration 1"
        time.sleep(0.05)


def test_a_second_trial_of_the_same_name_on_one_domain_is_refused_naming_the_first(
        tmp_path: Path):
    first = _bringup(tmp_path / "a", "same", 50)
    try:
        _wait_for_iteration(first, tmp_path / "a" / "same")
        ((code, out, err),) = _finish([_bringup(tmp_path / "b", "same", 50)], 120.0)
        assert code == 1, out[-2000:] + err[-3000:]
        assert "the namespace /same of trial 'same' is in use by" in err, err[-3000:]
        assert "in use by /same/pm_" in err, err[-3000:]   # what discovery has shown by then
        assert "Traceback" not in err
        assert not (tmp_path / "b" / "same" / "logs" / "pm_sim.log").exists(), "nodes started"
        assert first.poll() is None, "the first trial was disturbed"
    finally:
        first.send_signal(signal.SIGINT)
        _finish([first], 60.0)


def test_a_stray_plant_in_a_running_trial_s_namespace_stops_it_naming_the_publishers(
        tmp_path: Path):
    trial = _bringup(tmp_path, "hijacked", 50)
    stray = None
    try:
        _wait_for_iteration(trial, tmp_path / "hijacked")
        stray = Process("pm_sim_node.sim_node", ["--ros-args", "-r", "__ns:=/hijacked",
                                                 "--params-file", str(PARAMS)], tmp_path)
        ((code, out, err),) = _finish([trial], 120.0)
    finally:
        if stray is not None:
            stray.stop()
        if trial.poll() is None:
            trial.kill()
            trial.communicate()
    assert code == 1, out[-2000:] + err[-3000:]
    assert "a second trial in this trial's namespace /hijacked (2 publishers on " in err, err
    assert "/hijacked/pm_sim" in err    # the stray one may not be named in the graph yet
    assert "Traceback" not in err


# --- the recorder: nothing received is lost, a full disk is one line ---------------------

def _state(k: int) -> Any:
    from sensor_msgs.msg import JointState

    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * DT_NS, 1_000_000_000)
    msg.name, msg.position, msg.velocity = [api.JOINT_NAME], [1e-3], [0.0]
    return msg


def _publish_states(context: Any, count: int, wait_for_acks: bool) -> None:
    """Publish ``count`` joint_states to a recorder (matched first), as fast as possible."""
    from rclpy.duration import Duration

    from pm_ros_common.qos import msg_type, qos_profile

    node = Node("pm_state_burst", context=context)
    try:
        pub = node.create_publisher(msg_type(api.STATE), api.STATE.name, qos_profile(api.STATE))
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline, "the recorder did not subscribe"
            time.sleep(0.02)
        for k in range(count):
            pub.publish(_state(k))
        if wait_for_acks:   # every sample is in the recorder's DDS history
            assert pub.wait_for_all_acked(Duration(seconds=30))
    finally:
        node.destroy_node()


def test_the_recorder_writes_every_message_it_received_before_it_stops(context: Any,
                                                                       tmp_path: Path):
    from pm_bag import bag_info, read_bag

    bag = tmp_path / "burst"
    recorder = Process("pm_bag.recorder_node", ["--ros-args", "-p", f"bag.folder:={bag}",
                                                "-p", f"scenario_file:={PARAMS}"], tmp_path)
    try:
        count = 5000
        _publish_states(context, count, wait_for_acks=True)
        recorder.proc.send_signal(signal.SIGINT)   # at once: its callbacks may lag behind
        code = recorder.proc.wait(60.0)
        out = recorder.output()
    finally:
        recorder.stop()
    assert code == 0, out
    info = bag_info(bag)
    assert info["complete"], info
    assert info["topics"]["/joint_states"]["message_count"] == count, out
    # the log time of each state is the trial's clock at receive: its own sample time
    assert [m.log_time_ns for m in read_bag(bag, "/joint_states")] == [
        k * DT_NS for k in range(count)]
    assert "taken at the stop" in out


def test_a_full_disk_stops_the_recorder_with_one_line_and_keeps_what_it_wrote(context: Any,
                                                                              tmp_path: Path):
    from pm_bag import read_bag

    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "pm_full", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.strip()}")
    recorder = None
    try:
        bag = disk / "full"
        recorder = Process("pm_bag.recorder_node", [
            "--ros-args", "-p", f"bag.folder:={bag}", "-p", f"scenario_file:={PARAMS}",
            "-p", "bag.chunk_size:=16384"], tmp_path)
        _publish_states(context, 20000, wait_for_acks=False)
        code = recorder.proc.wait(60.0)
        out = recorder.output()
        assert code == 1, out
        errors = [line for line in out.splitlines() if "ERROR" in line]
        assert len(errors) == 2, out                    # the write, then the close
        assert f"cannot write the bag: {bag / 'full_0.mcap'}: No space left on device" in \
            errors[0]
        assert "Traceback" not in out, out
        kept = sum(1 for _ in read_bag(bag, "/joint_states"))   # up to its last chunk
        assert 0 < kept < 20000
    finally:
        if recorder is not None:
            recorder.stop()
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_the_recorder_drains_what_dds_holds_for_it_when_it_closes(tmp_path: Path):
    """In-process and never spun: every sample is still in the subscriptions at close()."""
    from rclpy.context import Context
    from rclpy.duration import Duration

    from pm_bag import bag_info
    from pm_bag.recorder_node import RecorderNode
    from pm_ros_common.qos import msg_type, qos_profile

    bag = tmp_path / "undrained"
    context = Context()
    rclpy.init(context=context, args=["--ros-args", "-p", f"bag.folder:={bag}"])
    publisher_node = Node("pm_state_source", context=context)
    try:
        recorder = RecorderNode(context=context)
        pub = publisher_node.create_publisher(msg_type(api.STATE), api.STATE.name,
                                              qos_profile(api.STATE))
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() < 1:
            assert time.monotonic() < deadline, "not matched"
            time.sleep(0.02)
        for k in range(300):
            pub.publish(_state(k))
        assert pub.wait_for_all_acked(Duration(seconds=30))
        recorder.close()
        recorder.destroy_node()
    finally:
        publisher_node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert bag_info(bag)["topics"]["/joint_states"]["message_count"] == 300


def test_the_recorder_stores_what_the_publishers_offer_the_lease_included(tmp_path: Path):
    """As ``ros2 bag record``: offered_qos_profiles from the graph, not the subscription's.

    pm_reference offers reference_trajectory with a liveliness lease (bring-up: 1 s);
    the recorder asks for none (it must match any).  The bag keeps the offer, as rmw
    reports it (history and depth are not discovered: ``unknown``, 0).  A topic no one
    published is still listed, with the contract's profile.
    """
    from rclpy.context import Context

    from pm_bag import bag_info
    from pm_bag.recorder_node import RecorderNode
    from pm_ros_common.qos import msg_type, qos_profile, with_liveliness
    from pm_ros_common.reference_codec import trajectory_to_message

    bag = tmp_path / "offered"
    context = Context()
    rclpy.init(context=context, args=["--ros-args", "-p", f"bag.folder:={bag}"])
    publisher_node = Node("pm_reference", context=context)
    executor = SingleThreadedExecutor(context=context)
    try:
        recorder = RecorderNode(context=context)
        executor.add_node(recorder)
        pub = publisher_node.create_publisher(
            msg_type(api.REFERENCE_TRAJECTORY), api.REFERENCE_TRAJECTORY.name,
            with_liveliness(qos_profile(api.REFERENCE_TRAJECTORY), 1.0))
        states = publisher_node.create_publisher(msg_type(api.STATE), api.STATE.name,
                                                 qos_profile(api.STATE))
        deadline = time.monotonic() + 30.0
        while pub.get_subscription_count() < 1 or states.get_subscription_count() < 1:
            assert time.monotonic() < deadline, "not matched"
            time.sleep(0.02)
        pub.publish(trajectory_to_message(
            None, load_scenario(paper_scenario_path("paper_case1")).reference(), 0))
        states.publish(_state(0))
        counts = recorder.writer.topic_message_counts
        while counts().get("/reference_trajectory", 0) < 1 or \
                counts().get("/joint_states", 0) < 1:
            assert time.monotonic() < deadline, counts()
            executor.spin_once(timeout_sec=0.05)
        recorder.close()
        recorder.destroy_node()
    finally:
        executor.shutdown(timeout_sec=1.0)
        publisher_node.destroy_node()
        rclpy.try_shutdown(context=context)
    topics = bag_info(bag)["topics"]
    (offered,) = topics["/reference_trajectory"]["offered_qos_profiles"]
    assert offered["liveliness"] == "automatic"
    assert offered["liveliness_lease_duration"] == {"sec": 1, "nsec": 0}
    assert (offered["reliability"], offered["durability"]) == ("reliable", "transient_local")
    assert (offered["history"], offered["depth"]) == ("unknown", 0)   # as rmw reports it
    (state,) = topics["/joint_states"]["offered_qos_profiles"]
    assert state["liveliness_lease_duration"] == {"sec": 9223372036, "nsec": 854775807}
    assert (state["durability"], state["depth"]) == ("volatile", 0)
    # no one published sim_status: listed, empty, with the contract's profile
    assert topics["/sim_status"]["message_count"] == 0
    (status,) = topics["/sim_status"]["offered_qos_profiles"]
    assert (status["history"], status["depth"]) == ("keep_last", api.SIM_STATUS.qos.depth)


def test_a_learning_buffer_save_on_a_full_disk_is_a_fault_and_bring_up_exits_1_naming_it(
        tmp_path: Path):
    """The loop's buffer_save fault (issue 13) meets bring-up's exit code and the hold.

    The controller's buffers.directory is a tmpfs too small for one save: the save fails,
    the controller latches ``buffer_save`` (in lockstep nothing is commanded from the wall
    clock; the hold answers the next samples), bring-up prints the fault with its reason,
    finishes the trial and exits 1 naming the loss.
    """
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8k", "pm_buffers", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.strip()}")
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pm_bringup.bringup", "--case", "paper_case1", "--bags",
             str(tmp_path), "--trial", "nosave", "--iterations", "3",
             "--param", f"pm_ilc_controller:buffers.directory={disk}"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
        ((code, out, err),) = _finish([proc], 240.0)
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)
    assert code == 1, out[-2000:] + err[-3000:]
    text = out + err
    assert "controller: fault (buffer_save)" in text, text[-3000:]
    assert "No space left on device" in text, text[-3000:]
    assert "pm_bringup: lost: the controller could not save its learning buffers" in err, err
    assert "Traceback" not in text, text[-3000:]
    log = (tmp_path / "nosave" / "logs" / "pm_ilc_controller.log").read_text()
    assert "FAULT (buffer_save)" in log and "holding the muscle" in log, log[-3000:]
    # the trial ran to its end under the hold: every state inside the constraints
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    states = decode(tmp_path / "nosave")["/" + api.STATE.name]
    assert len(states) >= 3 * 1000
    assert all(abs(s.position[0]) < scenario.position_limit
               and abs(s.velocity[0]) < scenario.velocity_limit for s in states)
