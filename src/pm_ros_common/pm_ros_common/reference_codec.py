"""The latched ``reference_trajectory`` message <-> the pure trajectory objects.

Encoding (:data:`pm_description.interface.REFERENCE_TRAJECTORY`)::

    header.stamp   = t0, the start of learning iteration 1 (integer ns)
    joint_names    = [JOINT_NAME]
    points[m]      m = 0 .. M-1: the lead-in, time_from_start = (m - M) dt  (< 0)
    points[M + k]  k = 0 .. N-1: one period,  time_from_start = k dt        (>= 0)
    each point     positions = [x1r], velocities = [x2r], accelerations = [x2r_dot]

Negative ``time_from_start`` uses the floor convention of
:func:`pm_ros_common.stamps.set_stamp`: ``sec`` negative, ``nanosec`` in
``[0, 1e9)``, so ``-1 ms`` is ``sec = -1, nanosec = 999000000``.

:func:`columns_to_trajectory` is the one decoder: of a message
(:func:`message_to_trajectory`) or of its CDR bytes read column-wise
(:func:`pm_ros_common.cdr.read_joint_trajectory`, what the controller and the
simulator do with the latched message:
:func:`pm_ros_common.serialization.decode_reference`).  It is exact: the sample arrays
come back bit for bit (``float64`` both ways), ``dt`` is the point spacing in
integer nanoseconds, ``period = N dt`` and the lead-in's ``period = M dt``
(``count * dt_ns / 1e9``, the correctly rounded value -- what
:func:`pm_description.trajectory.sinusoid` and
:func:`~pm_description.trajectory.plan_lead_in` hold for a rate that divides a
second).  The message does not carry the value at ``t = T``: the decoded
reference is periodic by construction (it was checked closed by the
publisher), so its ``end_state`` is its own first sample, and the lead-in's
``end_state`` is that same first sample (the orbit's phase 0, as
:func:`~pm_description.trajectory.plan_lead_in` sets it).  Descriptions are
not carried.

No rclpy API is used here (only message classes and the stamp helpers), so the
conversion is testable without a ROS graph.
"""

from __future__ import annotations

import math
from array import array

import numpy as np
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from pm_description.interface import JOINT_NAME, NANOSECONDS_PER_SECOND, sample_period_ns
from pm_ros_common.cdr import TrajectoryColumns, write_joint_trajectory
from pm_ros_common.stamps import set_stamp, stamp_ns
from pm_description.trajectory import PeriodicReference, TrajectoryError

__all__ = ["trajectory_to_message", "trajectory_to_bytes", "message_to_trajectory",
           "columns_to_trajectory",
           "reference_dt_ns",
           "check_reference", "REFERENCE_START_LEAD_NS"]

_DECODED = "from reference_trajectory"

#: A reference is planned from a state sample already published: its lead-in starts
#: (``t0 - M dt``) at most this long after the newest state stamp a node has seen.  Wide,
#: because the latched reference is sent once and an honest one must never be refused
#: (a realtime controller may be seconds behind the plant on a loaded machine); a hostile
#: ``t0 + 1000 s`` is far beyond it.
REFERENCE_START_LEAD_NS = 10 * NANOSECONDS_PER_SECOND


def reference_dt_ns(trajectory: PeriodicReference) -> int:
    """Return the sample period of a trajectory in integer nanoseconds (``period / samples``)."""
    return sample_period_ns(trajectory.samples / trajectory.period)


def _point(x1: float, x2: float, acc: float, tfs_ns: int) -> JointTrajectoryPoint:
    point = JointTrajectoryPoint()
    point.positions = array("d", (x1,))
    point.velocities = array("d", (x2,))
    point.accelerations = array("d", (acc,))
    set_stamp(point.time_from_start, tfs_ns)
    return point


def _common_dt_ns(lead_in: PeriodicReference | None, reference: PeriodicReference) -> int:
    """Return the reference's sample period [ns]; refuse a lead-in of another one."""
    dt_ns = reference_dt_ns(reference)
    if lead_in is not None and reference_dt_ns(lead_in) != dt_ns:
        raise TrajectoryError(f"lead-in sample period {reference_dt_ns(lead_in)} ns differs "
                              f"from the reference's {dt_ns} ns")
    return dt_ns


