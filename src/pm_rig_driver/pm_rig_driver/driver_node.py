r"""pm_rig_driver: the real rig's plant node, spoken to a board through a device backend.

It publishes and subscribes exactly what ``pm_sim`` does in realtime mode
(:mod:`pm_description.interface`: ``joint_states``, ``pressure``,
``sim_status``; ``pressure_command``, ``reference_trajectory``), takes the same
``start.*`` and ``trial.iterations`` parameters, and so replaces the simulator
with one bring-up argument (``pm_bringup --plant rig``).  The protocol and the
board's obligations are in ``docs/rig.md`` and :mod:`.serial_protocol`.

The link's logic -- timing (the board is the clock; sample k is stamped
``epoch + k dt`` exactly), the counter-to-stamp mapping, every fault and what
the driver does about it -- is :class:`.link.RigLink` (pure); this node holds
the parameters, the topics and the link thread.  ``late_commands`` counts
samples not answered by the time the next sample came, ``missing_commands``
published samples never answered, as ``pm_sim`` counts them
(:class:`pm_sim_node.plant_loop.RealtimeLoop`).

Start it alone::

    python -m pm_rig_driver.driver_node --ros-args \
        --params-file src/pm_description/config/paper_case1.yaml \\
        --params-file src/pm_rig_driver/config/rig_example.yaml -p serial.port:=/dev/ttyACM0
"""

from __future__ import annotations

import sys
import threading
from typing import Callable

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from diagnostic_msgs.msg import DiagnosticArray
from pm_description.interface import LOOP_CONSUMER_QOS, STATE, sample_period_ns
from pm_description.scenario import ScenarioError
from pm_ros_common.cdr import tee
from pm_ros_common.diagnostics import diagnostic_array
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, declare_scenario, freeze_parameters
from pm_sim_node.plant_side import (PlantTopics, declare_plant_start, take_reference,
                                    wall_timers)

from . import serial_protocol as proto
from .device import DeviceSettings, make_device
from .link import LinkSettings, RigLink

__all__ = ["PmRigDriverNode", "RIG_DRIVER_NODE", "main"]

RIG_DRIVER_NODE = "pm_rig_driver"


