r"""``pm_ilc_controller`` node: the BLF-ILC law (4)-(6) on the plant's state stream.

A thin ROS adapter around :class:`pm_ilc_controller.supervisor.ControllerSupervisor`,
which owns the law (:class:`~pm_ilc_controller.law.BlfIlcLaw`, the offline run's
object, or a baseline of :mod:`pm_ilc_controller.baselines`), the modes, the faults
and the iteration boundaries.  Topics (:mod:`pm_description.interface`): sub
``joint_states``, the latched ``reference_trajectory`` (its liveliness) and
``sim_status``; pub per sample ``pressure_command`` (absolute Pa, the state's stamp)
and ``controller_state`` (labelled law internals), per iteration
``iteration_summary``, ``controller_status`` at each change of mode and at 1 Hz.
Serves ``~/reset_fault`` (``<ns>/pm_ilc_controller/reset_fault``); law parameters set
at run time pass the supervisor's checks (applied at the next iteration boundary);
each finished iteration's learning buffers are saved from a worker thread
(``buffers.directory``, ``buffers.resume``).

Start gate: until the reference is known and ``pressure_command`` /
``controller_state`` have ``start.min_command_subscribers`` /
``start.min_state_subscribers`` matched subscribers, the newest state sample is
held and answered as the gate opens (lockstep: the simulator waits; realtime: older
samples go unanswered, counted).  Composed (:mod:`pm_bringup.loop_host`): states in and
commands out in-process (:meth:`IlcControllerNode.compose`).

Start alone: ``python -m pm_ilc_controller.controller_node --ros-args --params-file
src/pm_description/config/paper_case1.yaml``.
"""

from __future__ import annotations

import array
import sys
import threading
import time
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter

from pm_description import interface as api
from pm_description.scenario import CONTROLLER_NODE
from pm_ros_common.cdr import joint_names_bytes, read_joint_state, read_stamp, tee
from pm_ros_common.diagnostics import diagnostic_array
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, declare_scenario
from pm_ros_common.qos import msg_type, qos_profile, srv_type, with_liveliness
from pm_ros_common.realtime import serialized
from pm_ros_common.serialization import cdr_template, decode_reference, deserialize_or_none
from pm_ros_common.stamps import stamp_ns

from .baselines import describe_law
from .buffers import LearningBuffers
from .persistence import LATEST_BUFFERS, BackgroundSaver, resume_buffers
from .safety import SafetyConfig, incompatible_reference_text, safety_parameters
from .supervisor import MODE_LEVEL, ControllerSupervisor, IterationSummary, SafeCommand

__all__ = ["IlcControllerNode", "main"]

_STATUS_PERIOD_S = 1.0
_MARKER = 1.0e300      # a value no field of a template holds, to find the offsets to patch