def trajectory_to_message(lead_in: PeriodicReference | None, reference: PeriodicReference,
                          t0_ns: int) -> JointTrajectory:
    """Build the ``reference_trajectory`` message of a lead-in (or None) and one period.

    ``t0_ns`` is the stamp of learning sample 0 (the first sample after the
    lead-in).  Raises :class:`TrajectoryError` when the lead-in's sample period
    differs from the reference's.
    """
    dt_ns = _common_dt_ns(lead_in, reference)
    msg = JointTrajectory()
    set_stamp(msg.header.stamp, int(t0_ns))
    msg.joint_names = [JOINT_NAME]
    points: list[JointTrajectoryPoint] = []
    if lead_in is not None:
        m_total = lead_in.samples
        for m, (x1, x2, acc) in enumerate(zip(lead_in.x1.tolist(), lead_in.x2.tolist(),
                                              lead_in.x2_dot.tolist())):
            points.append(_point(x1, x2, acc, (m - m_total) * dt_ns))
    for k, (x1, x2, acc) in enumerate(zip(reference.x1.tolist(), reference.x2.tolist(),
                                          reference.x2_dot.tolist())):
        points.append(_point(x1, x2, acc, k * dt_ns))
    msg.points = points
    return msg


def trajectory_to_bytes(lead_in: PeriodicReference | None, reference: PeriodicReference,
                        t0_ns: int) -> bytes:
    """Return the CDR bytes of :func:`trajectory_to_message`'s message, written with numpy.

    The message rclpy deserializes from them is :func:`trajectory_to_message`'s,
    field for field (:func:`pm_ros_common.cdr.write_joint_trajectory`): pm_reference
    publishes these, so planning and sending a 4,000-point lead-in takes about a
    millisecond, not 30-80 (in a composed host, at sample 0, on the loop's thread).
    """
    dt_ns = _common_dt_ns(lead_in, reference)
    parts = [reference] if lead_in is None else [lead_in, reference]
    m_total = 0 if lead_in is None else lead_in.samples
    tfs = (np.arange(m_total + reference.samples, dtype=np.int64) - m_total) * dt_ns
    return write_joint_trajectory(int(t0_ns), "", [JOINT_NAME], tfs,
                                  np.concatenate([p.x1 for p in parts]),
                                  np.concatenate([p.x2 for p in parts]),
                                  np.concatenate([p.x2_dot for p in parts]))


def _scalar_column(counts: np.ndarray, firsts: np.ndarray, field: str) -> np.ndarray:
    """Return the one value per point of a field, or refuse the first point without one."""
    bad = (counts != 1) | ~np.isfinite(firsts)
    if np.any(bad):
        index = int(np.flatnonzero(bad)[0])
        if counts[index] != 1:
            raise TrajectoryError(f"reference_trajectory point {index}: {field} has "
                                  f"{int(counts[index])} values; one joint ({JOINT_NAME!r}) "
                                  "needs exactly 1")
        raise TrajectoryError(f"reference_trajectory point {index}: {field} = "
                              f"[{float(firsts[index])!r}] is not finite")
    return firsts


def _message_columns(msg: JointTrajectory) -> TrajectoryColumns:
    points = msg.points
    columns: list[np.ndarray] = [np.array([stamp_ns(p.time_from_start) for p in points],
                                          dtype=np.int64)]
    for field in ("positions", "velocities", "accelerations"):
        values = [getattr(p, field) for p in points]
        columns.append(np.array([len(v) for v in values], dtype=np.int64))
        columns.append(np.array([v[0] if len(v) else math.nan for v in values], dtype=float))
    return TrajectoryColumns(stamp_ns(msg.header.stamp), list(msg.joint_names), *columns)


def message_to_trajectory(msg: JointTrajectory
                          ) -> tuple[PeriodicReference | None, PeriodicReference, int, int]:
    """Decode ``reference_trajectory``: ``(lead_in or None, reference, t0_ns, dt_ns)``.

    Exact inverse of :func:`trajectory_to_message` for the sample arrays (see
    the module docstring for ``period`` and ``end_state``); the rules are
    :func:`columns_to_trajectory`'s.
    """
    return columns_to_trajectory(_message_columns(msg))


