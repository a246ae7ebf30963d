"""What every plant node shares (pm_sim and pm_rig_driver): the start gate and
trial-end parameters, and the trial end read from ``reference_trajectory``.

Both nodes speak the plant side of :mod:`pm_description.interface`
("What a plant must do"), so bring-up starts either with the same ``start.*``
and ``trial.iterations`` settings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from pm_description.interface import REFERENCE_TRAJECTORY
from pm_ros_common.parameters import declare_extra
from pm_description.scenario import ScenarioError
from pm_description.trajectory import TrajectoryError
from pm_ros_common.reference_codec import message_to_trajectory

__all__ = ["PlantStart", "declare_plant_start", "trial_end"]


@dataclass(frozen=True)
class PlantStart:
    """The start gate (matched readers/writers before sample 0) and the trial length."""

    min_subscribers: int           # on joint_states
    min_pressure_subscribers: int  # on pressure (the recorder)
    min_command_publishers: int    # on pressure_command (the controller)
    iterations: int                # 0 = forever

    def gate_open(self, state_pub: Any, pressure_pub: Any, command_sub: Any) -> bool:
        return (state_pub.get_subscription_count() >= self.min_subscribers
                and pressure_pub.get_subscription_count() >= self.min_pressure_subscribers
                and command_sub.get_publisher_count() >= self.min_command_publishers)


def declare_plant_start(node: Node, node_name: str) -> PlantStart:
    """Declare ``start.*`` and ``trial.iterations`` (descriptors); refuse negative values."""
    try:
        values = (
            declare_extra(node, "start.min_subscribers", 1,
                          "subscribers on joint_states to wait for before publishing sample 0"),
            declare_extra(node, "start.min_pressure_subscribers", 0,
                          "subscribers on pressure (the recorder) to wait for before sample 0"),
            declare_extra(node, "start.min_command_publishers", 0,
                          "publishers on pressure_command (the controller) matched before "
                          "sample 0, so that the first answer cannot be lost and the plant is "
                          "not left waiting"),
            declare_extra(node, "trial.iterations", 0,
                          "learning iterations to run (0 = forever): no state is published at "
                          "or after t_end = t0 + iterations * T of reference_trajectory"))
    except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
        raise ScenarioError(f"{node_name}: {exc}") from None
    names = ("start.min_subscribers", "start.min_pressure_subscribers",
             "start.min_command_publishers", "trial.iterations")
    for name, value in zip(names, values):
        if value < 0:
            raise ScenarioError(f"{node_name}: {name} = {value} must be >= 0"
                                + (" (0 = run forever)" if name == "trial.iterations" else ""))
    return PlantStart(*(int(v) for v in values))


def trial_end(node: Node, msg: Any, dt_ns: int, iterations: int
              ) -> tuple[int, int, int | None] | None:
    """``(t0_ns, samples per period, t_end_ns or None)`` from ``reference_trajectory``.

    None (logged) when the message cannot be used: undecodable, or another sample
    period than this plant's.  ``t_end = t0 + iterations N dt`` (None: no end).
    """
    try:
        _lead, reference, t0_ns, msg_dt_ns = message_to_trajectory(msg)
    except TrajectoryError as exc:
        node.get_logger().error(f"ignoring {REFERENCE_TRAJECTORY.name}: {exc}")
        return None
    if msg_dt_ns != dt_ns:
        node.get_logger().error(
            f"ignoring {REFERENCE_TRAJECTORY.name}: its sample period {msg_dt_ns} ns differs "
            f"from this plant's {dt_ns} ns")
        return None
    t_end = None
    if iterations > 0:
        t_end = t0_ns + iterations * reference.samples * dt_ns
        node.get_logger().info(
            f"{REFERENCE_TRAJECTORY.name}: t0 = {t0_ns} ns, N = {reference.samples}; the "
            f"trial ends at t_end = {t_end} ns ({iterations} iterations)")
    return t0_ns, reference.samples, t_end
