"""reference_trajectory encoding (pm_ros_common.reference_codec): exact round trip, no ROS graph."""

from __future__ import annotations

import numpy as np
import pytest
from builtin_interfaces.msg import Duration

from pm_description.interface import JOINT_NAME
from pm_ros_common.stamps import set_stamp, stamp_ns
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_description.trajectory import TrajectoryError, plan_lead_in, sinusoid
from pm_ros_common.reference_codec import message_to_trajectory, trajectory_to_message

RATE = 1000.0
DT_NS = 1_000_000


def _same(a, b) -> None:
    """Bit-exact equality of two float arrays."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype == np.float64 and a.shape == b.shape
    assert np.array_equal(a.view(np.int64), b.view(np.int64))


def _assert_reference_equal(decoded, original) -> None:
    _same(decoded.x1, original.x1)
    _same(decoded.x2, original.x2)
    _same(decoded.x2_dot, original.x2_dot)
    assert decoded.period == original.period
    assert decoded.samples == original.samples
    assert decoded.dt == original.dt


def test_round_trip_without_lead_in_is_exact():
    ref = sinusoid(0.015, 1.0, RATE)
    t0 = 123 * DT_NS + 5 * 1_000_000_000
    msg = trajectory_to_message(None, ref, t0)
    assert list(msg.joint_names) == [JOINT_NAME]
    assert stamp_ns(msg.header.stamp) == t0
    assert len(msg.points) == ref.samples
    assert [stamp_ns(p.time_from_start) for p in msg.points] == [k * DT_NS for k in range(1000)]

    lead, decoded, t0_back, dt_ns = message_to_trajectory(msg)
    assert lead is None and t0_back == t0 and dt_ns == DT_NS
    _assert_reference_equal(decoded, ref)
    # periodic by construction: the end state is the start
    assert decoded.end_state == (ref.x1[0], ref.x2[0], ref.x2_dot[0])
    assert decoded.closure_gap() == (0.0, 0.0)


@pytest.mark.parametrize("period", [1.0, 0.3, 0.25])
def test_round_trip_with_lead_in_is_exact(period):
    ref = sinusoid(0.015, period, RATE, offset=0.001)
    lead = plan_lead_in(ref, 0.0, 0.0, 1.0, RATE, 1e-6, 1e-5)
    assert lead is not None
    m = lead.samples
    t0 = 7 * DT_NS + m * DT_NS
    msg = trajectory_to_message(lead, ref, t0)
    assert len(msg.points) == m + ref.samples
    tfs = [stamp_ns(p.time_from_start) for p in msg.points]
    assert tfs == [(i - m) * DT_NS for i in range(m + ref.samples)]

    lead_back, decoded, t0_back, dt_ns = message_to_trajectory(msg)
    assert t0_back == t0 and dt_ns == DT_NS
    _assert_reference_equal(decoded, ref)
    _assert_reference_equal(lead_back, lead)
    assert lead_back.end_state == lead.end_state      # the orbit's phase 0, as planned


def test_scenario_lead_in_round_trips():
    scenario = load_scenario(paper_scenario_path("paper_case1")).with_values(
        initial_state__mode="rest")
    ref, lead = scenario.reference(), scenario.lead_in()
    lead_back, decoded, _, _ = message_to_trajectory(trajectory_to_message(lead, ref, 0))
    _assert_reference_equal(decoded, ref)
    _assert_reference_equal(lead_back, lead)
    assert lead_back.end_state == lead.end_state


def test_negative_time_from_start_uses_floor_seconds():
    ref = sinusoid(0.015, 1.0, RATE)
    lead = plan_lead_in(ref, 0.0, 0.0, 1.0, RATE, 1e-6, 1e-5)
    msg = trajectory_to_message(lead, ref, 0)
    m = lead.samples
    first, last_lead, zero = msg.points[0], msg.points[m - 1], msg.points[m]
    assert (last_lead.time_from_start.sec, last_lead.time_from_start.nanosec) == (-1, 999_000_000)
    secs, rest = divmod(-m * DT_NS, 1_000_000_000)
    assert (first.time_from_start.sec, first.time_from_start.nanosec) == (secs, rest)
    assert (zero.time_from_start.sec, zero.time_from_start.nanosec) == (0, 0)
    d = Duration()
    set_stamp(d, -1)
    assert (d.sec, d.nanosec) == (-1, 999_999_999) and stamp_ns(d) == -1


def test_decoder_refuses_malformed_messages():
    ref = sinusoid(0.015, 1.0, RATE)
    msg = trajectory_to_message(None, ref, 0)
    msg.joint_names = ["other_joint"]
    with pytest.raises(TrajectoryError, match="other_joint"):
        message_to_trajectory(msg)

    msg = trajectory_to_message(None, ref, 0)
    set_stamp(msg.points[5].time_from_start, 5 * DT_NS + 1)
    with pytest.raises(TrajectoryError, match="point 5: time_from_start = 5000001 ns"):
        message_to_trajectory(msg)

    msg = trajectory_to_message(None, ref, 0)
    msg.points[3].positions = [0.0, 1.0]
    with pytest.raises(TrajectoryError, match="point 3: positions has 2 values"):
        message_to_trajectory(msg)


# --- the CDR bytes read column-wise (pm_ros_common.cdr.read_joint_trajectory) -------------

def _cdr(stamp_ns: int, names: list[str], points: list[tuple[list[float], ...]],
         tfs_ns: list[int], frame_id: str = "") -> bytes:
    """Little-endian CDR of a JointTrajectory, written from the XCDR1 rules (not rclpy's)."""
    import struct
    out = bytearray(b"\x00\x01\x00\x00")

    def align(size: int) -> None:
        out.extend(b"\xee" * ((-(len(out) - 4)) % size))   # padding bytes are undefined

    def string(text: str) -> None:
        raw = text.encode() + b"\x00"
        align(4)
        out.extend(struct.pack("<I", len(raw)) + raw)

    out.extend(struct.pack("<iI", *divmod(stamp_ns, 10**9)))
    string(frame_id)
    align(4)
    out.extend(struct.pack("<I", len(names)))
    for name in names:
        string(name)
    align(4)
    out.extend(struct.pack("<I", len(points)))
    for arrays, t in zip(points, tfs_ns):
        for values in arrays:
            align(4)
            out.extend(struct.pack("<I", len(values)))
            if values:
                align(8)
                out.extend(struct.pack(f"<{len(values)}d", *values))
        align(4)
        out.extend(struct.pack("<iI", *divmod(t, 10**9)))
    return bytes(out)


def _reference_cdr(lead, ref, t0: int, frame_id: str = "") -> bytes:
    parts = ([lead] if lead is not None else []) + [ref]
    x1, x2, acc = (np.concatenate([getattr(p, name) for p in parts])
                   for name in ("x1", "x2", "x2_dot"))
    m = lead.samples if lead is not None else 0
    return _cdr(t0, [JOINT_NAME], [([a], [b], [c], []) for a, b, c in zip(x1, x2, acc)],
                [(i - m) * DT_NS for i in range(len(x1))], frame_id)


@pytest.mark.parametrize("frame_id", ["", "a", "abcd", "odom"])
def test_cdr_bytes_decode_as_the_message_does(frame_id):
    from pm_ros_common.cdr import read_joint_trajectory
    from pm_ros_common.reference_codec import columns_to_trajectory
    for period in (1.0, 0.251):
        ref = sinusoid(0.015, period, RATE, offset=0.001)
        for lead in (None, plan_lead_in(ref, 0.0, 0.0, 1.0, RATE, 1e-6, 1e-5)):
            t0 = 5 * 10**9 + 3 * DT_NS
            want = message_to_trajectory(trajectory_to_message(lead, ref, t0))
            data = _reference_cdr(lead, ref, t0, frame_id)
            got = columns_to_trajectory(read_joint_trajectory(data))
            assert got[2:] == want[2:]
            assert (got[0] is None) == (want[0] is None)
            for a, b in zip(got[:2], want[:2]):
                if b is not None:
                    _assert_reference_equal(a, b)
                    assert (a.end_state, a.description) == (b.end_state, b.description)


def test_cdr_points_of_other_shapes_are_read_one_by_one_and_refused_by_the_codec():
    from pm_ros_common.cdr import read_joint_trajectory
    from pm_ros_common.reference_codec import columns_to_trajectory
    points = [([0.001], [0.0], [0.0], [])] * 6
    points[4] = ([0.001, 0.002], [0.0], [0.0], [1.0])     # two positions at point 4
    data = _cdr(0, [JOINT_NAME], points, [k * DT_NS for k in range(6)])
    columns = read_joint_trajectory(data)
    assert list(columns.positions_count) == [1, 1, 1, 1, 2, 1]
    assert columns.positions_first[4] == 0.001 and columns.time_from_start_ns[5] == 5 * DT_NS
    with pytest.raises(TrajectoryError, match="point 4: positions has 2 values"):
        columns_to_trajectory(columns)
    points[4] = ([0.001], [], [0.0], [])
    with pytest.raises(TrajectoryError, match="point 4: velocities has 0 values"):
        columns_to_trajectory(read_joint_trajectory(
            _cdr(0, [JOINT_NAME], points, [k * DT_NS for k in range(6)])))


def test_truncated_and_hostile_cdr_bytes_are_refused_with_the_field_and_byte():
    import struct
    from pm_ros_common.cdr import read_joint_trajectory
    ref = sinusoid(0.015, 0.01, RATE)
    data = _reference_cdr(None, ref, 0)
    for cut in range(2, len(data)):
        why = read_joint_trajectory(data[:cut])
        assert isinstance(why, str) and why.startswith(f"{cut} bytes") and "needs" in why, why
    assert "encapsulation" in read_joint_trajectory(b"\x00\x00" + data[2:])   # big-endian
    assert "encapsulation" in read_joint_trajectory(b"")
    # a points count of 2**32 - 1 is refused from the bytes left, before any allocation
    at = data.index(struct.pack("<I", ref.samples))
    huge = data[:at] + struct.pack("<I", 2**32 - 1) + data[at + 4:]
    assert "points' count 4294967295" in read_joint_trajectory(huge)
    names_at = 20     # after the encapsulation, the stamp and the empty frame_id
    assert struct.unpack_from("<I", data, names_at) == (1,)
    assert "joint_names' count" in read_joint_trajectory(
        data[:names_at] + struct.pack("<I", 10**9) + data[names_at + 4:])


def test_written_trajectory_bytes_read_back_bit_for_bit():
    """write_joint_trajectory is the inverse of read_joint_trajectory for one-value points."""
    from pm_ros_common.cdr import read_joint_trajectory, write_joint_trajectory
    rng = np.random.default_rng(11)
    for points in (0, 1, 2, 3, 4, 5, 17, 1000, 4001):
        for frame_id in ("", "a", "abc", "abcd"):
            for names in ([JOINT_NAME], ["a", "bcd"]):
                tfs = rng.integers(-5 * 10**9, 5 * 10**9, points)
                values = rng.normal(size=(3, points))
                values[:, ::7] = np.array([-0.0, np.inf, 5e-324])[:, None]   # edge values
                data = write_joint_trajectory(42_000_000_007, frame_id, names, tfs, *values)
                columns = read_joint_trajectory(data)
                assert not isinstance(columns, str), columns
                assert columns.stamp_ns == 42_000_000_007
                assert columns.joint_names == names
                assert np.array_equal(columns.time_from_start_ns, tfs)
                for count, first, want in ((columns.positions_count, columns.positions_first,
                                            values[0]),
                                           (columns.velocities_count, columns.velocities_first,
                                            values[1]),
                                           (columns.accelerations_count,
                                            columns.accelerations_first, values[2])):
                    assert np.all(count == 1)
                    assert np.array_equal(first.view(np.int64), want.view(np.int64))


def test_trajectory_bytes_decode_to_the_planned_reference():
    from pm_ros_common.cdr import read_joint_trajectory
    from pm_ros_common.reference_codec import columns_to_trajectory, trajectory_to_bytes
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    reference = scenario.reference()
    lead = scenario.with_values(initial_state__mode="rest").lead_in(reference)
    for lead_in in (None, lead):
        got_lead, got_reference, t0, dt_ns = columns_to_trajectory(
            read_joint_trajectory(trajectory_to_bytes(lead_in, reference, 123_456_789)))
        assert (t0, dt_ns) == (123_456_789, 1_000_000)
        for got, want in ((got_reference, reference), (got_lead, lead_in)):
            if want is None:
                assert got is None
                continue
            for name in ("x1", "x2", "x2_dot"):
                assert np.array_equal(getattr(got, name), getattr(want, name))
