"""pm_bag with rclpy: bags of rclpy-serialised messages, decoded back with rclpy.

Messages are serialised with rclpy (as a raw subscription hands them over),
written with :class:`pm_bag.Rosbag2Writer`, read back with :func:`pm_bag.read_bag`
and decoded with :mod:`pm_bag.rclpy_decode` (rclpy message classes) and
rosbags; rclpy ``QoSProfile`` objects are accepted as offered QoS and stored as
rosbag2 Jazzy stores an offered profile (automatic liveliness, infinite
durations, the lease).  The bags ``ros2 bag record`` wrote
(tests/fixtures/rosbag2) replay with pm_replay.  Everything that needs no rclpy
is tests/pure/test_bag.py and tests/pure/test_rosbag2_fixtures.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from pm_bag import QosProfile, Rosbag2Writer, bag_info, rclpy_decode, read_bag
from pm_bag.rclpy_decode import iter_decoded
from support.reference_bag import (SCENARIO_YAML, T0, load_metadata_yaml, topics_with,
                                   write_reference_bag)
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension


def joint_state(k: int) -> JointState:
    msg = JointState()
    msg.header.stamp.sec = 1_700_000_000 + k // 1000
    msg.header.stamp.nanosec = (k % 1000) * 1_000_000
    msg.header.frame_id = "base"
    msg.name = ["pm_joint"]
    msg.position = [0.001 * k]
    msg.velocity = [0.5]
    msg.effort = [float(k)]
    return msg


def diagnostics(k: int) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.frame_id = "rig"
    status = DiagnosticStatus(level=DiagnosticStatus.WARN, name="ilc", message=f"trial {k}",
                              hardware_id="pm0")
    status.values = [KeyValue(key="barrier_margin", value=f"{0.1 * k:.3f}")]
    msg.status = [status]
    return msg


def multi_array(k: int) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="theta", size=3, stride=3)]
    msg.data = [float(k), 2.0 * k, -1.0]
    return msg


def wrench(k: int) -> WrenchStamped:
    msg = WrenchStamped()
    msg.header.frame_id = "load"
    msg.wrench.force.z = 10.0 + k
    msg.wrench.torque.x = -0.25 * k
    return msg


TOPICS = topics_with({"/joint_states": joint_state, "/diagnostics": diagnostics,
                     "/ilc/theta": multi_array, "/load/wrench": wrench})


@pytest.fixture
def reference_bag(tmp_path: Path):
    folder = tmp_path / "bags" / "trial_001"
    written = write_reference_bag(folder, TOPICS, serialize_message)
    return folder, written


def test_read_bag_and_bag_info_and_decoding(reference_bag):
    folder, written = reference_bag
    messages = list(read_bag(folder))
    assert len(messages) == 397
    assert [m.log_time_ns for m in messages] == sorted(m.log_time_ns for m in messages)
    for topic, (type_name, *_rest) in TOPICS.items():
        mine = [m for m in messages if m.topic == topic]
        assert {m.type_name for m in mine} == {type_name}
        assert [(m.log_time_ns, m.data) for m in mine] == written[topic]
    topic, type_name, log_time, data = messages[-1]  # a plain 4-tuple, too
    assert (topic, log_time) == ("/joint_states", written["/joint_states"][-1][0])
    assert [(m.log_time_ns, m.data) for m in read_bag(folder, "/ilc/theta")] == written[
        "/ilc/theta"]

    info = bag_info(folder)
    meta = load_metadata_yaml(folder)
    assert info["complete"] is True
    assert info["message_count"] == meta["message_count"]
    assert info["start_time_ns"] == meta["starting_time"]["nanoseconds_since_epoch"]
    assert info["duration_ns"] == meta["duration"]["nanoseconds"]
    assert {t: i["message_count"] for t, i in info["topics"].items()} == {
        t: len(m) for t, m in written.items()}
    assert info["topics"]["/ilc/theta"]["type"] == "std_msgs/msg/Float64MultiArray"
    assert info["metadata"]["scenario"]["yaml"] == SCENARIO_YAML

    rclpy_decoded = [m for m in iter_decoded(folder, ["/ilc/theta"])]
    assert isinstance(rclpy_decoded[5].message, Float64MultiArray)
    assert list(rclpy_decoded[5].message.data) == [5.0, 10.0, -1.0]
    rosbags_decoded = list(iter_decoded(folder, ["/diagnostics"], backend="rosbags"))
    assert rosbags_decoded[3].message.status[0].message == "trial 3"
    expected = deserialize_message(written["/load/wrench"][7][1], WrenchStamped)
    decoded = rclpy_decode.deserialize_cdr(written["/load/wrench"][7][1],
                                           "geometry_msgs/msg/WrenchStamped")
    assert decoded == expected


def test_qos_from_rclpy_profile_and_storage_config_lz4(tmp_path):
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    rclpy_qos = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL,
                           deadline=Duration(seconds=1, nanoseconds=500))
    folder = tmp_path / "lz4"
    with Rosbag2Writer(folder, storage_config={"chunkSize": 2048, "compression": "Lz4"}) as w:
        w.add_topic("/j", "sensor_msgs/msg/JointState", [rclpy_qos, QosProfile()])
        for k in range(200):
            w.write("/j", serialize_message(joint_state(k)), T0 + k)
    profiles = load_metadata_yaml(folder)["topics_with_message_count"][0]["topic_metadata"][
        "offered_qos_profiles"]
    assert profiles[0]["reliability"] == "best_effort"
    assert profiles[0]["durability"] == "transient_local"
    assert profiles[0]["depth"] == 5
    assert profiles[0]["deadline"] == {"sec": 1, "nsec": 500}
    # as rosbag2 Jazzy stores what rmw reports of an rclpy default: nothing left to the system
    infinite = {"sec": 9223372036, "nsec": 854775807}
    assert profiles[0]["liveliness"] == "automatic"
    assert profiles[0]["lifespan"] == profiles[0]["liveliness_lease_duration"] == infinite
    assert profiles[1] == QosProfile().to_rosbag2_dict()
    with open(folder / "lz4_0.mcap", "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {"lz4"}
    assert len(summary.chunk_indexes) > 1
    with Reader(folder) as reader:
        assert reader.message_count == 200
        assert len(list(reader.messages())) == 200


def test_an_offered_lease_is_recorded(tmp_path):
    from pm_description import interface as api
    from pm_ros_common.qos import qos_profile, with_liveliness

    offered = with_liveliness(qos_profile(api.REFERENCE_TRAJECTORY), 1.25)
    with Rosbag2Writer(tmp_path / "lease") as writer:
        writer.add_topic("/reference_trajectory", api.REFERENCE_TRAJECTORY.type_name, offered)
    profile = load_metadata_yaml(tmp_path / "lease")["topics_with_message_count"][0][
        "topic_metadata"]["offered_qos_profiles"][0]
    assert profile["liveliness"] == "automatic"
    assert profile["liveliness_lease_duration"] == {"sec": 1, "nsec": 250_000_000}
    assert profile["durability"] == "transient_local"


FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "rosbag2"


def test_pm_replay_replays_a_ros2_bag_record_bag(tmp_path):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String

    received: list[str] = []
    context = Context()
    rclpy.init(context=context)
    node = Node("pm_replay_fixture_test", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    node.create_subscription(String, "/topic", lambda m: received.append(m.data), 10)
    log_path = tmp_path / "replay.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "pm_bag.replay_node", "--ros-args",
             "-p", f"bag:={FIXTURES / 'talker'}", "-p", "rate:=10.0",
             "-p", "topics:=[/topic]", "-p", "start.min_subscribers:=1",
             "-p", "start.timeout:=20.0"], stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 40.0
            while len(received) < 10:
                assert time.monotonic() < deadline, (received, log_path.read_text())
                if proc.poll() is not None and proc.returncode != 0:
                    pytest.fail(f"pm_replay exited {proc.returncode}:\n{log_path.read_text()}")
                executor.spin_once(timeout_sec=0.05)
            code = proc.wait(timeout=15.0)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(5.0)
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
            rclpy.try_shutdown(context=context)
    assert code == 0, log_path.read_text()
    assert received == [f"Hello, world! {k}" for k in range(10)]


def test_pm_replay_says_which_types_it_cannot_replay(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "pm_bag.replay_node", "--ros-args",
         "-p", f"bag:={FIXTURES / 'cdr_test'}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    text = proc.stdout + proc.stderr
    assert "test_msgs/msg/Arrays" in text and "test_msgs/msg/BasicTypes" in text


def test_unacknowledged_waits_on_every_publisher_within_one_deadline_and_names_the_laggards(
        monkeypatch: pytest.MonkeyPatch):
    """The replay's wait for the tail (pm_ros_common.qos.unacknowledged), with stand-ins.

    Each stand-in takes 1.5 s of a fake clock to answer: with one shared deadline of
    2 s the second gets what is left (0.5 s) and the third none.
    """
    from pm_ros_common import qos

    clock = [100.0]
    monkeypatch.setattr(qos.time, "monotonic", lambda: clock[0])

    class Writer:
        def __init__(self, acked: bool) -> None:
            self.acked, self.timeouts = acked, []

        def wait_for_all_acked(self, timeout) -> bool:
            self.timeouts.append(timeout.nanoseconds)
            clock[0] += 1.5
            return self.acked

    writers = {"/joint_states": Writer(True), "/pressure_command": Writer(False),
               "/controller_state": Writer(False)}
    assert qos.unacknowledged(writers, 2.0) == ["/pressure_command", "/controller_state"]
    assert [w.timeouts for w in writers.values()] == [[2_000_000_000], [500_000_000], [0]]
    assert qos.unacknowledged({}, 2.0) == []
