"""pm_rig_driver: the real rig's plant node -- the simulator's side of the contract,
spoken to a microcontroller board through a device backend.

It publishes and subscribes exactly what ``pm_sim`` does in realtime mode
(:mod:`pm_description.interface`: ``joint_states``, ``pressure``,
``sim_status``; ``pressure_command``, ``reference_trajectory``), takes the same
``start.*`` and ``trial.iterations`` parameters, and so replaces the simulator
with one bring-up argument (``pm_bringup --plant rig``).  The protocol and the
board's obligations are in ``docs/rig.md`` and :mod:`.serial_protocol`.

Timing.  The board is the clock: it streams one sample frame per sample
period with its sample counter.  The first sample after the start gate opens
is sample 0, stamped ``epoch`` (the next dt grid point of the ROS clock);
sample k (board counter ``c0 + k``) is stamped ``epoch + k dt`` exactly and
published as it arrives.  A command stamped ``epoch + j dt`` is written to the
board at once as ``$P,<c0 + j>,<Pa>``; the board holds it from its next tick.
``late_commands`` counts samples not answered by the time the next sample came,
``missing_commands`` published samples never answered, as ``pm_sim`` counts them.

Faults (each counted in ``sim_status``, each published at once):

* corrupted frames (``crc_errors``, ``frame_errors``) are dropped; the sample
  is lost (``samples_lost``, from counter gaps) and not published.  More than
  ``link.max_bad_frames`` in one second is a fault (ERROR) while it lasts.
* a board that stops talking: no sample for ``link.silence_timeout`` -> link
  ``silent`` (``link_timeouts``), WARN, the safe pressure is written; no
  ``joint_states`` go out, so the controller's watchdog goes safe too.
* the port failing (cable unplugged) -> link ``disconnected``
  (``disconnects``), WARN; reopened every ``link.reconnect_period``
  (``reconnects``), handshake again, the safe pressure written first.
* silent or disconnected for ``link.fault_after`` s -> ERROR ("link dead"),
  which the controller latches; it clears (level WARN) when samples return.
* a board fault (``$F``, or the FAULT flag) -> ERROR with the board's text
  (``board_faults``), the safe pressure written; clears when the board
  reports code 0 / drops the flag.
* a board whose hello does not match (protocol, sample rate) -> ERROR, not
  opened.

While a fault is active or the link is not connected, commands are counted but
not forwarded: the safe pressure written stays on the board (a late answer must
not undo it); the board's own command timeout covers a PC that stops altogether.

Start it alone::

    python -m pm_rig_driver.driver_node --ros-args \\
        --params-file src/pm_description/config/paper_case1.yaml \\
        --params-file src/pm_sim_node/config/rig_example.yaml -p serial.port:=/dev/ttyACM0
"""

from __future__ import annotations

import sys
import threading
import time
from array import array
from typing import Any

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from pm_description.interface import (JOINT_NAME, LOOP_CONSUMER_QOS, PLANT_FAULT_LEVEL,
                                      PRESSURE, PRESSURE_COMMAND, PRESSURE_FRAME,
                                      REFERENCE_TRAJECTORY, SIM_STATUS, STATE, sample_period_ns)
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, declare_scenario
from pm_ros_common.qos import msg_type, qos_profile
from pm_ros_common.stamps import set_stamp, stamp_ns
from pm_description.scenario import ScenarioError

from . import serial_protocol as proto
from .device import Device, DeviceDisconnected, DeviceError, DeviceSettings, make_device
from pm_sim_node.plant_side import declare_plant_start, trial_end

__all__ = ["PmRigDriverNode", "RIG_DRIVER_NODE", "main"]

