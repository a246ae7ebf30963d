"""The rclpy side of what both plant nodes share (pm_sim and pm_rig_driver).

The topics every plant has (:class:`PlantTopics`: publishers, subscriptions
and the per-sample CDR templates), the start gate's parameters, decoding
``reference_trajectory`` and ``pressure_command``, the wall timers: the
decisions are :mod:`.plant_loop`'s (pure).  Both
nodes speak the plant side of :mod:`pm_description.interface` ("What a plant
must do"), so bring-up starts either with the same ``start.*`` and
``trial.iterations`` settings.
"""

from __future__ import annotations

import time
from array import array
from typing import Any, Callable

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from pm_description.interface import (JOINT_NAME, PRESSURE, PRESSURE_COMMAND, PRESSURE_FRAME,
                                      REFERENCE_TRAJECTORY, SIM_STATUS, STATE, TRUE_STATE,
                                      QosSpec, TopicSpec)
from pm_description.scenario import ScenarioError
from pm_ros_common.cdr import CdrTemplate, read_fluid_pressure
from pm_ros_common.parameters import declare_extra
from pm_ros_common.qos import msg_type, qos_profile
from pm_ros_common.serialization import cdr_template, decode_reference, deserialize_or_none
from pm_ros_common.stamps import stamp_ns

from .plant_loop import CLOCK_MODES, PlantLoop, PlantStart, TrialEndError, judge_reference

__all__ = ["PlantTopics", "true_state_topic", "declare_plant_start", "declare_sim_settings",
           "take_reference", "read_command", "wall_timers"]

_MARKER = 1.0e300          # a value no template field holds: finds the offsets to patch
_START_POLL_S = 0.02       # wall period of the start-gate poll
_STATUS_PERIOD_S = 1.0     # sim_status period (wall)
#: how long a pressure_command writer whose node the graph does not name yet is given to be
#: named before it counts as a second commander [s] (PlantTopics._commanders)
UNNAMED_GRACE_S = 3.0
_NOT_YET_NAMED = -1        # _commanders: a publisher in its grace


def _joint_state_template() -> CdrTemplate:
    """Return a one-joint JointState template of the contract's layout: ``pack(t, (x1, x2))``."""
    state = msg_type(STATE)(name=[JOINT_NAME], position=array("d", [_MARKER]),
                            velocity=array("d", [_MARKER * 1.1]))
    return cdr_template(state, (_MARKER, _MARKER * 1.1))


def true_state_topic(node: Node, topics: PlantTopics, noise_enabled: bool
                     ) -> tuple[CdrTemplate | None, Callable[[bytes], None] | None]:
    """Create the simulator's ``TRUE_STATE`` publisher and its CDR template, when it informs.

    Only while the sensor noise is on (``noise_enabled``): otherwise ``joint_states``
    is the true state, and a second 1 kHz topic would cost a publish per sample for
    nothing.  Returns ``(template, publish)``, or ``(None, None)``.  The start gate
    then waits for ``start.min_pressure_subscribers`` (the recorder) on it too, so
    that sample 0's true state is not lost (:meth:`PlantTopics.gate_open`).
    """
    if not noise_enabled:
        return None, None
    topics.true_state_pub = node.create_publisher(msg_type(TRUE_STATE), TRUE_STATE.name,
                                                  qos_profile(TRUE_STATE))
    return _joint_state_template(), topics.true_state_pub.publish


