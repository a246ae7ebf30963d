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
