"""pm_ros_common.cdr against rclpy's own CDR serializer (the reference implementation)."""

from __future__ import annotations

import array
import math
import random
from typing import Any

import pytest

pytest.importorskip("rclpy")
# The imports below need rclpy, so they follow the skip (E402).

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import FluidPressure, JointState  # noqa: E402

from pm_ros_common.cdr import CdrTemplate, find_double, joint_names_bytes, \
    read_joint_state  # noqa: E402
from pm_ros_common.serialization import serialize_exact  # noqa: E402
from pm_description.interface import JOINT_NAME  # noqa: E402

NAMES = joint_names_bytes([JOINT_NAME])


def joint_state(stamp_ns: int, x1: float, x2: float, frame_id: str = "",
                names: list[str] | None = None, effort: list[float] | None = None) -> JointState:
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = frame_id
    msg.name = [JOINT_NAME] if names is None else names
    msg.position = [x1]
    msg.velocity = [x2]
    if effort is not None:
        msg.effort = effort
    return msg


@pytest.mark.parametrize("frame_id", ["", "a", "ab", "abc", "abcd", "base_link_frame"])
def test_read_joint_state_equals_rclpy_for_every_frame_id_padding(frame_id):
    rng = random.Random(len(frame_id))
    for _ in range(50):
        stamp = rng.randrange(0, 2**31) * 1_000_000_000 + rng.randrange(0, 10**9)
        x1, x2 = rng.uniform(-1, 1), rng.uniform(-1, 1)
        data = serialize_message(joint_state(stamp, x1, x2, frame_id))
        assert read_joint_state(data, NAMES) == (stamp, x1, x2)


def test_special_values_come_through_bit_for_bit():
    for x1 in (math.nan, math.inf, -math.inf, -0.0, 5e-324):
        t, y1, y2 = read_joint_state(serialize_message(joint_state(7, x1, 1.0)), NAMES)
        assert t == 7 and y2 == 1.0
        assert repr(y1) == repr(x1)


@pytest.mark.parametrize("msg", [
    joint_state(1, 0.0, 0.0, names=["other_joint"]),
    joint_state(1, 0.0, 0.0, names=[JOINT_NAME, "second"]),
    joint_state(1, 0.0, 0.0, names=[]),
])
def test_other_joint_names_take_the_slow_path(msg):
    assert read_joint_state(serialize_message(msg), NAMES) is None


def test_other_array_lengths_and_truncation_take_the_slow_path():
    msg = joint_state(1, 0.0, 0.0)
    msg.position = [0.0, 1.0]
    assert read_joint_state(serialize_message(msg), NAMES) is None
    msg = joint_state(1, 0.0, 0.0)
    msg.velocity = []
    assert read_joint_state(serialize_message(msg), NAMES) is None
    data = serialize_message(joint_state(1, 0.0, 0.0))
    for cut in (3, 10, 20, len(data) - 9):
        assert read_joint_state(data[:cut], NAMES) is None
    assert read_joint_state(b"\x00\x00" + data[2:], NAMES) is None       # big-endian


def test_effort_does_not_matter():
    data = serialize_message(joint_state(3, 0.25, -0.5, effort=[9.0]))
    assert read_joint_state(data, NAMES) == (3, 0.25, -0.5)


def test_a_fluid_pressure_template_serializes_as_rclpy_does():
    msg = FluidPressure()
    msg.header.frame_id = "pm_muscle_link"
    msg.fluid_pressure = 123456.789
    template = CdrTemplate(serialize_message(msg), [find_double(serialize_message(msg),
                                                                123456.789)])
    for stamp, pressure in ((0, 0.0), (1_797_000_000_123_456_789, 338536.0), (5, -1.5)):
        expected = FluidPressure()
        expected.header.frame_id = "pm_muscle_link"
        expected.header.stamp.sec, expected.header.stamp.nanosec = divmod(stamp, 10**9)
        expected.fluid_pressure = pressure
        assert template.pack1(stamp, pressure) == serialize_message(expected)
        back = deserialize_message(template.pack([stamp][0], [pressure]), FluidPressure)
        assert back.fluid_pressure == pressure


def test_a_labelled_joint_state_template_packs_all_values():
    labels = [f"label_{i}" for i in range(14)]
    markers = [1e300 + i * 1e285 for i in range(14)]
    msg = JointState()
    msg.name = labels
    msg.position = array.array("d", markers)
    data = serialize_message(msg)
    template = CdrTemplate(data, [find_double(data, m) for m in markers])
    values = [float(i) / 7.0 for i in range(14)]
    back = deserialize_message(template.pack(42_000_000_001, values), JointState)
    assert list(back.position) == values and list(back.name) == labels
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (42, 1)


