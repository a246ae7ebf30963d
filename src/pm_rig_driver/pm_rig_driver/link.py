"""The rig's serial link as a pure class (no rclpy): what ``pm_rig_driver`` decides.

:class:`RigLink` talks to the board through a :class:`~.device.Device` and
keeps the plant side of the loop in a
:class:`~pm_sim_node.plant_loop.RealtimeLoop` (late / missing / stale
commands, the trial end); the node only wires it to the topics.  Clocks are
passed in (``monotonic_ns`` for the link's timeouts, ``ros_now_ns`` for the
stamp grid's epoch), so a fake device and a fake clock drive it in tests.

Timing.  The board is the clock: it streams one sample frame per sample
period with its sample counter.  The first sample after the start gate opens
is sample 0, stamped ``epoch`` (the next dt grid point of the ROS clock);
sample k (board counter ``c0 + k``) is stamped ``epoch + k dt`` exactly.  A
command stamped ``epoch + j dt`` is written to the board at once as
``$P,<c0 + j>,<Pa>``; the board holds it from its next tick.

Faults (each counted in ``sim_status``, each published at once through ``notify``):

* corrupted frames (``crc_errors``, ``frame_errors``, counted by the device)
  are dropped; the sample is lost (``samples_lost``, from counter gaps) and not
  published.  More than ``max_bad_frames`` in one second is a fault (ERROR)
  while it lasts.
* a board that stops talking: no sample for ``silence`` -> link ``silent``
  (``link_timeouts``), WARN, the safe pressure is written.
* the port failing (cable unplugged) -> link ``disconnected``
  (``disconnects``), WARN; reopened every ``reconnect_s`` (``reconnects``),
  handshake again, the safe pressure written first.  A board whose counter is
  then more than 0.25 s off the wall clock restarted meanwhile
  (``board_restarts``): the counter is re-anchored on the wall clock.
* silent or disconnected for ``fault_after`` (once the trial started) -> ERROR
  ("link dead"); it clears (level WARN) when samples return.
* a board fault (``$F``, or the FAULT flag) -> ERROR with the board's text
  (``board_faults``), the safe pressure written; clears when the board
  reports code 0 / drops the flag.
* a board whose hello does not match (protocol, sample rate) -> ERROR, not opened.

While a fault is active or the link is not connected, commands are counted but
not forwarded: the safe pressure written stays on the board (a late answer must
not undo it).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from pm_description.interface import LEVEL_OK as OK
from pm_description.interface import LEVEL_WARN as WARN
from pm_description.interface import PLANT_FAULT_LEVEL
from pm_description.scenario import ScenarioError
from pm_ros_common.log import Log
from pm_sim_node.plant_loop import PlantStart, RealtimeLoop

from . import serial_protocol as proto
from .device import Device, DeviceDisconnected, DeviceError

__all__ = ["LinkSettings", "RigLink", "REANCHOR_TOLERANCE_NS"]

# A counter this far off the wall clock after a reconnect: the board restarted; re-anchor.
REANCHOR_TOLERANCE_NS = 250_000_000
_BAD_FRAME_WINDOW_NS = 1_000_000_000


@dataclass(frozen=True)
class LinkSettings:
    """The driver's link parameters, checked (:meth:`checked`)."""

    port: str
    rate_hz: float
    dt_ns: int
    silence_ns: int
    reconnect_s: float
    fault_after_ns: int         # 0 = never
    max_bad_frames: int
    safe_pa: float
    min_pa: float
    max_pa: float
    position_offset_nm: float

    @classmethod
    def checked(cls, node_name: str, *, mode: str, port: str, baud: int, hello_timeout: float,
                silence: float, reconnect: float, fault_after: float, max_bad_frames: int,
                safe_pressure: float, position_offset: float, rate_hz: float, dt_ns: int,
                valve_range: tuple[float, float]) -> "LinkSettings":
        """Return the settings; refuse each value a rig cannot run with, by name."""
        if mode != "realtime":
            raise ScenarioError(f"{node_name}: clock_mode = {mode!r}: a rig runs in realtime "
                                "only (the board is the clock; lockstep needs a simulator)")
        if max_bad_frames < 0:
            raise ScenarioError(f"{node_name}: link.max_bad_frames = {max_bad_frames} must be "
                                ">= 0")
        if baud <= 0:
            raise ScenarioError(f"{node_name}: serial.baud = {baud} must be > 0")
        for name, value in (("link.hello_timeout", hello_timeout),
                            ("link.silence_timeout", silence),
                            ("link.reconnect_period", reconnect)):
            if not value > 0.0:
                raise ScenarioError(f"{node_name}: {name} = {value!r} s must be > 0")
        if not fault_after >= 0.0:
            raise ScenarioError(f"{node_name}: link.fault_after = {fault_after!r} s must be "
                                ">= 0 (0 = never)")
        low, high = valve_range
        if not low <= safe_pressure <= high:
            raise ScenarioError(f"{node_name}: safe_pressure = {safe_pressure!r} Pa is outside "
                                f"the valve range [{low}, {high}] Pa")
        if not port:
            raise ScenarioError(f"{node_name}: serial.port is empty")
        return cls(port=port, rate_hz=rate_hz, dt_ns=dt_ns, silence_ns=int(silence * 1e9),
                   reconnect_s=float(reconnect), fault_after_ns=int(fault_after * 1e9),
                   max_bad_frames=int(max_bad_frames), safe_pa=float(safe_pressure),
                   min_pa=low, max_pa=high,
                   position_offset_nm=position_offset * proto.NM_PER_M)