RIG_DRIVER_NODE = "pm_rig_driver"
_START_POLL_S = 0.02
_STATUS_PERIOD_S = 1.0
_REANCHOR_TOLERANCE_S = 0.25   # a counter this far off the wall clock after a reconnect:
                               # the board restarted; re-anchor on the wall clock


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
        if mode != "realtime":
            raise ScenarioError(f"{name}: clock_mode = {mode!r}: a rig runs in realtime only "
                                "(the board is the clock; lockstep needs a simulator)")
        if max_bad < 0:
            raise ScenarioError(f"{name}: link.max_bad_frames = {max_bad} must be >= 0")
        if baud <= 0:
            raise ScenarioError(f"{name}: serial.baud = {baud} must be > 0")
        for pname, value in (("link.hello_timeout", hello_timeout),
                             ("link.silence_timeout", silence),
                             ("link.reconnect_period", reconnect)):
            if not value > 0.0:
                raise ScenarioError(f"{name}: {pname} = {value!r} s must be > 0")
        if not fault_after >= 0.0:
            raise ScenarioError(f"{name}: link.fault_after = {fault_after!r} s must be >= 0 "
                                "(0 = never)")
        valve = scenario.valve()
        if not valve.min_pressure <= safe_pressure <= valve.max_pressure:
            raise ScenarioError(f"{name}: safe_pressure = {safe_pressure!r} Pa is outside the "
                                f"valve range [{valve.min_pressure}, {valve.max_pressure}] Pa")
        if not port:
            raise ScenarioError(f"{name}: serial.port is empty")
        try:
            self._dt_ns = sample_period_ns(scenario.sample_rate)
            self._device: Device = make_device(
                backend, DeviceSettings(port=port, baud=int(baud),
                                        hello_timeout=float(hello_timeout)))
        except ValueError as exc:
            raise ScenarioError(f"{name}: {exc}") from None

        self._rate_hz = scenario.sample_rate
        self._port = port
        self._backend = backend
        self._start = start
        self._min_subscribers = start.min_subscribers
        self._iterations = start.iterations
        self._silence_ns = int(silence * 1e9)
        self._reconnect_s = float(reconnect)
        self._fault_after_ns = int(fault_after * 1e9)
        self._max_bad = int(max_bad)
        self._safe_pa = float(safe_pressure)
        self._min_pa, self._max_pa = valve.min_pressure, valve.max_pressure
        self._offset_nm = position_offset * proto.NM_PER_M

        # Link state (written by the link thread).
        self._link = "connecting"          # connecting | connected | silent | disconnected
        self._connected = False
        self._lost_since_ns: int | None = None
        self._faults: dict[str, str] = {}  # cause -> reason, while active
        self._board_fault_code = 0
        self._hello: proto.Hello | None = None
        self._io_lock = threading.Lock()
        # Counters.
        self._samples_lost = 0
        self._link_timeouts = 0
        self._disconnects = 0
        self._reconnects = 0
        self._board_faults = 0
        self._board_restarts = 0
        self._write_errors = 0
        self._counter_errors = 0
        self._waiting_samples = 0
        self._commands_received = 0
        self._stale_commands = 0
        self._late_commands = 0
        self._missing_commands = 0
        # Trial bookkeeping.
        self._gate_open = False
        self._started = False
        self._complete = False
        self._epoch_ns = 0
        self._c_offset = 0                 # board counter of sample k: (k + c_offset) mod 2**32
        self._last_c = 0
        self._last_sample_mono = 0         # when the last sample came (re-anchoring)
        self._last_rx_ns = 0               # ... or the link (re)connected (silence)
        self._reconnected = False
        self._k = -1                       # last published sample
        self._lost: list[tuple[int, int]] = []   # (first k, count) of samples never published
        self._latest_j = -1                # newest answered sample
        self._answered = 0
        self._t_end_ns: int | None = None
        self._flags = 0

        js_type = msg_type(STATE)
        self._state_msg = js_type()
        self._state_msg.name = [JOINT_NAME]
        self._state_msg.position = array("d", [0.0])
        self._state_msg.velocity = array("d", [0.0])
        self._position = self._state_msg.position
        self._velocity = self._state_msg.velocity
        self._pressure_msg = msg_type(PRESSURE)()
        self._pressure_msg.header.frame_id = PRESSURE_FRAME
        self._pressure_msg.variance = 0.0
        self._stamps = (self._state_msg.header.stamp, self._pressure_msg.header.stamp)

        self._state_pub = self.create_publisher(js_type, STATE.name, qos_profile(STATE))
        self._pressure_pub = self.create_publisher(msg_type(PRESSURE), PRESSURE.name,
                                                   qos_profile(PRESSURE))
        self._status_pub = self.create_publisher(DiagnosticArray, SIM_STATUS.name,
                                                 qos_profile(SIM_STATUS))
        self._command_sub = self.create_subscription(
            msg_type(PRESSURE_COMMAND), PRESSURE_COMMAND.name, self._on_command,
            qos_profile(LOOP_CONSUMER_QOS))
        self.create_subscription(msg_type(REFERENCE_TRAJECTORY), REFERENCE_TRAJECTORY.name,
                                 self._on_reference_trajectory, qos_profile(REFERENCE_TRAJECTORY))
        self._status_lock = threading.Lock()
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._start_timer = self.create_timer(_START_POLL_S, self._try_start, clock=wall)
        self.create_timer(_STATUS_PERIOD_S, self._publish_status, clock=wall)

        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._link_thread, name="pm_rig_link",
                                        daemon=True)
        self.get_logger().info(
            f"device {backend} on {port} ({baud} baud); dt = {self._dt_ns} ns; safe pressure "
            f"{self._safe_pa:.0f} Pa; silence {silence:g} s, fault after {fault_after:g} s; "
            f"waiting for {self._min_subscribers} subscriber(s) on {STATE.name}; "
            f"trial.iterations = {self._iterations or 'forever'}")
        self._thread.start()

    # --- start gate ------------------------------------------------------------------

    def _try_start(self) -> None:
        if not (self._connected and
                self._start.gate_open(self._state_pub, self._pressure_pub, self._command_sub)):
            return
        self._start_timer.cancel()
        self._gate_open = True     # the link thread makes the next sample sample 0

    # --- the link thread -------------------------------------------------------------

    def _link_thread(self) -> None:
        try:
            self._run_link()
        except Exception as exc:  # noqa: BLE001 - report, raise the fault, stop the link
            if rclpy.ok(context=self.context) and not self._stop.is_set():
                self.get_logger().error(f"link thread stopped: {exc!r}")
                self._set_fault("driver", f"driver link thread stopped: {exc!r}")

    def _run_link(self) -> None:
        stop = self._stop
        device = self._device
        silence = self._silence_ns
        monotonic_ns = time.monotonic_ns
        bad_window_start = monotonic_ns()
        bad_at_window_start = 0
        while not stop.is_set():
            if not self._connected:
                if not self._connect():
                    self._check_dead(monotonic_ns())
                    stop.wait(self._reconnect_s)
                continue
            try:
                frame = device.read(silence / 1e9)
            except DeviceDisconnected as exc:
                self._lose_link("disconnected", str(exc))
                continue
            now = monotonic_ns()
            if type(frame) is proto.Sample:
                if self._link != "connected":
                    self._link_back()
                self._on_sample(frame, now)
            elif frame is not None:
                self._on_board_fault(frame)
            elif now - self._last_rx_ns > silence and self._link == "connected":
                self._link_timeouts += 1
                self._lose_link("silent", f"no sample for {silence / 1e6:g} ms")
            if self._link != "connected":
                self._check_dead(now)
            if now - bad_window_start >= 1_000_000_000:
                bad = device.crc_errors + device.frame_errors
                if bad - bad_at_window_start > self._max_bad:
                    self._set_fault("frames", f"serial link corrupt: {bad - bad_at_window_start}"
                                    f" bad frames in {(now - bad_window_start) / 1e9:.1f} s "
                                    f"(link.max_bad_frames {self._max_bad})")
                elif "frames" in self._faults:
                    self._clear_fault("frames")
                bad_window_start, bad_at_window_start = now, bad

    def _connect(self) -> bool:
        """Open and handshake; True when connected."""
        try:
            hello = self._device.open()
        except DeviceDisconnected as exc:
            if self._link == "connecting" and self._lost_since_ns is None:
                self._lost_since_ns = time.monotonic_ns()
                self.get_logger().warn(f"board not reachable yet: {exc}")
            return False
        except DeviceError as exc:
            self._set_fault("handshake", str(exc))
            return False
        problems = []
        if hello.protocol != proto.PROTOCOL_VERSION:
            problems.append(f"protocol {hello.protocol} != {proto.PROTOCOL_VERSION}")
        if abs(hello.rate_hz - self._rate_hz) > 1e-9:
            problems.append(f"sample rate {hello.rate_hz} Hz != sample_rate {self._rate_hz:g} Hz")
        if problems:
            self._device.close()
            self._set_fault("handshake", f"board on {self._port} refused: " + "; ".join(problems))
            return False
        self._clear_fault("handshake")
        first = self._hello is None
        self._hello = hello
        self._connected = True
        if not first:
            # Back after a lost link: the board holds whatever it last had (or its own
            # timeout's safe pressure); make it the safe pressure until the controller
            # answers again.  (On the first connection the board waits at rest.)
            self._reconnects += 1
            self._reconnected = True
            self._write_board(self._safe_pa)
        self._last_rx_ns = time.monotonic_ns()
        self._link = "connected"
        self._lost_since_ns = None
        self._clear_fault("link")
        self.get_logger().info(
            f"board {'re' if not first else ''}connected on {self._port}: protocol "
            f"{hello.protocol}, {hello.rate_hz} Hz, command timeout {hello.timeout_ms} ms, "
            f"safe {hello.safe_pa} Pa, range [{hello.min_pa}, {hello.max_pa}] Pa")
        self._publish_status()
        return True

    def _lose_link(self, state: str, reason: str) -> None:
        if state == "disconnected":
            self._disconnects += 1
            self._connected = False
            with self._io_lock:
                self._device.close()
        else:
            self._write_board(self._safe_pa)   # the board's own timeout would, too
        if self._lost_since_ns is None:
            self._lost_since_ns = time.monotonic_ns()
        self._link = state
        self.get_logger().warn(f"link {state}: {reason}")
        self._publish_status()

    def _link_back(self) -> None:
        self._link = "connected"
        self._lost_since_ns = None
        self._clear_fault("link")
        self.get_logger().info("link back: samples flow again")
        self._publish_status()

    def _check_dead(self, now: int) -> None:
        since = self._lost_since_ns
        # Before the trial starts nothing is controlled: an unreachable board only
        # delays the start (warned), it is not a fault the controller should latch.
        if (self._fault_after_ns and since is not None and self._started
                and "link" not in self._faults and now - since >= self._fault_after_ns):
            self._set_fault("link", f"serial link dead: {self._link} for "
                                    f"{(now - since) / 1e9:.2f} s on {self._port}")

    def _on_board_fault(self, frame: proto.Fault) -> None:
        """``$F``: a fault (counted once, however it was first seen) or its clearing."""
        if frame.code == 0:
            if "board" in self._faults:
                self._board_fault_code = 0
                self._clear_fault("board")
            return
        if frame.code != self._board_fault_code:
            if "board" not in self._faults:   # not already seen by the FAULT flag
                self._board_faults += 1
            self._board_fault_code = frame.code
            self._set_fault("board", f"board fault {frame.code}: {frame.text}")

    def _set_fault(self, cause: str, reason: str) -> None:
        if self._faults.get(cause) == reason:
            return
        self._faults[cause] = reason
        self.get_logger().error(reason)
        self._write_board(self._safe_pa)
        self._publish_status()

    def _clear_fault(self, cause: str) -> None:
        reason = self._faults.pop(cause, None)
        if reason is not None:
            self.get_logger().info(f"cleared: {reason}")
            self._publish_status()

    def _write_board(self, pressure_pa: float) -> None:
        """Write a pressure for the newest sample; a lost link is the link thread's to see."""
        if not self._connected:
            return
        with self._io_lock:
            try:
                self._device.write_pressure(self._last_c, pressure_pa)
            except DeviceDisconnected:
                self._write_errors += 1

    # --- samples ---------------------------------------------------------------------

    def _on_sample(self, s: proto.Sample, now: int) -> None:
        self._last_rx_ns = now
        flags = s.flags
        if flags != self._flags:
            if flags & proto.FLAG_FAULT and not self._flags & proto.FLAG_FAULT:
                if "board" not in self._faults:   # the flag before the $F report (lost?)
                    self._board_faults += 1
                    self._set_fault("board", "board fault (FAULT flag set, no report yet)")
            elif self._flags & proto.FLAG_FAULT and not flags & proto.FLAG_FAULT:
                self._board_fault_code = 0
                self._clear_fault("board")
            self._flags = flags
        c = s.counter
        if not self._started:
            self._last_c = c
            self._last_sample_mono = now
            if not self._gate_open or self._complete:
                return
            dt = self._dt_ns
            ros_now = self.get_clock().now().nanoseconds
            self._epoch_ns = -(-ros_now // dt) * dt
            self._c_offset = c
            self._started = True
            self._reconnected = False
            self._publish(s, 0)
            return
        d = proto.counter_delta(c, self._last_c)
        if self._reconnected:
            self._reconnected = False
            expected = round((now - self._last_sample_mono) / self._dt_ns)
            if d <= 0 or abs(d - expected) * self._dt_ns > _REANCHOR_TOLERANCE_S * 1e9:
                # The board restarted (its counter began again): keep the stamp grid on
                # the wall clock instead.
                self._board_restarts += 1
                d = max(1, expected)
                self._c_offset = (c - (self._k + d)) % proto.COUNTER_MODULUS
        self._last_sample_mono = now
        if d <= 0:
            self._counter_errors += 1      # a repeated or old counter: not a new sample
            return
        self._last_c = c
        if self._complete:
            return
        k = self._k + d
        if d > 1:
            self._samples_lost += d - 1
            self._lost.append((self._k + 1, d - 1))
        self._publish(s, k)

    def _publish(self, s: proto.Sample, k: int) -> None:
        t = self._epoch_ns + k * self._dt_ns
        t_end = self._t_end_ns
        if t_end is not None and t >= t_end:
            self._finish(k)
            return
        if k > 0 and self._latest_j != self._k:
            self._late_commands += 1
        if s.flags & proto.FLAG_WAITING:
            self._waiting_samples += 1
        sec, nanosec = divmod(t, 1_000_000_000)
        for stamp in self._stamps:
            stamp.sec = sec
            stamp.nanosec = nanosec
        self._position[0] = (s.position_nm - self._offset_nm) * 1e-9
        self._velocity[0] = s.velocity_nm_per_s * 1e-9
        self._pressure_msg.fluid_pressure = float(s.pressure_pa)
        self._k = k          # before the state goes out: its answer may come at once
        self._pressure_pub.publish(self._pressure_msg)
        self._state_pub.publish(self._state_msg)

    def _published_upto(self, j: int) -> int:
        return j + 1 - sum(n for first, n in self._lost if first <= j)

    def _finish(self, k: int) -> None:
        self._complete = True
        self.get_logger().info(
            f"trial complete after {k} samples (t_end {self._t_end_ns} ns); late "
            f"{self._late_commands}, missing {self._missing(final=True)}, stale "
            f"{self._stale_commands}, lost {self._samples_lost}")
        self._write_board(self._safe_pa)
        self._publish_status()

    def _missing(self, final: bool = False) -> int:
        """Published samples never answered: before the newest answer, or all at the end."""
        if not self._started:
            return 0
        upto = self._k if (final or self._complete) else self._latest_j
        if upto < 0:
            return 0
        return max(0, self._published_upto(upto) - self._answered)

    # --- commands --------------------------------------------------------------------

    def _on_command(self, msg: Any) -> None:
        self._commands_received += 1
        if not self._started:
            self._stale_commands += 1
            return
        j, rem = divmod(stamp_ns(msg.header.stamp) - self._epoch_ns, self._dt_ns)
        if rem or not self._latest_j <= j <= self._k:
            self._stale_commands += 1
            return
        if j > self._latest_j:   # equal: a re-command of the sample answered last (safe P)
            self._latest_j = j
            self._answered += 1
        if self._faults or self._complete or self._link != "connected":
            return   # the safe pressure stays on the board (a late answer must not undo it)
        pa = msg.fluid_pressure
        pa = self._min_pa if pa < self._min_pa else self._max_pa if pa > self._max_pa else pa
        if not self._connected:
            return
        with self._io_lock:
            try:
                self._device.write_pressure((j + self._c_offset) % proto.COUNTER_MODULUS, pa)
            except DeviceDisconnected:
                self._write_errors += 1

    def _on_reference_trajectory(self, msg: Any) -> None:
        got = trial_end(self, msg, self._dt_ns, self._iterations)
        if got is not None and got[2] is not None:
            self._t_end_ns = got[2]

    # --- status ----------------------------------------------------------------------

    def _status_message(self) -> DiagnosticArray:
        dev = self._device
        late, missing = self._late_commands, self._missing()
        status = DiagnosticStatus()
        status.name = RIG_DRIVER_NODE
        status.hardware_id = f"{self._backend}:{self._port}"
        counted = (late or missing or dev.crc_errors or dev.frame_errors or self._samples_lost
                   or self._link_timeouts or self._disconnects)
        if self._faults:
            status.level = bytes([PLANT_FAULT_LEVEL])
            status.message = "; ".join(self._faults.values())
        else:
            status.level = DiagnosticStatus.WARN if (counted or self._link != "connected") \
                else DiagnosticStatus.OK
            if self._complete:
                status.message = "trial complete"
            elif self._link != "connected":
                status.message = f"link {self._link} ({self._port})"
            elif not self._started:
                status.message = f"waiting for {self._min_subscribers} subscriber(s) on " \
                                 f"{STATE.name}"
            else:
                status.message = "running"
        values = (("clock_mode", "realtime"), ("samples_published", self._published()),
                  ("commands_received", self._commands_received),
                  ("stale_commands", self._stale_commands), ("late_commands", late),
                  ("missing_commands", missing),
                  ("sim_time", repr(max(self._k, 0) * self._dt_ns / 1e9)),
                  ("trial_complete", "true" if self._complete else "false"),
                  ("samples_before_first_command", self._waiting_samples),
                  ("link", self._link), ("port", self._port),
                  ("crc_errors", dev.crc_errors), ("frame_errors", dev.frame_errors),
                  ("samples_lost", self._samples_lost), ("link_timeouts", self._link_timeouts),
                  ("disconnects", self._disconnects), ("reconnects", self._reconnects),
                  ("board_faults", self._board_faults), ("board_flags", self._flags),
                  ("board_restarts", self._board_restarts),
                  ("counter_errors", self._counter_errors),
                  ("write_errors", self._write_errors),
                  ("faults", "; ".join(self._faults.values())))
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values]
        msg = DiagnosticArray()
        stamp = Time()
        set_stamp(stamp, self.get_clock().now().nanoseconds)
        msg.header.stamp = stamp
        msg.status = [status]
        return msg

    def _published(self) -> int:
        return self._published_upto(self._k) if self._k >= 0 else 0

    def _publish_status(self) -> None:
        with self._status_lock:
            try:
                self._status_pub.publish(self._status_message())
            except Exception:  # noqa: BLE001 - shutting down
                if rclpy.ok(context=self.context):
                    raise

    def close(self) -> None:
        """Stop the link thread, leave the board at the safe pressure, final status."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._write_board(self._safe_pa)
        with self._io_lock:
            self._device.close()
        self._connected = False
        if rclpy.ok(context=self.context):
            try:
                self._publish_status()
            except Exception:  # noqa: BLE001 - best effort
                pass


def main(args: list[str] | None = None) -> None:
    """``python -m pm_rig_driver.driver_node --ros-args ...``"""
    sys.exit(run_node(PmRigDriverNode, args))


if __name__ == "__main__":
    main()