class PlantTopics:
    """The plant's side of the contract on one node, and its per-sample CDR templates.

    ``state_cdr.pack(t, (x1, x2))`` and ``pressure_cdr.pack1(t, pa)`` are the
    contract's ``joint_states`` and ``pressure`` bytes, byte for byte, patched in
    place (:mod:`pm_ros_common.cdr`: rclpy's conversion was most of a publish).
    ``pressure_command`` is taken raw (:meth:`command`: its stamp and pressure) and
    screened for one commander (:meth:`.plant_loop.PlantLoop.screen_command`): a
    refused command becomes ``safe_pa`` (set by the node), and ``on_alarm`` (the
    node's status publisher) is called when a second publisher appears or leaves.
    """

    safe_pa = 0.0
    on_alarm: Callable[[], None] | None = None
    true_state_pub: Any = None       # pm_sim with noise: :func:`true_state_topic`

    def __init__(self, node: Node, on_command: Callable[[bytes], None],
                 on_reference: Callable[[bytes], None],
                 command_qos: QosSpec | TopicSpec) -> None:
        js_type = msg_type(STATE)
        self.state_cdr = _joint_state_template()
        pressure = msg_type(PRESSURE)(fluid_pressure=_MARKER, variance=0.0)
        pressure.header.frame_id = PRESSURE_FRAME
        self.pressure_cdr = cdr_template(pressure, (_MARKER,))
        self.command_type = msg_type(PRESSURE_COMMAND)
        self._node = node
        self.state_pub = node.create_publisher(js_type, STATE.name, qos_profile(STATE))
        self.pressure_pub = node.create_publisher(msg_type(PRESSURE), PRESSURE.name,
                                                  qos_profile(PRESSURE))
        self.status_pub = node.create_publisher(DiagnosticArray, SIM_STATUS.name,
                                                qos_profile(SIM_STATUS))
        self.command_sub = node.create_subscription(
            self.command_type, PRESSURE_COMMAND.name, on_command, qos_profile(command_qos),
            raw=True, event_callbacks=SubscriptionEventCallbacks(matched=self._on_matched))
        self._commanders_of: tuple[int, int] | None = None   # (matched, distinct nodes)
        self._unnamed_since: float | None = None   # when a publisher was first seen unnamed
        self._unnamed_logged: float | None = None
        self.reference_type = msg_type(REFERENCE_TRAJECTORY)
        node.create_subscription(self.reference_type, REFERENCE_TRAJECTORY.name,   # any bytes
                                 on_reference, qos_profile(REFERENCE_TRAJECTORY), raw=True)

    def command(self, data: bytes, loop: PlantLoop) -> tuple[int, float] | None:
        """Return ``(stamp_ns, pressure_pa)`` of a raw ``pressure_command``, or None.

        None for bytes that do not decode: dropped, never applied, counted by
        ``loop`` (sim_status ``malformed_commands``); the first is logged.  A decoded
        command is screened for one commander and a finite value (:meth:`_screened`).
        """
        command = read_fluid_pressure(data)   # the usual command: no Python frame more
        if command is None:
            command = read_command(data, self.command_type)
            if command is None:
                if loop.on_malformed_command():
                    self._node.get_logger().warn(
                        f"dropped {len(data)} bytes on {PRESSURE_COMMAND.name} that do not "
                        f"decode as {PRESSURE_COMMAND.type_name} (counted in {SIM_STATUS.name} "
                        "malformed_commands)")
                return None
        publishers = self.command_sub.get_publisher_count()   # one C call: no allocation
        if publishers > 1:
            publishers = self._commanders(publishers)
            if publishers == _NOT_YET_NAMED:
                return self._held_until_named(command, loop)
        if loop.needs_screening(command[1], publishers):
            return self._screened(command, publishers, loop)
        return command

    def _screened(self, command: tuple[int, float], publishers: int, loop: PlantLoop
                  ) -> tuple[int, float] | None:
        """Return the command, its stamp with the safe pressure when it is refused, or None.

        None (nothing applied) for a command refused in lockstep while a second
        publisher is there: the simulated plant waits (its time stands still) rather
        than step on an answer of unknown origin, so the controller never falls behind
        it; once one publisher is left, the stall resend brings the loop back.
        """
        log = self._node.get_logger()
        if publishers <= 1 and loop.commander_error:
            log.info(f"one publisher on {PRESSURE_COMMAND.name} again ({self._publishers()}): "
                     "its commands are obeyed")
            loop.commander_error = ""
            self._alarm()
        refused = loop.screen_command(command[1], publishers)
        if not refused:
            return command
        if refused == "foreign" and not loop.commander_error:
            loop.commander_error = (
                f"{publishers} nodes publish on {PRESSURE_COMMAND.name} ({self._publishers()}): a "
                "second commander; every command refused, the valve held at the safe pressure "
                f"{self.safe_pa:g} Pa until one is left")
            log.error(loop.commander_error)
            self._alarm()
        elif refused == "non_finite" and loop.non_finite_commands == 1:
            log.error(f"refused a non-finite {PRESSURE_COMMAND.name} ({command[1]!r} Pa at "
                      f"{command[0]} ns): the safe pressure {self.safe_pa:g} Pa instead (counted "
                      f"in {SIM_STATUS.name} non_finite_commands)")
        if refused == "foreign" and loop.mode == "lockstep":
            return None
        return command[0], self.safe_pa

    def _held_until_named(self, command: tuple[int, float], loop: PlantLoop
                          ) -> tuple[int, float] | None:
        """Refuse a command quietly while a publisher's node is not yet named in the graph.

        Counted in ``foreign_commands`` (it came with more than one publisher matched),
        but no ERROR: most likely a controller started again, whose node the graph
        names a moment after its writer matched.  Lockstep waits (the stall resend
        brings the loop back), realtime holds the safe pressure.
        """
        loop.foreign_commands += 1
        if self._unnamed_logged is not self._unnamed_since:
            self._unnamed_logged = self._unnamed_since
            self._node.get_logger().warn(
                f"a publisher on {PRESSURE_COMMAND.name} is not named in the graph yet "
                f"({self._publishers()}): commands refused until it is, at most "
                f"{UNNAMED_GRACE_S:g} s, then it counts as a commander of its own")
        if loop.mode == "lockstep":
            return None
        return command[0], self.safe_pa

    def _on_matched(self, _info: Any) -> None:
        self._commanders_of = None       # a publisher came or went: look at the graph again

    def _commanders(self, matched: int) -> int:
        """Return how many nodes the ``matched`` publishers on pressure_command belong to.

        rclpy 7.1 gives no publisher id per message, so a plant cannot tell whose
        command it holds; it tells nodes apart.  Two writers of one node name are
        one commander: a controller killed and started again leaves its old writer
        matched until its participant's lease runs out (Fast DDS: 20 s).  Looked up
        in the graph only when the matched publishers change (the count, or a matched
        event), and again while the graph does not know a node's name yet.
        """
        cached = self._commanders_of
        if cached is not None and cached[0] == matched:
            return cached[1]
        infos = self._node.get_publishers_info_by_topic(PRESSURE_COMMAND.name)
        nodes = {(i.node_namespace, i.node_name) for i in infos}
        if not any(name.startswith("_NODE_NAME_UNKNOWN") for _ns, name in nodes):
            self._unnamed_since = None
            self._commanders_of = (matched, len(nodes))
            return len(nodes)
        # A writer whose node the graph cannot name yet (its ros_discovery_info comes after
        # the writer's match): not judged for UNNAMED_GRACE_S, then a commander of its own
        # (a DDS writer that never names a node).  Looked up again at every command meanwhile.
        self._commanders_of = None
        now = time.monotonic()
        if self._unnamed_since is None:
            self._unnamed_since = now
        if now - self._unnamed_since < UNNAMED_GRACE_S:
            return _NOT_YET_NAMED
        return len(nodes)

    def _publishers(self) -> str:
        """Name the publishers on pressure_command (node and endpoint id), for a log line."""
        infos = self._node.get_publishers_info_by_topic(PRESSURE_COMMAND.name)
        return ", ".join(f"{i.node_namespace.rstrip('/')}/{i.node_name} "
                         f"(gid {bytes(i.endpoint_gid[:8]).hex()})" for i in infos) or "none"

    def _alarm(self) -> None:
        if self.on_alarm is not None:
            self.on_alarm()

    def gate_open(self, start: PlantStart) -> bool:
        """Return True when the start gate's readers and writers are matched.

        The recorder counted on ``pressure`` must be on the true state too, if published.
        """
        recorders = self.pressure_pub.get_subscription_count()
        if self.true_state_pub is not None:
            recorders = min(recorders, self.true_state_pub.get_subscription_count())
        return start.gate_open(self.state_pub.get_subscription_count(), recorders,
                               self.command_sub.get_publisher_count())