class RigLink:
    """The board's link and the rig's side of the loop (see the module docstring).

    ``publish(sample, stamp_ns)`` puts one sample out (the node's topics);
    ``notify()`` publishes ``sim_status`` at once.  :meth:`run` is the link
    thread; :meth:`on_command` is called from the command callback.
    """

    def __init__(self, device: Device, settings: LinkSettings, start: PlantStart, log: Log,
                 publish: Callable[[proto.Sample, int], None], notify: Callable[[], None],
                 ros_now_ns: Callable[[], int] = time.time_ns,
                 monotonic_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.device = device
        self.settings = settings
        self.start = start
        self.loop = RealtimeLoop(settings.dt_ns, self._clip, latency=False)
        self._log = log
        self._publish = publish
        self._notify = notify
        self._ros_now_ns = ros_now_ns
        self._now = monotonic_ns
        self.link = "connecting"          # connecting | connected | silent | disconnected
        self.connected = False
        self.faults: dict[str, str] = {}  # cause -> reason, while active
        self.hello: proto.Hello | None = None
        self.flags = 0
        self._lost_since_ns: int | None = None
        self._board_fault_code = 0
        self._io_lock = threading.Lock()
        self.link_timeouts = 0
        self.disconnects = 0
        self.reconnects = 0
        self.board_faults = 0
        self.board_restarts = 0
        self.write_errors = 0
        self.counter_errors = 0
        self._gate_open = False
        self._c_offset = 0                # board counter of sample k: (k + c_offset) mod 2**32
        self._last_c = 0
        self._last_sample_mono = 0        # when the last sample came (re-anchoring)
        self._last_rx_ns = 0              # ... or the link (re)connected (silence)
        self._reconnected = False
        self._bad_window_start = monotonic_ns()
        self._bad_at_window_start = 0

    def _clip(self, pressure_pa: float) -> float:
        s = self.settings
        return s.min_pa if pressure_pa < s.min_pa else s.max_pa if pressure_pa > s.max_pa \
            else pressure_pa

    # --- the link thread -------------------------------------------------------------

    def open_gate(self) -> None:
        """Let the next sample be sample 0 (the start gate opened)."""
        self._gate_open = True

    def run(self, stop: threading.Event) -> None:
        """Serve the link until ``stop`` is set (the link thread)."""
        while not stop.is_set():
            if not self.poll():
                stop.wait(self.settings.reconnect_s)

    def poll(self) -> bool:
        """Connect, or take one frame (or a silence); False: wait a reconnect period."""
        if not self.connected:
            if self._connect():
                return True
            self._check_dead(self._now())
            return False
        silence = self.settings.silence_ns
        try:
            frame = self.device.read(silence / 1e9)
        except DeviceDisconnected as exc:
            self._lose_link("disconnected", str(exc))
            return True
        now = self._now()
        if type(frame) is proto.Sample:
            if self.link != "connected":
                self._link_back()
            self._on_sample(frame, now)
        elif frame is not None:
            self._on_board_fault(frame)
        elif now - self._last_rx_ns > silence and self.link == "connected":
            self.link_timeouts += 1
            self._lose_link("silent", f"no sample for {silence / 1e6:g} ms")
        if self.link != "connected":
            self._check_dead(now)
        if now - self._bad_window_start >= _BAD_FRAME_WINDOW_NS:
            self._check_bad_frames(now)
        return True

    def _check_bad_frames(self, now: int) -> None:
        bad = self.device.crc_errors + self.device.frame_errors
        in_window = bad - self._bad_at_window_start
        limit = self.settings.max_bad_frames
        if in_window > limit:
            self.set_fault("frames", f"serial link corrupt: {in_window} bad frames in "
                           f"{(now - self._bad_window_start) / 1e9:.1f} s "
                           f"(link.max_bad_frames {limit})")
        elif "frames" in self.faults:
            self._clear_fault("frames")
        self._bad_window_start, self._bad_at_window_start = now, bad

    def _connect(self) -> bool:
        """Open and handshake; return True when connected."""
        s = self.settings
        try:
            hello = self.device.open()
        except DeviceDisconnected as exc:
            if self.link == "connecting" and self._lost_since_ns is None:
                self._lost_since_ns = self._now()
                self._log.warning(f"board not reachable yet: {exc}")
            return False
        except DeviceError as exc:
            self.set_fault("handshake", str(exc))
            return False
        problems = []
        if hello.protocol != proto.PROTOCOL_VERSION:
            problems.append(f"protocol {hello.protocol} != {proto.PROTOCOL_VERSION}")
        if abs(hello.rate_hz - s.rate_hz) > 1e-9:
            problems.append(f"sample rate {hello.rate_hz} Hz != sample_rate {s.rate_hz:g} Hz")
        if problems:
            self.device.close()
            self.set_fault("handshake", f"board on {s.port} refused: " + "; ".join(problems))
            return False
        self._clear_fault("handshake")
        first = self.hello is None
        self.hello = hello
        self.connected = True
        if not first:
            # Back after a lost link: the board holds whatever it last had (or its own
            # timeout's safe pressure); make it the safe pressure until the controller
            # answers again.  (On the first connection the board waits at rest.)
            self.reconnects += 1
            self._reconnected = True
            self._write_board(s.safe_pa)
        self._last_rx_ns = self._now()
        self.link = "connected"
        self._lost_since_ns = None
        self._clear_fault("link")
        self._log.info(
            f"board {'re' if not first else ''}connected on {s.port}: protocol "
            f"{hello.protocol}, {hello.rate_hz} Hz, command timeout {hello.timeout_ms} ms, "
            f"safe {hello.safe_pa} Pa, range [{hello.min_pa}, {hello.max_pa}] Pa")
        self._notify()
        return True

    def _lose_link(self, state: str, reason: str) -> None:
        if state == "disconnected":
            self.disconnects += 1
            self.connected = False
            with self._io_lock:
                self.device.close()
        else:
            self._write_board(self.settings.safe_pa)   # the board's own timeout would, too
        if self._lost_since_ns is None:
            self._lost_since_ns = self._now()
        self.link = state
        self._log.warning(f"link {state}: {reason}")
        self._notify()

    def _link_back(self) -> None:
        self.link = "connected"
        self._lost_since_ns = None
        self._clear_fault("link")
        self._log.info("link back: samples flow again")
        self._notify()

    def _check_dead(self, now: int) -> None:
        since = self._lost_since_ns
        after = self.settings.fault_after_ns
        # Before the trial starts nothing is controlled: an unreachable board only
        # delays the start (warned), it is not a fault the controller should latch.
        if (after and since is not None and self.loop.started
                and "link" not in self.faults and now - since >= after):
            self.set_fault("link", f"serial link dead: {self.link} for "
                                   f"{(now - since) / 1e9:.2f} s on {self.settings.port}")

    def _on_board_fault(self, frame: proto.Fault) -> None:
        """Take ``$F``: a fault (counted once, however it was first seen) or its clearing."""
        if frame.code == 0:
            if "board" in self.faults:
                self._board_fault_code = 0
                self._clear_fault("board")
            return
        if frame.code != self._board_fault_code:
            if "board" not in self.faults:   # not already seen by the FAULT flag
                self.board_faults += 1
            self._board_fault_code = frame.code
            self.set_fault("board", f"board fault {frame.code}: {frame.text}")

    def set_fault(self, cause: str, reason: str) -> None:
        """Raise a fault (ERROR, logged, published at once): the safe pressure is written."""
        if self.faults.get(cause) == reason:
            return
        self.faults[cause] = reason
        self._log.error(reason)
        self._write_board(self.settings.safe_pa)
        self._notify()

    def _clear_fault(self, cause: str) -> None:
        reason = self.faults.pop(cause, None)
        if reason is not None:
            self._log.info(f"cleared: {reason}")
            self._notify()

    def _write_board(self, pressure_pa: float) -> None:
        """Write a pressure for the newest sample; a lost link is the link thread's to see."""
        if not self.connected:
            return
        with self._io_lock:
            try:
                self.device.write_pressure(self._last_c, pressure_pa)
            except DeviceDisconnected:
                self.write_errors += 1

    # --- samples ---------------------------------------------------------------------

    def _on_sample(self, s: proto.Sample, now: int) -> None:
        self._last_rx_ns = now
        flags = s.flags
        if flags != self.flags:
            if flags & proto.FLAG_FAULT and not self.flags & proto.FLAG_FAULT:
                if "board" not in self.faults:   # the flag before the $F report (lost?)
                    self.board_faults += 1
                    self.set_fault("board", "board fault (FAULT flag set, no report yet)")
            elif self.flags & proto.FLAG_FAULT and not flags & proto.FLAG_FAULT:
                self._board_fault_code = 0
                self._clear_fault("board")
            self.flags = flags
        c = s.counter
        loop = self.loop
        dt = self.settings.dt_ns
        if not loop.started:
            self._last_c = c
            self._last_sample_mono = now
            if not self._gate_open or loop.complete:
                return
            loop.start(-(-self._ros_now_ns() // dt) * dt)   # the next grid point
            self._c_offset = c
            self._reconnected = False
            self._put_out(s, 0)
            return
        d = proto.counter_delta(c, self._last_c)
        if self._reconnected:
            self._reconnected = False
            expected = round((now - self._last_sample_mono) / dt)
            if d <= 0 or abs(d - expected) * dt > REANCHOR_TOLERANCE_NS:
                # The board restarted (its counter began again): keep the stamp grid on
                # the wall clock instead.
                self.board_restarts += 1
                d = max(1, expected)
                self._c_offset = (c - (loop.k + d)) % proto.COUNTER_MODULUS
        self._last_sample_mono = now
        if d <= 0:
            self.counter_errors += 1      # a repeated or old counter: not a new sample
            return
        self._last_c = c
        if loop.complete:
            return
        k = loop.k + d
        if d > 1:
            loop.samples_lost_at(loop.k + 1, d - 1)
        self._put_out(s, k)

    def _put_out(self, s: proto.Sample, k: int) -> None:
        loop = self.loop
        if loop.at_end(k):
            self._finish(k)
            return
        loop.answer_due()
        if s.flags & proto.FLAG_WAITING:
            loop.samples_before_first_command += 1
        self._publish(s, loop.publishing(k))   # k is published before its answer can come

    def _finish(self, k: int) -> None:
        loop = self.loop
        loop.finish()
        self._log.info(
            f"trial complete after {k} samples (t_end {loop.t_end_ns} ns); late "
            f"{loop.late_commands}, missing {loop.missing_commands()}, stale "
            f"{loop.stale_commands}, lost {loop.samples_lost}")
        self._write_board(self.settings.safe_pa)
        self._notify()

    # --- commands, status, close -----------------------------------------------------

    def on_command(self, stamp_ns: int, pressure_pa: float) -> None:
        """Forward a command to the board (counter of the sample it answers), if allowed."""
        loop = self.loop
        j = loop.on_command(stamp_ns, pressure_pa, 0)
        if j < 0 or self.faults or loop.complete or self.link != "connected":
            return   # the safe pressure stays on the board (a late answer must not undo it)
        if not self.connected:
            return
        with self._io_lock:
            try:
                self.device.write_pressure((j + self._c_offset) % proto.COUNTER_MODULUS,
                                           loop.latest[0])
            except DeviceDisconnected:
                self.write_errors += 1

    def status(self) -> tuple[int, str, tuple[tuple[str, Any], ...]]:
        """Return ``sim_status``'s level, message and key/value pairs."""
        dev, loop, link, port = self.device, self.loop, self.link, self.settings.port
        late, missing = loop.late_commands, loop.missing_commands()
        counted = (late or missing or dev.crc_errors or dev.frame_errors or loop.samples_lost
                   or self.link_timeouts or self.disconnects)
        problems = list(self.faults.values()) + (   # a second commander: plant_side
            [loop.commander_error] if loop.commander_error else [])
        if problems:
            level, message = PLANT_FAULT_LEVEL, "; ".join(problems)
        else:
            level = WARN if (counted or link != "connected") else OK
            if loop.complete:
                message = "trial complete"
            elif link != "connected":
                message = f"link {link} ({port})"
            else:
                message = loop.status_message(self.start)
        values = loop.counts(repr(max(loop.k, 0) * self.settings.dt_ns / 1e9)) + (
            ("link", link), ("port", port),
            ("crc_errors", dev.crc_errors), ("frame_errors", dev.frame_errors),
            ("samples_lost", loop.samples_lost), ("link_timeouts", self.link_timeouts),
            ("disconnects", self.disconnects), ("reconnects", self.reconnects),
            ("board_faults", self.board_faults), ("board_flags", self.flags),
            ("board_restarts", self.board_restarts), ("counter_errors", self.counter_errors),
            ("write_errors", self.write_errors), ("faults", "; ".join(self.faults.values())))
        return level, message, values

    def close(self) -> None:
        """Leave the board at the safe pressure and close the device."""
        self._write_board(self.settings.safe_pa)
        with self._io_lock:
            self.device.close()
        self.connected = False