def test_a_marker_that_is_not_unique_is_refused():
    with pytest.raises(ValueError, match="exactly once"):
        find_double(serialize_message(FluidPressure()), 0.0)


def test_templates_are_exact_so_that_strict_readers_accept_them():
    """Templates are exact, so that strict readers accept them.

    rclpy's serialize_message leaves stale bytes after a JointState; serialize_exact
    trims them, and rosbags (which checks the size) reads the patched template.
    """
    from rosbags.typesys import Stores, get_typestore

    from pm_ros_common.serialization import serialize_exact

    store = get_typestore(Stores.ROS2_JAZZY)
    msg = JointState()
    msg.name = [f"label_{i}" for i in range(14)]
    markers = [1e300 + i * 1e285 for i in range(14)]
    msg.position = array.array("d", markers)
    data = serialize_exact(msg)
    assert len(data) < len(serialize_message(msg))     # the stale tail is gone
    template = CdrTemplate(data, [find_double(data, m) for m in markers])
    decoded = store.deserialize_cdr(template.pack(5, [0.5] * 14), "sensor_msgs/msg/JointState")
    assert list(decoded.position) == [0.5] * 14 and decoded.header.stamp.nanosec == 5
    pressure = FluidPressure()
    pressure.fluid_pressure = 1e300
    data = serialize_exact(pressure)
    decoded = store.deserialize_cdr(CdrTemplate(data, [find_double(data, 1e300)]).pack1(9, 2.0),
                                    "sensor_msgs/msg/FluidPressure")
    assert decoded.fluid_pressure == 2.0


@pytest.mark.parametrize("tfs_ns", [0, 1_500_000, -1_000_000, -2_999_000_000, 7_000_000_000])
def test_a_one_point_trajectory_template_with_a_negative_time_from_start(tfs_ns):
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from pm_ros_common.cdr import find_time
    from pm_ros_common.serialization import serialize_exact

    msg = JointTrajectory()
    msg.joint_names = [JOINT_NAME]
    point = JointTrajectoryPoint(positions=[1e300], velocities=[1.1e300], accelerations=[1.2e300],
                                 time_from_start=Duration(sec=123456789, nanosec=987654321))
    msg.points = [point]
    data = serialize_exact(msg)
    template = CdrTemplate(data, [find_double(data, m) for m in (1e300, 1.1e300, 1.2e300)],
                           duration_offset=find_time(data, 123456789, 987654321))
    back = deserialize_message(template.pack_with_duration(11_000_000_123, [0.1, 0.2, 0.3],
                                                           tfs_ns), JointTrajectory)
    (p,) = back.points
    assert (list(p.positions), list(p.velocities), list(p.accelerations)) == ([0.1], [0.2], [0.3])
    assert p.time_from_start.sec * 10**9 + p.time_from_start.nanosec == tfs_ns
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (11, 123)
    assert list(back.joint_names) == [JOINT_NAME]


def test_read_stamp():
    from pm_ros_common.cdr import read_stamp

    assert read_stamp(serialize_message(joint_state(12_000_000_345, 0.0, 0.0))) == 12_000_000_345
    assert read_stamp(b"\x00\x00" + bytes(20)) is None


@pytest.mark.parametrize("frame_id", ["", "pm_muscle_link", "abc", "abcdefg"])
def test_read_fluid_pressure_equals_rclpy(frame_id):
    from pm_ros_common.cdr import read_fluid_pressure

    msg = FluidPressure()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec, msg.header.stamp.nanosec = 1_797_000_000, 999_999_999
    for pressure in (0.0, 338536.0, -1.0e-300, math.inf):
        msg.fluid_pressure = pressure
        msg.variance = 7.0
        assert read_fluid_pressure(serialize_message(msg)) == \
            (1_797_000_000_999_999_999, pressure)
    assert read_fluid_pressure(serialize_message(msg)[:14]) is None


# --- reference_trajectory: read_joint_trajectory / decode_reference against rclpy ---------