class PmRigDriverNode(Node):
    """The rig driver node ``pm_rig_driver`` (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(RIG_DRIVER_NODE)
        name = RIG_DRIVER_NODE
        try:
            scenario = declare_scenario(self, name)
            mode = declare_extra(self, "clock_mode", "realtime",
                                 "realtime only: the board is the clock")
            start = declare_plant_start(self, name)
            backend = declare_extra(self, "device.backend", "serial",
                                    "device backend: 'serial' or 'package.module:Class'")
            port = declare_extra(self, "serial.port", "/dev/ttyACM0",
                                 "serial port of the board (a device or a symlink to one)")
            baud = declare_extra(self, "serial.baud", 921600,
                                 "baud rate (8N1; USB CDC-ACM boards ignore it)")
            hello_timeout = declare_extra(self, "link.hello_timeout", 1.0,
                                          "s to wait for the board's hello after $I [s]")
            silence = declare_extra(self, "link.silence_timeout", 0.1,
                                    "no sample for this long: link silent, safe pressure "
                                    "written, WARN [s]")
            reconnect = declare_extra(self, "link.reconnect_period", 0.25,
                                      "retry period for opening a lost port [s]")
            fault_after = declare_extra(self, "link.fault_after", 1.0,
                                        "silent or disconnected this long: ERROR, which the "
                                        "controller latches (0 = never) [s]")
            max_bad = declare_extra(self, "link.max_bad_frames", 50,
                                    "more corrupted frames than this within one second: "
                                    "ERROR while it lasts")
            safe_pressure = declare_extra(
                self, "safe_pressure", float(scenario.nominal_pressure),
                "absolute pressure written to the board on a fault, a silent link, a "
                "reconnect and the trial end (default P0) [Pa]")
            position_offset = declare_extra(
                self, "sensor.position_offset", 0.0,
                "subtracted from the board's position: x1 = position - offset [m]")
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ScenarioError(f"{name}: {exc}") from None
        freeze_parameters(self)    # read once, here: `ros2 param set` is refused, not lost
        valve = scenario.valve()
        try:
            dt_ns = sample_period_ns(scenario.sample_rate)
        except ValueError as exc:
            raise ScenarioError(f"{name}: {exc}") from None
        settings = LinkSettings.checked(
            name, mode=mode, port=port, baud=baud, hello_timeout=hello_timeout,
            silence=silence, reconnect=reconnect, fault_after=fault_after,
            max_bad_frames=max_bad, safe_pressure=safe_pressure,
            position_offset=position_offset, rate_hz=scenario.sample_rate, dt_ns=dt_ns,
            valve_range=(valve.min_pressure, valve.max_pressure))
        try:
            device = make_device(backend, DeviceSettings(port=port, baud=int(baud),
                                                         hello_timeout=float(hello_timeout)))
        except ValueError as exc:
            raise ScenarioError(f"{name}: {exc}") from None
        self._hardware_id = f"{backend}:{port}"
        self._dt_ns = dt_ns
        self._limits = (scenario.position_limit, scenario.velocity_limit)
        self._start = start
        self._offset_nm = settings.position_offset_nm
        self._status_lock = threading.Lock()
        self._topics = topics = PlantTopics(self, self._on_command,
                                            self._on_reference_trajectory, LOOP_CONSUMER_QOS)
        self._state_cdr, self._pressure_cdr = topics.state_cdr, topics.pressure_cdr
        topics.safe_pa, topics.on_alarm = settings.safe_pa, self._publish_status
        self._publish_state = topics.state_pub.publish
        self._publish_pressure = topics.pressure_pub.publish
        self._link = RigLink(device, settings, start, self.get_logger(), self._publish_sample,
                             self._publish_status,
                             ros_now_ns=lambda: self.get_clock().now().nanoseconds)
        self._start_timer, _wall = wall_timers(self, self._try_start, self._publish_status)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._link_thread, name="pm_rig_link",
                                        daemon=True)
        self.get_logger().info(
            f"device {backend} on {port} ({baud} baud); dt = {dt_ns} ns; safe pressure "
            f"{settings.safe_pa:.0f} Pa; silence {silence:g} s, fault after {fault_after:g} s; "
            f"waiting for {start.min_subscribers} subscriber(s) on {STATE.name}; "
            f"trial.iterations = {start.iterations or 'forever'}")
        self._thread.start()

    def _try_start(self) -> None:
        """Poll (20 ms wall) until the board is connected and the start gate opens."""
        if not (self._link.connected and self._topics.gate_open(self._start)):
            return
        self._start_timer.cancel()
        self._link.open_gate()     # the link thread makes the next sample sample 0

    def _link_thread(self) -> None:
        try:
            self._link.run(self._stop)
        except Exception as exc:  # noqa: BLE001 - report, raise the fault, stop the link
            if rclpy.ok(context=self.context) and not self._stop.is_set():
                self.get_logger().error(f"link thread stopped: {exc!r}")
                self._link.set_fault("driver", f"driver link thread stopped: {exc!r}")

    def _publish_sample(self, s: proto.Sample, stamp_ns: int) -> None:
        """Publish one board sample as ``pressure`` and ``joint_states`` (the link thread)."""
        self._publish_pressure(self._pressure_cdr.pack1(stamp_ns, float(s.pressure_pa)))
        self._publish_state(self._state_cdr.pack(
            stamp_ns, ((s.position_nm - self._offset_nm) * 1e-9, s.velocity_nm_per_s * 1e-9)))

    def _on_command(self, data: bytes) -> None:
        command = self._topics.command(data, self._link.loop)
        if command is not None:
            self._link.on_command(*command)

    def _on_reference_trajectory(self, data: bytes) -> None:
        take_reference(self, data, self._topics, self._link.loop, self._dt_ns,
                       self._start.iterations, self._limits)

    def compose(self, state_sink: Callable[[bytes], None],
                ready: Callable[[], bool] | None = None) -> Callable[[bytes], None]:
        """Composed host (:mod:`pm_bringup.loop_host`): as :meth:`PmSimNode.compose`.

        Each state also to ``state_sink`` (after ``joint_states``, from the link
        thread); sample 0 waits for ``ready()`` too; returns the command handler,
        DDS commands are then only judged.
        """
        self._publish_state = tee(self._topics.state_pub.publish, state_sink)
        self._topics.take_commands_in_process(self._link.loop)
        self._topics.host_ready = ready
        return self._on_command

    def _status_message(self) -> DiagnosticArray:
        level, message, values = self._link.status()
        return diagnostic_array(self.get_clock().now().nanoseconds, RIG_DRIVER_NODE,
                                self._hardware_id, level, message, values)

    def _publish_status(self) -> None:
        with self._status_lock:
            try:
                self._topics.status_pub.publish(self._status_message())
            except Exception:  # noqa: BLE001 - shutting down
                if rclpy.ok(context=self.context):
                    raise

    def close(self) -> None:
        """Stop the link thread, leave the board at the safe pressure, final status."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._link.close()
        if rclpy.ok(context=self.context):
            try:
                self._publish_status()
            except Exception:  # noqa: BLE001 - best effort
                pass


def main(args: list[str] | None = None) -> None:
    """Run ``python -m pm_rig_driver.driver_node --ros-args ...``."""
    sys.exit(run_node(PmRigDriverNode, args))


if __name__ == "__main__":
    main()