def wall_timers(node: Node, try_start: Callable[[], None],
                publish_status: Callable[[], None]) -> tuple[Any, Clock]:
    """Create the start-gate poll (20 ms) and the 1 Hz status timer on the steady clock.

    Returns the start timer (to cancel once the gate opened) and the clock.
    """
    wall = Clock(clock_type=ClockType.STEADY_TIME)
    node.create_timer(_STATUS_PERIOD_S, publish_status, clock=wall)
    return node.create_timer(_START_POLL_S, try_start, clock=wall), wall


def declare_sim_settings(node: Node, scenario: Any) -> tuple[str, float, float, float, float]:
    """Declare pm_sim's own parameters (descriptors), and return their values.

    ``clock_mode``, ``lockstep.stall_warning``, ``realtime.spin_window``,
    ``safe_pressure``, ``realtime.command_timeout``, in that order; the safe
    pressure is checked against the valve range here, the rest by
    :func:`.plant_loop.check_sim_settings`.
    """
    mode = declare_extra(node, "clock_mode", "lockstep",
                         "lockstep: step on each command, publish /clock; realtime: 1 kHz "
                         "wall-clock loop with zero-order hold (one of: "
                         + ", ".join(CLOCK_MODES) + ")")
    stall_warning = declare_extra(
        node, "lockstep.stall_warning", 5.0,
        "wall seconds without the awaited command before a warning (once per stall) [s]")
    spin_us = declare_extra(
        node, "realtime.spin_window", 0.0,
        "realtime: busy-wait (sleep(0)) this long before each tick instead of sleeping up to "
        "it; 0 = sleep (default; a spin starves the command callback of the GIL) [us]")
    valve = scenario.valve()
    safe = float(declare_extra(
        node, "safe_pressure", float(scenario.nominal_pressure),
        "absolute pressure the simulated valve holds after a command timeout (realtime) and "
        "instead of a refused command (a second commander, a non-finite value) [Pa]"))
    timeout = float(declare_extra(
        node, "realtime.command_timeout", 0.05,
        "realtime: no new answer for this long -> the valve goes to safe_pressure, as the rig's "
        "board does (0 = hold the last answer) [s]"))
    if not valve.min_pressure <= safe <= valve.max_pressure:
        raise ScenarioError(f"{node.get_name()}: safe_pressure = {safe!r} Pa must be within the "
                            f"valve range [{valve.min_pressure:g}, {valve.max_pressure:g}] Pa")
    return mode, stall_warning, spin_us, safe, timeout


