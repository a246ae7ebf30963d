r"""pm_reference: the scenario's periodic reference and lead-in as a ROS 2 node.

Topics (names, types, QoS and units are those of :mod:`pm_description.interface`):

* sub ``joint_states`` (:data:`~pm_description.interface.STATE`): the plant's samples.
* pub ``reference_trajectory`` (:data:`~pm_description.interface.REFERENCE_TRAJECTORY`,
  latched, once): planned on the first state sample -- the lead-in onto the
  orbit (``time_from_start < 0``) and one period (``0 <= time_from_start < T``),
  ``header.stamp = t0``; encoding in :mod:`pm_ros_common.reference_codec`.
* pub ``reference`` (:data:`~pm_description.interface.REFERENCE`): for every
  state sample (the first included) one point, same stamp, ``time_from_start =
  t - t0`` (signed): learning sample ``n = (t - t0) / dt``; ``n >= 0`` gives the
  period sample ``n % N``; ``n < 0`` the lead-in sample ``M + n`` (the lead-in's
  first point before the lead-in; without a lead-in, the periodic extension).
  A stamp off the ``t0 + n dt`` grid gets no reference and is counted.

The lead-in is decided as the offline run decides it
(:meth:`pm_description.scenario.Scenario.lead_in`, i.e.
:func:`pm_description.trajectory.plan_lead_in` with the ``alignment.*``
parameters and the same constraint check), from the first *measured* state:
on the orbit (within the tolerances of ``(x1r(0), x2r(0))``) there is none and
``t0 = t_first``; otherwise ``t0 = t_first + M dt`` for an M-sample lead-in.

Parameters: the scenario's shared section (``declare_scenario(node,
REFERENCE_NODE)``; ``ros2 param describe``).  A reference that is not closed
(Property 1) or leaves the constraints is refused at start: the process exits
with code 2 and a message naming the values.

Start it alone::

    python -m pm_reference.reference_node --ros-args \
        --params-file src/pm_description/config/paper_case1.yaml
"""

from __future__ import annotations

import math
import sys
from typing import Any, Callable

from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from builtin_interfaces.msg import Duration
from trajectory_msgs.msg import JointTrajectoryPoint

from pm_description.interface import (JOINT_NAME, REFERENCE,
                                      REFERENCE_TRAJECTORY, STATE, sample_period_ns)
from pm_ros_common.cdr import read_stamp, tee
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, declare_scenario, freeze_parameters
from pm_ros_common.qos import msg_type, qos_profile, with_liveliness
from pm_ros_common.serialization import cdr_template, deserialize_or_none
from pm_ros_common.stamps import stamp_ns
from pm_description.scenario import REFERENCE_NODE, ScenarioError
from pm_description.trajectory import PeriodicReference, TrajectoryError

from pm_ros_common.reference_codec import reference_dt_ns, trajectory_to_bytes

__all__ = ["PmReferenceNode", "main"]

#: the range of ``time_from_start`` (builtin_interfaces/Duration: int32 seconds) [ns]
_DURATION_MIN_NS = -(2**31) * 1_000_000_000
_DURATION_MAX_NS = (2**31 - 1) * 1_000_000_000 + 999_999_999