def _trajectory(rng: random.Random, points: int, lead: int, frame_id: str = "",
                names: list[str] | None = None, counts: tuple[int, ...] | None = None) -> Any:
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    msg = JointTrajectory()
    msg.header.stamp.sec, msg.header.stamp.nanosec = rng.randrange(0, 2**31), rng.randrange(10**9)
    msg.header.frame_id = frame_id
    msg.joint_names = [JOINT_NAME] if names is None else names
    dt_ns = rng.choice((1_000_000, 500_000, 2_000_000))
    out = []
    for i in range(points):
        p = JointTrajectoryPoint()
        n = (1, 1, 1, 0) if counts is None else tuple(rng.choice(counts) for _ in range(4))
        p.positions, p.velocities, p.accelerations, p.effort = (
            [rng.uniform(-0.02, 0.02) for _ in range(k)] for k in n)
        p.time_from_start.sec, p.time_from_start.nanosec = divmod((i - lead) * dt_ns, 10**9)
        out.append(p)
    msg.points = out
    return msg


def _columns_of(msg: Any) -> tuple:
    def first(v: Any) -> float:
        return v[0] if len(v) else math.nan
    pts = msg.points
    return ([p.time_from_start.sec * 10**9 + p.time_from_start.nanosec for p in pts],
            [len(p.positions) for p in pts], [first(p.positions) for p in pts],
            [len(p.velocities) for p in pts], [first(p.velocities) for p in pts],
            [len(p.accelerations) for p in pts], [first(p.accelerations) for p in pts])


def _same_columns(columns: Any, msg: Any) -> None:
    import numpy as np
    assert columns.stamp_ns == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    assert columns.joint_names == list(msg.joint_names)
    ours = (columns.time_from_start_ns, columns.positions_count, columns.positions_first,
            columns.velocities_count, columns.velocities_first, columns.accelerations_count,
            columns.accelerations_first)
    for got, want in zip(ours, _columns_of(msg)):
        want = np.asarray(want, dtype=got.dtype)
        assert got.shape == want.shape
        assert np.array_equal(got.view(np.int64), want.view(np.int64))   # bit for bit