def declare_plant_start(node: Node, node_name: str) -> PlantStart:
    """Declare ``start.*`` and ``trial.iterations`` (descriptors); refuse negative values."""
    try:
        values = (
            declare_extra(node, "start.min_subscribers", 1,
                          "subscribers on joint_states to wait for before publishing sample 0"),
            declare_extra(node, "start.min_pressure_subscribers", 0,
                          "subscribers on pressure (the recorder) to wait for before sample 0 "
                          "(and on pm_sim/true_joint_states, when published)"),
            declare_extra(node, "start.min_command_publishers", 0,
                          "publishers on pressure_command (the controller) matched before "
                          "sample 0, so that the first answer cannot be lost and the plant is "
                          "not left waiting"),
            declare_extra(node, "trial.iterations", 0,
                          "learning iterations to run (0 = forever): no state is published at "
                          "or after t_end = t0 + iterations * T of reference_trajectory"))
    except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
        raise ScenarioError(f"{node_name}: {exc}") from None
    return PlantStart.checked(node_name, values)


def take_reference(node: Node, data: bytes, topics: PlantTopics, loop: PlantLoop, dt_ns: int,
                   iterations: int, limits: tuple[float, float]) -> None:
    """Give ``loop`` the trial end of raw ``reference_trajectory`` bytes, if they are valid.

    Judged by :func:`.plant_loop.judge_reference` (``limits``: the constraints
    ``k_s1``, ``k_s2``); a refused one is logged with the reason, counted
    (``references_refused``) and changes nothing.
    """
    try:
        end = judge_reference(decode_reference(data, topics.reference_type), loop, dt_ns,
                              iterations, limits[0], limits[1],
                              node.get_clock().now().nanoseconds)
    except TrialEndError as exc:
        loop.references_refused += 1
        node.get_logger().error(f"refused {REFERENCE_TRAJECTORY.name}: {exc}")
        return
    if end.t_end_ns is not None and loop.reference is None:
        node.get_logger().info(end.describe(iterations))
    loop.set_trial_end(end)


def read_command(data: bytes, command_type: Any) -> tuple[int, float] | None:
    """Return ``(stamp_ns, pressure_pa)`` of a ``pressure_command`` as it came over the wire.

    None when the bytes are no ``command_type`` message.
    """
    fast = read_fluid_pressure(data)
    if fast is not None:
        return fast
    msg = deserialize_or_none(data, command_type)
    return None if msg is None else (stamp_ns(msg.header.stamp), msg.fluid_pressure)