class IlcControllerNode(Node):
    """Feed the supervisor every state sample and publish its answers (module docstring)."""

    def __init__(self) -> None:
        super().__init__(CONTROLLER_NODE)
        # Every callback but the 1 kHz one holds this: a composed realtime host calls
        # take_state from the plant's loop thread under it (pm_bringup.loop_host).
        self.serial = threading.RLock()
        locked = serialized(self.serial)
        scenario = declare_scenario(self, CONTROLLER_NODE)
        trial_iterations = int(declare_extra(
            self, "trial.iterations", 0, "learning iterations of the trial (0 = no end)"))
        buffer_dir = str(declare_extra(
            self, "buffers.directory", "",
            "folder where each finished iteration's learning buffers are saved ('' = none)"))
        resume = bool(declare_extra(
            self, "buffers.resume", False,
            f"start from buffers.directory/{LATEST_BUFFERS} if it exists"))
        self._min_command_subscribers = int(declare_extra(
            self, "start.min_command_subscribers", 1,
            "matched pressure_command subscribers (plant, recorder) before the first command"))
        self._min_state_subscribers = int(declare_extra(
            self, "start.min_state_subscribers", 0,
            "matched controller_state subscribers (recorder) before the first sample"))
        safety = SafetyConfig.from_values(scenario, {
            name: declare_extra(self, name, default, description)
            for name, default, description in safety_parameters(scenario)})
        folder = Path(buffer_dir) if buffer_dir else None
        initial, sha256 = (resume_buffers(folder, scenario.to_yaml(), self.get_logger())
                           if resume else (None, ""))
        self._saver = (BackgroundSaver(folder, locked(self._on_save_failed)) if folder is not None
                       else None)

        self._command_pub = self.create_publisher(
            msg_type(api.PRESSURE_COMMAND), api.PRESSURE_COMMAND.name,
            qos_profile(api.PRESSURE_COMMAND))
        self._state_pub = self.create_publisher(
            msg_type(api.CONTROLLER_STATE), api.CONTROLLER_STATE.name,
            qos_profile(api.CONTROLLER_STATE))
        self._summary_pub = self.create_publisher(
            DiagnosticArray, api.ITERATION_SUMMARY.name, qos_profile(api.ITERATION_SUMMARY))
        self._status_pub = self.create_publisher(
            DiagnosticArray, api.CONTROLLER_STATUS.name, qos_profile(api.CONTROLLER_STATUS))
        self.supervisor = ControllerSupervisor(
            scenario, safety, self.get_logger(), self._publish_status, self._publish_summary,
            save_buffers=self._saver, trial_iterations=trial_iterations,
            initial_buffers=initial, resumed_sha256=sha256)

        # The loop's messages go out as CDR templates patched in place (pm_ros_common.cdr:
        # 4 us a publish instead of rclpy's 11-17 us conversion), and joint_states is
        # read from its bytes; the messages are the contract's types, byte for byte.
        command = msg_type(api.PRESSURE_COMMAND)()
        command.header.frame_id = api.PRESSURE_FRAME
        command.fluid_pressure = _MARKER
        self._command_cdr = cdr_template(command, [_MARKER])
        law_msg = msg_type(api.CONTROLLER_STATE)()
        law_msg.name = [field[0] for field in api.CONTROLLER_STATE_FIELDS]
        markers = [_MARKER + i * 1e285 for i in range(len(api.CONTROLLER_STATE_FIELDS))]
        law_msg.position = array.array("d", markers)
        self._law_cdr = cdr_template(law_msg, markers)
        self._publish_command = self._command_pub.publish
        self._publish_law = self._state_pub.publish
        self._joint_names_cdr = joint_names_bytes([api.JOINT_NAME])
        self._state_type = msg_type(api.STATE)

        self._pending: bytes | None = None
        self._last_command = b""
        self._newest_stamp: int | None = None      # of the states held before the gate
        self._reference_type = msg_type(api.REFERENCE_TRAJECTORY)
        self._gate_open = self._reference_in_process = False
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._gate_timer = self.create_timer(0.01, locked(self._release_pending), clock=steady)
        # Ask for a lease as long as the watchdog deadline (pm_reference must offer at
        # most that): its death is noticed within the deadline.
        reference_qos = with_liveliness(qos_profile(api.REFERENCE_TRAJECTORY),
                                        safety.watchdog_timeout_s)
        self.create_subscription(   # raw: any bytes, decoded and judged here
            self._reference_type, api.REFERENCE_TRAJECTORY.name,
            locked(self.take_reference), reference_qos, raw=True,
            event_callbacks=SubscriptionEventCallbacks(
                liveliness=locked(self._on_reference_liveliness),
                incompatible_qos=self._on_reference_incompatible))
        self._state_sub = self.create_subscription(
            self._state_type, api.STATE.name, self.take_state, qos_profile(api.LOOP_CONSUMER_QOS),
            raw=True)
        self.create_subscription(DiagnosticArray, api.SIM_STATUS.name,
                                 locked(self._on_plant_status),
                                 qos_profile(api.SIM_STATUS), raw=True)
        self.create_service(srv_type(api.RESET_FAULT), api.RESET_FAULT.name, locked(self._on_reset))
        self.create_timer(safety.watchdog_timeout_s / 5.0, locked(self._check_watchdog),
                          clock=steady)
        self.create_timer(_STATUS_PERIOD_S, locked(self._publish_status), clock=steady)
        self.add_on_set_parameters_callback(locked(self._on_set_parameters))
        self.get_logger().info(f"controller.law = {scenario.controller().law}: "
                               f"{describe_law(scenario.controller())}; "
                               f"waiting for {api.REFERENCE_TRAJECTORY.name}")
        self._publish_status()

    # -- start-up -----------------------------------------------------------
    def take_reference(self, data: bytes) -> None:
        """Take ``reference_trajectory``'s bytes (DDS or a composed host): the first good holds."""
        if not self.supervisor.has_reference:   # the trial's reference is fixed once known
            self.supervisor.offer_reference(decode_reference(data, self._reference_type),
                                            self._newest_stamp,
                                            self.get_clock().now().nanoseconds)
            self._release_pending()

    def _release_pending(self) -> None:
        """Open the start gate once the reference and the subscribers are there."""
        if self._gate_open or not self.supervisor.has_reference or not self.subscribers_matched():
            return
        self._gate_open = True
        self._gate_timer.cancel()
        self.destroy_timer(self._gate_timer)
        self.supervisor.start()
        if self._pending is not None:
            pending, self._pending = self._pending, None
            self.take_state(pending)

    def subscribers_matched(self) -> bool:
        """Return True when the start gate's subscribers (``start.*``) are matched."""
        return (self._command_pub.get_subscription_count() >= self._min_command_subscribers
                and self._state_pub.get_subscription_count() >= self._min_state_subscribers)

    # -- the 1 kHz path -------------------------------------------------------
    def take_state(self, data: bytes) -> None:
        """Answer a ``joint_states`` sample, given as its CDR bytes (DDS or a composed host)."""
        if not self._gate_open:
            stamp = read_stamp(data)
            if stamp is not None and (self._newest_stamp is None or stamp > self._newest_stamp):
                self._newest_stamp = stamp
            self._pending = data
            self._release_pending()
            return
        supervisor = self.supervisor
        fast = read_joint_state(data, self._joint_names_cdr)
        if fast is not None:   # the usual sample: one rig joint, little-endian
            t_ns, x1, x2 = fast
            pressure = supervisor.on_state(t_ns, x1, x2, time.monotonic_ns())
        else:                  # anything else: rclpy decodes it, the full rules judge it
            msg = deserialize_or_none(data, self._state_type)
            if msg is None:
                supervisor.on_undecodable_state(len(data), time.monotonic_ns())
                return
            t_ns = stamp_ns(msg.header.stamp)
            pressure = supervisor.on_state_message(t_ns, msg.name, msg.position, msg.velocity,
                                                   time.monotonic_ns())
        if pressure is None:   # rejected: not answered (but a lockstep plant asking again)
            if supervisor.answer_again(t_ns):
                self._publish_command(self._last_command)
            return
        self._last_command = command = self._command_cdr.pack1(t_ns, pressure)
        self._publish_command(command)
        if supervisor.law_sample_ready:
            self._publish_law(self._law_cdr.pack(t_ns, supervisor.law_values))
        if supervisor.iteration_complete:
            supervisor.close_iteration()

    def compose(self, command_sink: Any) -> None:
        """Composed host: commands also to ``command_sink``; states come to take_state.

        No ``joint_states`` subscription (the law answers its own plant), no watch on the
        reference's liveliness (in this process); another thread holds :attr:`serial`.
        """
        self._publish_command = tee(self._command_pub.publish, command_sink)
        self.destroy_subscription(self._state_sub)
        self._reference_in_process = True

    def _send(self, command: SafeCommand | None) -> None:
        if command is not None:
            self._publish_command(self._command_cdr.pack1(*command))

    # -- what the supervisor reports ------------------------------------------------
    def _publish_summary(self, summary: IterationSummary) -> None:
        self._summary_pub.publish(diagnostic_array(
            summary.stamp_ns, f"{CONTROLLER_NODE}: iteration", CONTROLLER_NODE,
            summary.level, summary.message, summary.values))

    def _publish_status(self) -> None:
        supervisor = self.supervisor
        self._status_pub.publish(diagnostic_array(
            self.get_clock().now().nanoseconds, f"{CONTROLLER_NODE}: safety", CONTROLLER_NODE,
            MODE_LEVEL[supervisor.mode], f"{supervisor.mode}: {supervisor.reason}",
            supervisor.status_values()))

    # -- events, timers, services -----------------------------------------------------
    def _check_watchdog(self) -> None:
        self._send(self.supervisor.check_watchdog(time.monotonic_ns()))   # none while waiting

    def _on_plant_status(self, data: bytes) -> None:
        msg = deserialize_or_none(data, DiagnosticArray)
        if msg is None:
            self.supervisor.on_undecodable_status(len(data))
            return
        self._send(self.supervisor.on_plant_status(
            ((ord(s.level), s.message or s.name) for s in msg.status), time.monotonic_ns()))

    def _on_reference_liveliness(self, info: Any) -> None:
        if not self._reference_in_process:     # composed: its death is this process's
            self._send(self.supervisor.on_reference_liveliness(info.alive_count > 0,
                                                               time.monotonic_ns()))

    def _on_reference_incompatible(self, info: Any) -> None:
        self.get_logger().error(incompatible_reference_text(info.last_policy_kind,
                                                            self.supervisor.safety))

    def _on_reset(self, request: Any, response: Any) -> Any:
        response.success, response.message = self.supervisor.reset_fault(time.monotonic_ns())
        return response

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        successful, reason = self.supervisor.request_parameters(
            {p.name: p.value for p in params})
        return SetParametersResult(successful=successful, reason=reason)

    def _on_save_failed(self, buffers: LearningBuffers, exc: BaseException) -> None:
        """Say it at once (the saver's thread); the supervisor latches ``buffer_save``."""
        self.get_logger().error(f"saving the learning buffers of iteration {buffers.iteration} "
                                f"to {self._saver.folder if self._saver else '?'} failed: {exc}")
        self.supervisor.on_save_failed(buffers.iteration, exc)

    def close(self) -> None:
        """Finish pending buffer saves (called by run_node before destroy_node)."""
        errors = self._saver.close() if self._saver is not None else []
        if errors:
            self.get_logger().error(f"{len(errors)} learning-buffer saves failed this trial; "
                                    f"the last: {errors[-1]}")


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(IlcControllerNode, args))


if __name__ == "__main__":
    main()