@pytest.mark.parametrize("frame_id", ["", "a", "abc", "abcd", "map"])
def test_read_joint_trajectory_equals_rclpy_on_generated_references(frame_id):
    from trajectory_msgs.msg import JointTrajectory
    from pm_ros_common.cdr import read_joint_trajectory
    rng = random.Random(len(frame_id))
    for points in (1, 2, 3, 4, 5, 17, 1000, 1001, 2999):
        for lead in {0, min(points, 3), points // 2}:
            data = serialize_message(_trajectory(rng, points, lead, frame_id))
            columns = read_joint_trajectory(data)
            assert not isinstance(columns, str), columns
            _same_columns(columns, deserialize_message(data, JointTrajectory))


def test_read_joint_trajectory_equals_rclpy_on_points_of_any_shape():
    from trajectory_msgs.msg import JointTrajectory
    from pm_ros_common.cdr import read_joint_trajectory
    rng = random.Random(3)
    for trial in range(200):
        names = [JOINT_NAME] if trial % 3 else ["a" * rng.randrange(0, 9)
                                                for _ in range(rng.randrange(0, 4))]
        msg = _trajectory(rng, rng.randrange(0, 40), rng.randrange(0, 5), "f" * (trial % 7),
                          names, counts=(0, 1, 1, 1, 2, 3))
        data = serialize_message(msg)
        columns = read_joint_trajectory(data)
        assert not isinstance(columns, str), columns
        _same_columns(columns, deserialize_message(data, JointTrajectory))


def test_decode_reference_equals_rclpy_and_message_to_trajectory():
    import numpy as np
    from trajectory_msgs.msg import JointTrajectory
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ros_common.reference_codec import message_to_trajectory, trajectory_to_message
    from pm_ros_common.serialization import decode_reference
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    reference = scenario.reference()
    lead = scenario.with_values(initial_state__mode="rest").lead_in(reference)
    assert lead is not None
    for lead_in in (None, lead):
        for t0 in (0, 123_456_789, 1_797_369_652_056_000_000):
            data = serialize_message(trajectory_to_message(lead_in, reference, t0))
            fast = decode_reference(data, JointTrajectory)
            slow = message_to_trajectory(deserialize_message(data, JointTrajectory))
            assert fast[2:] == slow[2:] == (t0, 1_000_000)
            for a, b in zip(fast[:2], slow[:2]):
                if b is None:
                    assert a is None
                    continue
                for name in ("x1", "x2", "x2_dot"):
                    assert np.array_equal(getattr(a, name).view(np.int64),
                                          getattr(b, name).view(np.int64))
                assert (a.period, a.end_state, a.description) == (
                    b.period, b.end_state, b.description)


def test_every_truncation_that_cuts_the_message_is_refused_with_a_reason():
    """Every prefix short of the message is refused, naming the field that runs past the end.

    rclpy is laxer: a prefix cutting the last point's sequence comes back as a message
    whose last point has empty arrays (measured); the reader refuses those too.  A
    prefix that holds the whole message (rclpy's stale bytes after it) decodes as rclpy's.
    """
    from trajectory_msgs.msg import JointTrajectory
    from pm_ros_common.cdr import read_joint_trajectory
    rng = random.Random(5)
    for msg in (_trajectory(rng, 6, 2, "ab"),
                _trajectory(rng, 5, 0, "", ["x", "yz"], counts=(0, 1, 2))):
        data = serialize_message(msg)
        exact = len(serialize_exact(msg))
        assert exact < len(data)    # stale bytes: the prefixes from exact on hold the message
        for cut in range(len(data)):
            prefix = data[:cut]
            try:
                decoded = deserialize_message(prefix, JointTrajectory)
            except Exception:  # noqa: BLE001 - rclpy raises RMWError on short bytes
                decoded = None
            columns = read_joint_trajectory(prefix)
            if cut < exact:
                assert isinstance(columns, str) and ("needs" in columns or cut < 2), (cut, columns)
            else:   # stale bytes after the message: the prefix still holds all of it
                _same_columns(columns, decoded)


def test_hostile_bytes_never_raise_and_decode_only_as_rclpy_decodes_them():
    """Mutated and random bytes: a reason or rclpy's own message, never an exception."""
    from trajectory_msgs.msg import JointTrajectory
    from pm_ros_common.cdr import read_joint_trajectory
    rng = random.Random(11)
    base = bytearray(serialize_message(_trajectory(rng, 8, 3, "abc")))
    refused = 0
    for trial in range(3000):
        data = bytearray(base)
        for _ in range(rng.randrange(1, 4)):
            at = rng.randrange(2, len(data))
            data[at] = rng.randrange(256)
        if trial % 5 == 0:
            data = data[:rng.randrange(len(data))]
        if trial % 7 == 0:
            noise = bytes(rng.randrange(256) for _ in range(rng.randrange(80)))
            data = bytearray(b"\x00\x01\x00\x00" + noise)
        data = bytes(data)
        columns = read_joint_trajectory(data)
        try:
            decoded = deserialize_message(data, JointTrajectory)
        except Exception:  # noqa: BLE001 - RMWError, UnicodeDecodeError, ...
            decoded = None
        if isinstance(columns, str):
            refused += 1
        else:   # what the reader accepts, rclpy reads the same
            assert decoded is not None, trial
            _same_columns(columns, decoded)
    assert refused > 500


def test_trajectory_bytes_deserialize_to_the_message_rclpy_builds():
    """pm_reference's numpy-written reference_trajectory is trajectory_to_message's message.

    (rclpy's own bytes differ in their padding and the slack after the message:
    the fields are compared, through rclpy's deserializer.)
    """
    import numpy as np
    from trajectory_msgs.msg import JointTrajectory
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ros_common.cdr import write_joint_trajectory
    from pm_ros_common.reference_codec import trajectory_to_bytes, trajectory_to_message
    for case in ("paper_case1", "paper_case2"):
        scenario = load_scenario(paper_scenario_path(case))
        reference = scenario.reference()
        for mode in ("rest", "on_orbit"):
            lead = scenario.with_values(initial_state__mode=mode).lead_in(reference)
            for t0 in (0, 1_797_369_652_056_000_000):
                ours = deserialize_message(trajectory_to_bytes(lead, reference, t0),
                                           JointTrajectory)
                assert ours == trajectory_to_message(lead, reference, t0), (case, mode, t0)
    rng = np.random.default_rng(5)
    for points in (0, 1, 2, 3, 4, 5, 6, 7, 63, 1000):
        for frame_id in ("", "a", "ab", "abc", "abcd"):
            for names in ([JOINT_NAME], [], ["a", "bcd", "efghi"]):
                tfs = rng.integers(-3 * 10**9, 3 * 10**9, points)
                values = rng.normal(size=(3, points))
                msg = deserialize_message(
                    write_joint_trajectory(1_797_369_652_056_000_123, frame_id, names, tfs,
                                           *values), JointTrajectory)
                assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_797_369_652,
                                                                            56_000_123)
                assert (msg.header.frame_id, list(msg.joint_names)) == (frame_id, names)
                assert len(msg.points) == points
                for i, point in enumerate(msg.points):
                    assert [list(point.positions), list(point.velocities),
                            list(point.accelerations), list(point.effort)] == [
                        [values[0, i]], [values[1, i]], [values[2, i]], []]
                    assert (point.time_from_start.sec * 10**9 + point.time_from_start.nanosec
                            == tfs[i])