class PmReferenceNode(Node):
    """The reference node ``pm_reference`` (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(REFERENCE_NODE)
        try:
            scenario = declare_scenario(self, REFERENCE_NODE)
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ScenarioError(f"{REFERENCE_NODE}: {exc}") from None
        try:
            reference = scenario.reference()
            dt_ns = sample_period_ns(scenario.sample_rate)
        except (TrajectoryError, ValueError) as exc:
            raise ScenarioError(f"{REFERENCE_NODE}: {exc}") from None
        if reference_dt_ns(reference) != dt_ns:
            raise ScenarioError(f"{REFERENCE_NODE}: the reference's sample period "
                                f"{reference_dt_ns(reference)} ns differs from dt = {dt_ns} ns")
        self._scenario = scenario
        self._reference = reference
        self._dt_ns = dt_ns
        self._n = reference.samples
        self._ref = (reference.x1.tolist(), reference.x2.tolist(), reference.x2_dot.tolist())
        self._lead: tuple[list[float], list[float], list[float]] | None = None
        self._m = 0
        self._t0_ns: int | None = None
        self._off_grid = 0
        self._skipped = 0

        traj_type = msg_type(REFERENCE_TRAJECTORY)
        # The per-sample reference goes out as a CDR template patched in place
        # (pm_ros_common.cdr): a one-point JointTrajectory, marker values to find.
        msg = traj_type()
        msg.joint_names = [JOINT_NAME]
        markers, duration = (1.0e300, 1.1e300, 1.2e300), (123456789, 987654321)
        msg.points = [JointTrajectoryPoint(positions=[markers[0]], velocities=[markers[1]],
                                           accelerations=[markers[2]],
                                           time_from_start=Duration(sec=duration[0],
                                                                    nanosec=duration[1]))]
        self._template = cdr_template(msg, markers, duration)

        lease = float(declare_extra(
            self, "liveliness.lease", REFERENCE_TRAJECTORY.qos.liveliness_lease,
            "liveliness lease offered on reference_trajectory: the controller notices this "
            "node's death within it; at most the controller's watchdog.timeout [s]"))
        if not lease > 0.0:
            raise ScenarioError(f"liveliness.lease = {lease!r} s must be > 0")
        self._trajectory_pub = self.create_publisher(
            traj_type, REFERENCE_TRAJECTORY.name,
            with_liveliness(qos_profile(REFERENCE_TRAJECTORY), lease))
        self._publish_trajectory = self._trajectory_pub.publish   # composed: .compose tees it
        self._reference_pub = self.create_publisher(msg_type(REFERENCE), REFERENCE.name,
                                                    qos_profile(REFERENCE))
        self._publish_reference = self._reference_pub.publish
        self._min_subscribers = int(declare_extra(
            self, "start.min_reference_subscribers", 0,
            "matched reference subscribers (the recorder) before planning from the newest "
            "state and publishing reference_trajectory"))
        self._min_trajectory_subscribers = int(declare_extra(
            self, "start.min_trajectory_subscribers", 0,
            "matched reference_trajectory subscribers (controller, plant, recorder) before "
            "planning: the latched trajectory reaches every one of them before the trial ends"))
        freeze_parameters(self)    # read once, here: `ros2 param set` is refused, not lost
        self._pending: Any = None
        self._gate_timer = self.create_timer(0.01, self._release_pending,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._state_type = msg_type(STATE)
        self._state_sub = self.create_subscription(self._state_type, STATE.name, self._on_state,
                                                   qos_profile(STATE), raw=True)
        self.get_logger().info(
            f"reference {reference.description}: N = {self._n} samples, T = "
            f"{reference.period:g} s, dt = {dt_ns} ns; waiting for the first {STATE.name}")

    # --- the first state: plan the lead-in ---------------------------------------------

    @staticmethod
    def _first_state(msg: Any, t_first: int) -> tuple[float, float] | str:
        """Return the rig joint's (x1, x2) of a state to plan from, or why it cannot be."""
        names = list(msg.name)
        if JOINT_NAME not in names:
            return f"{STATE.name} at {t_first} ns has joints {names!r}, not {JOINT_NAME!r}"
        i = names.index(JOINT_NAME)
        if len(msg.position) <= i or len(msg.velocity) <= i:
            return (f"{STATE.name} at {t_first} ns has {len(msg.position)} positions and "
                    f"{len(msg.velocity)} velocities for joints {names!r}")
        x1, x2 = float(msg.position[i]), float(msg.velocity[i])
        if not (math.isfinite(x1) and math.isfinite(x2)):
            return f"{STATE.name} at {t_first} ns is not finite: ({x1!r} m, {x2!r} m/s)"
        return x1, x2

    def _plan(self, x1: float, x2: float, t_first: int) -> None:
        """Plan the lead-in from the first state and publish ``reference_trajectory``."""
        # Scenario.lead_in is the offline run's decision (plan_lead_in with the
        # alignment.* parameters + the constraint check), here from the measured state.
        measured = self._scenario.with_values(initial_state__mode="explicit",
                                              initial_state__position=x1,
                                              initial_state__velocity=x2)
        lead: PeriodicReference | None = measured.lead_in(self._reference)
        self._m = 0 if lead is None else lead.samples
        if lead is not None:
            self._lead = (lead.x1.tolist(), lead.x2.tolist(), lead.x2_dot.tolist())
        t0 = t_first + self._m * self._dt_ns
        self._t0_ns = t0
        self._publish_trajectory(trajectory_to_bytes(lead, self._reference, t0))
        where = ("on the orbit: no lead-in" if lead is None else
                 f"off the orbit: lead-in of {self._m} samples ({lead.description})")
        self.get_logger().info(
            f"first state at {t_first} ns: ({x1:.9g} m, {x2:.9g} m/s), {where}; "
            f"t0 = {t0} ns; published {REFERENCE_TRAJECTORY.name}")

    # --- every state -------------------------------------------------------------------

    def _release_pending(self) -> None:
        """Start gate: plan from the newest held state once ``reference`` is matched."""
        if self._pending is None or self._t0_ns is not None:
            return
        if not self.ready_to_plan():
            return
        self._gate_timer.cancel()
        pending, self._pending = self._pending, None
        self._on_state(pending)

    def _on_state(self, data: bytes) -> None:
        """Publish the reference point for this state's stamp.

        The state arrives as CDR bytes: only its stamp is needed per sample
        (pm_ros_common.cdr).
        """
        t = read_stamp(data)
        if t is None or self._t0_ns is None:
            msg = deserialize_or_none(data, self._state_type)
            if msg is None:
                self._skip(f"{len(data)} bytes on {STATE.name} that do not decode as "
                           f"{STATE.type_name}")
                return
            t = stamp_ns(msg.header.stamp)
        if self._t0_ns is None:
            if not self.ready_to_plan():
                self._pending = data  # the gate timer plans from it once matched
                return
            first = self._first_state(msg, t)
            if isinstance(first, str):
                self._skip(f"{first}: waiting for a state to plan the lead-in from")
                return
            self._gate_timer.cancel()
            self._plan(*first, t)
        since = t - self._t0_ns
        if not _DURATION_MIN_NS <= since <= _DURATION_MAX_NS:   # a stamp from elsewhere
            self._skip(f"{STATE.name} stamp {t} ns: {since} ns from t0 is no Duration")
            return
        n, rem = divmod(since, self._dt_ns)
        if rem:
            self._off_grid += 1
            if self._off_grid == 1:
                self.get_logger().warn(
                    f"{STATE.name} stamp {t} ns is not on the grid t0 + n dt (t0 = "
                    f"{self._t0_ns} ns, dt = {self._dt_ns} ns): no reference for it (counted "
                    "silently from now on)")
            return
        if n >= 0:
            i = n % self._n
            x1, x2, acc = self._ref
        elif self._lead is not None:
            i = self._m + n
            if i < 0:
                i = 0
            x1, x2, acc = self._lead
        else:
            i = n % self._n
            x1, x2, acc = self._ref
        self._publish_reference(self._template.pack_with_duration(t, (x1[i], x2[i], acc[i]),
                                                                  since))

    def ready_to_plan(self) -> bool:
        """Return True when the subscribers to plan for (``start.*``) are matched."""
        return (self._reference_pub.get_subscription_count() >= self._min_subscribers
                and self._trajectory_pub.get_subscription_count()
                >= self._min_trajectory_subscribers)

    def compose(self, trajectory_sink: Callable[[bytes], None]) -> Callable[[bytes], None]:
        """Composed host: reference_trajectory's bytes also to ``trajectory_sink``.

        Returns the state handler to call with each state's bytes; the ``joint_states``
        subscription and the gate's poll go (the host opens the plant's gate only
        when :meth:`ready_to_plan`; a state before it is answered by a later one).
        """
        self._publish_trajectory = tee(self._trajectory_pub.publish, trajectory_sink)
        self.destroy_subscription(self._state_sub)
        self._gate_timer.cancel()
        return self._on_state

    def _skip(self, why: str) -> None:
        """Drop a state that cannot be used; say so for the first, count the rest."""
        self._skipped += 1
        if self._skipped == 1:
            self.get_logger().warn(f"ignored {why} (further ones counted silently)")

    def close(self) -> None:
        """Report off-grid and unusable states, if any (run_node calls it before destroy_node)."""
        try:
            if self._off_grid:
                self.get_logger().warn(f"{self._off_grid} {STATE.name} samples were off the "
                                       "t0 + n dt grid and got no reference")
            if self._skipped:
                self.get_logger().warn(f"{self._skipped} {STATE.name} messages were ignored "
                                       "(undecodable, or no usable first state)")
        except Exception:  # noqa: BLE001 - logging after shutdown is best effort
            pass


def main(args: list[str] | None = None) -> None:
    """Run the node: ``python -m pm_reference.reference_node --ros-args ...``."""
    sys.exit(run_node(PmReferenceNode, args))


if __name__ == "__main__":
    main()