def columns_to_trajectory(columns: TrajectoryColumns
                          ) -> tuple[PeriodicReference | None, PeriodicReference, int, int]:
    """Decode ``reference_trajectory`` read column-wise (from a message or its CDR bytes).

    Refuses, with :class:`TrajectoryError` naming the offending value, a message
    whose joint is not :data:`JOINT_NAME`, whose points are not one finite value
    each, or whose ``time_from_start`` are not the grid ``(m - M) dt`` / ``k dt``
    in order.
    """
    if list(columns.joint_names) != [JOINT_NAME]:
        raise TrajectoryError(f"reference_trajectory joint_names = {list(columns.joint_names)!r}"
                              f"; expected [{JOINT_NAME!r}]")
    tfs = columns.time_from_start_ns
    m_total = int(np.count_nonzero(tfs < 0))
    n_total = len(tfs) - m_total
    if n_total < 2:
        raise TrajectoryError(f"reference_trajectory has {n_total} points with "
                              "time_from_start >= 0; a period needs at least 2")
    dt_ns = int(tfs[m_total + 1])
    if dt_ns <= 0:
        raise TrajectoryError(f"reference_trajectory point {m_total + 1}: time_from_start = "
                              f"{dt_ns} ns; the sample period must be > 0")
    # Python ints: (i - M) dt must not wrap where int64 would (a hostile dt near 2**63).
    if (len(tfs) - m_total) * dt_ns >= 2**63 or m_total * dt_ns >= 2**63:
        raise TrajectoryError(f"reference_trajectory: dt = {dt_ns} ns over {len(tfs)} points "
                              "overflows a 64-bit time_from_start")
    off_grid = np.flatnonzero(tfs != (np.arange(len(tfs), dtype=np.int64) - m_total) * dt_ns)
    if off_grid.size:
        i = int(off_grid[0])
        raise TrajectoryError(
            f"reference_trajectory point {i}: time_from_start = {int(tfs[i])} ns, expected "
            f"{(i - m_total) * dt_ns} ns (({i} - {m_total} lead-in points) * dt = {dt_ns} ns)")
    x1 = _scalar_column(columns.positions_count, columns.positions_first, "positions")
    x2 = _scalar_column(columns.velocities_count, columns.velocities_first, "velocities")
    acc = _scalar_column(columns.accelerations_count, columns.accelerations_first,
                         "accelerations")
    start = (float(x1[m_total]), float(x2[m_total]), float(acc[m_total]))
    reference = PeriodicReference(x1[m_total:], x2[m_total:], acc[m_total:],
                                  n_total * dt_ns / NANOSECONDS_PER_SECOND, start,
                                  description=_DECODED)
    lead_in = None
    if m_total:
        lead_in = PeriodicReference(x1[:m_total], x2[:m_total], acc[:m_total],
                                    m_total * dt_ns / NANOSECONDS_PER_SECOND, start,
                                    description=f"lead-in {_DECODED}")
    return lead_in, reference, columns.stamp_ns, dt_ns


def check_reference(lead_in: PeriodicReference | None, reference: PeriodicReference,
                    t0_ns: int, dt_ns: int, expected_dt_ns: int, position_limit: float,
                    velocity_limit: float, newest_stamp_ns: int,
                    max_lead_ns: int = REFERENCE_START_LEAD_NS) -> None:
    """Refuse a decoded reference a node must not use, with :class:`TrajectoryError`.

    For every node that reads the latched ``reference_trajectory`` (the
    controller, the plants), before it is used: its sample period is the
    node's (``expected_dt_ns``); every point of the lead-in and the period is
    strictly inside the constraints (``|x1r| < position_limit``, ``|x2r| <
    velocity_limit``); its lead-in starts no later than ``max_lead_ns`` after
    ``newest_stamp_ns``, the newest state stamp the node knows (its own clock
    for a plant): pm_reference plans it from a published sample.
    """
    if dt_ns != expected_dt_ns:
        raise TrajectoryError(f"reference_trajectory has dt = {dt_ns} ns; this node runs at "
                              f"dt = {expected_dt_ns} ns")
    for part, name in ((lead_in, "lead-in"), (reference, "period")):
        if part is None:
            continue
        for values, field, limit, unit in ((part.x1, "positions", position_limit, "m"),
                                           (part.x2, "velocities", velocity_limit, "m/s")):
            peak = float(max(abs(float(values.max())), abs(float(values.min()))))
            if not peak < limit:
                raise TrajectoryError(
                    f"reference_trajectory {name}: |{field}| reaches {peak!r} {unit}, not "
                    f"inside the constraint {limit:g} {unit}")
    lead_samples = lead_in.samples if lead_in is not None else 0
    start_ns = t0_ns - lead_samples * dt_ns
    if start_ns - newest_stamp_ns > max_lead_ns:
        raise TrajectoryError(
            f"reference_trajectory t0 = {t0_ns} ns puts its start ({lead_samples} lead-in "
            f"samples before t0) {(start_ns - newest_stamp_ns) * 1e-9:.3f} s after the newest "
            f"state stamp {newest_stamp_ns} ns (at most {max_lead_ns * 1e-9:g} s: a reference "
            "is planned from a published sample)")
