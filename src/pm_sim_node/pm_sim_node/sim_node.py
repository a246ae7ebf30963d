"""pm_sim: the pneumatic-muscle plant of a scenario as a ROS 2 node.

Topics (names, types, QoS and units are those of :mod:`pm_description.interface`):

* pub ``joint_states`` (:data:`~pm_description.interface.STATE`): sample k, stamp
  ``epoch + k dt``; position = measured x1 [m], velocity = measured x2 [m/s]
  (plant state plus the scenario's sensor noise), ``name = [JOINT_NAME]``.
* pub ``pressure`` (:data:`~pm_description.interface.PRESSURE`): the held absolute
  pressure [Pa] ``P0 + u`` over the interval that ended at sample k (P0 before
  the first command); ``frame_id = PRESSURE_FRAME``; same stamp.
* pub ``/clock`` (:data:`~pm_description.interface.CLOCK`, lockstep only): ``t_k``,
  published before the sample's pressure and state.
* pub ``sim_status`` (:data:`~pm_description.interface.SIM_STATUS`): 1 Hz wall
  timer, once at the trial end and once on close.
* sub ``pressure_command`` (:data:`~pm_description.interface.PRESSURE_COMMAND`):
  absolute pressure [Pa]; ``header.stamp`` = the stamp of the state it answers.
* sub ``reference_trajectory`` (latched): its ``t0`` and period give the trial end.

Parameters: the scenario's shared and ``pm_sim`` sections (``ros2 param describe``)
and

* ``clock_mode`` ('lockstep' | 'realtime', default 'lockstep');
* ``start.min_subscribers`` (int, default 1): subscribers on ``joint_states``
  to wait for before sample 0;
* ``trial.iterations`` (int, default 0 = run forever): stop publishing once a
  state stamp would reach ``t_end = t0 + iterations T`` (t0, T from
  ``reference_trajectory``; no end until it is known);
* ``lockstep.stall_warning`` (double s, default 5.0): warn once per stall when
  the awaited command has not come for this many wall seconds.  When a new
  ``pressure_command`` publisher appears during a stall (a controller restarted
  after a crash), the awaited sample is published again, unchanged;
* ``realtime.spin_window`` (double us, default 0): busy-wait this long before each
  realtime tick instead of sleeping up to it (0: sleep; a spin starves the command
  callback of the GIL, see docs/performance.md).

Loop statistics (``sim_status`` and the log at close; preallocated, nothing
allocated per sample): ``latency_p50_us``, ``latency_p99_us``, ``latency_max_us``
(publishing a state to the callback of the command answering it),
``tick_late_*_us`` and ``period_jitter_*_us`` (realtime: the tick after its
deadline, ``|period - dt|``) and ``late_commands_in_window``, over the samples
stamped at or after t0 once the reference is known (``stats_window``).

Timing.  The plant steps exactly as the offline run
(:func:`pm_ilc_controller.simulation.simulate`): ``PlantSimulator`` with
``dt = reference.dt``, plant time ``t_k = k dt`` from 0, one noise draw per
published sample from the same seeded generator.  Stamps are
``epoch + k dt_ns`` with ``epoch = 0`` in lockstep and the wall time at start
(rounded up to the dt grid) in realtime.

* lockstep: sample 0 goes out once enough subscribers are matched; then each
  ``pressure_command`` stamped exactly ``t_k`` steps the plant one sample and
  sample k+1 is published from that callback (event-driven, deterministic, as
  fast as the loop goes).  A command with any other stamp is counted in
  ``stale_commands`` and ignored.
* realtime: a thread ticks at the sample rate on absolute monotonic deadlines.
  At tick k the latest command received is held (zero-order hold; P0 before
  any), the plant steps and sample k is published.  ``late_commands`` counts
  samples whose answer was not in by the next tick (a deadline miss, whether
  or not the answer came later; it is counted once), ``missing_commands`` the
  subset never answered by the time a newer sample was answered or the trial
  ended.  A command older than the newest one received, or not on the grid,
  is stale.

Start it alone::

    python -m pm_sim_node.sim_node --ros-args \\
        --params-file src/pm_description/config/paper_case1.yaml -p clock_mode:=realtime
"""

from __future__ import annotations

import math
import sys
import threading
import time
from array import array
from collections import deque
from typing import Any, Callable

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.serialization import deserialize_message

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from pm_description.interface import (CLOCK, JOINT_NAME, PA_PER_KPA,
                                      PRESSURE, PRESSURE_COMMAND, PRESSURE_FRAME,
                                      REFERENCE_TRAJECTORY, SIM_STATUS, STATE,
                                      command_to_pressure,
                                      LOOP_CONSUMER_QOS, sample_period_ns)
from pm_ros_common.cdr import CdrTemplate, find_double, read_fluid_pressure
from pm_description.plant import PlantSimulator
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, declare_scenario
from pm_ros_common.qos import msg_type, qos_profile
from pm_ros_common.serialization import serialize_exact
from pm_ros_common.stamps import set_stamp, stamp_ns
from pm_description.scenario import SIM_NODE, ScenarioError
from pm_description.trajectory import TrajectoryError
from .plant_side import declare_plant_start, trial_end

__all__ = ["PmSimNode", "main", "CLOCK_MODES"]

CLOCK_MODES = ("lockstep", "realtime")
_START_POLL_S = 0.02       # wall period of the start-up subscriber poll
_STATUS_PERIOD_S = 1.0     # sim_status period (wall)
_RESEND_AFTER_S = 1.0      # lockstep: a stall this long + a new controller -> resend the sample
_MARKER = 1.0e300          # a value no template field holds: finds the offsets to patch
# realtime: the loop sleeps right up to each deadline (parameter realtime.spin_window =
# 0): a thread spinning on sleep(0) keeps retaking the GIL, and the command callback
# waiting for it then waits up to the 5 ms switch interval (docs/performance.md measures
# a 200 us spin against none).  The loop thread's timer slack is set to 1 us instead.
_TIMER_SLACK_NS = 1_000


def _set_thread_timer_slack(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread (Linux); False where unavailable."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0  # 29 = PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


_NO_WINDOW = -(1 << 62)     # loop statistics from the first sample until t0 is known
_SENT_RING = 4096           # send times kept for the state-to-command latency (samples)


class DurationHistogram:
    """Counts of durations (ns) in fixed bins, preallocated: no allocation per sample.

    1 us bins up to 2 ms, then 100 us bins up to 102 ms; longer durations go
    into the last bin, and the exact maximum is kept.  A percentile is the
    upper edge of the bin holding it (it errs high by less than one bin).  A
    summary scans at most the occupied bins once (a few tens of microseconds).
    """

    FINE_NS = 1_000
    FINE_BINS = 2_000
    COARSE_NS = 100_000
    BINS = 3_000

    __slots__ = ("counts", "count", "max_ns", "_top", "_zeros")

    def __init__(self) -> None:
        self.counts = array("q", bytes(8 * self.BINS))
        self._zeros = array("q", bytes(8 * self.BINS))
        self.count = 0
        self.max_ns = 0
        self._top = 0

    def add(self, ns: int) -> None:
        if ns < 2_000_000:
            i = ns // 1_000 if ns > 0 else 0
        else:
            i = 2_000 + (ns - 2_000_000) // 100_000
            if i >= 3_000:
                i = 2_999
        self.counts[i] += 1
        self.count += 1
        if i > self._top:
            self._top = i
        if ns > self.max_ns:
            self.max_ns = ns

    def reset(self) -> None:
        self.counts[:] = self._zeros
        self.count = 0
        self.max_ns = 0
        self._top = 0

    def _upper_edge_ns(self, i: int) -> int:
        if i < self.FINE_BINS:
            return (i + 1) * self.FINE_NS
        return self.FINE_BINS * self.FINE_NS + (i - self.FINE_BINS + 1) * self.COARSE_NS

    def percentiles_ns(self, *fractions: float) -> list[int]:
        """The durations below which each fraction of the samples lie (0 if empty)."""
        if self.count == 0:
            return [0 for _ in fractions]
        cumulative = np.cumsum(np.frombuffer(self.counts, dtype=np.int64)[:self._top + 1])
        out = []
        for fraction in fractions:
            rank = max(1, math.ceil(fraction * self.count))
            i = int(np.searchsorted(cumulative, rank))
            out.append(min(self._upper_edge_ns(i), self.max_ns))
        return out

    def summary_us(self) -> tuple[float, float, float]:
        """(p50, p99, max) in microseconds."""
        p50, p99 = self.percentiles_ns(0.5, 0.99)
        return (p50 / 1e3, p99 / 1e3, self.max_ns / 1e3)


class PmSimNode(Node):
    """The plant simulator node ``pm_sim`` (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(SIM_NODE)
        try:
            scenario = declare_scenario(self, SIM_NODE)
            start = declare_plant_start(self, SIM_NODE)
            mode = declare_extra(self, "clock_mode", "lockstep",
                                 "lockstep: step on each command, publish /clock; realtime: "
                                 "1 kHz wall-clock loop with zero-order hold (one of: "
                                 + ", ".join(CLOCK_MODES) + ")")
            stall_warning = declare_extra(
                self, "lockstep.stall_warning", 5.0,
                "wall seconds without the awaited command before a warning (once per stall) [s]")
            spin_us = declare_extra(
                self, "realtime.spin_window", 0.0,
                "realtime: busy-wait (sleep(0)) this long before each tick instead of sleeping "
                "up to it; 0 = sleep (default; a spin starves the command callback of the GIL) "
                "[us]")
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ScenarioError(f"{SIM_NODE}: {exc}") from None
        if mode not in CLOCK_MODES:
            raise ScenarioError(f"{SIM_NODE}: clock_mode = {mode!r} must be one of "
                                + ", ".join(CLOCK_MODES))
        if not stall_warning > 0.0:
            raise ScenarioError(f"{SIM_NODE}: lockstep.stall_warning = {stall_warning!r} s "
                                "must be > 0")
        try:
            reference = scenario.reference()
            dt_ns = sample_period_ns(scenario.sample_rate)
        except (TrajectoryError, ValueError) as exc:
            raise ScenarioError(f"{SIM_NODE}: {exc}") from None
        plant = scenario.plant()
        x1_0, x2_0 = scenario.initial_state(reference)
        noise = scenario.noise()

        self._realtime = mode == "realtime"
        self._mode = mode
        self._start = start
        self._min_subscribers = start.min_subscribers
        self._iterations = start.iterations
        self._dt_ns = dt_ns
        self._p0_kpa = scenario.nominal_pressure / PA_PER_KPA
        self._p0_pa = scenario.nominal_pressure
        self._valve = scenario.valve().applied_command  # range clip + Pa -> kPa
        # The offline run's plant: dt = reference.dt, t_k = k dt from 0.
        self._sim = PlantSimulator(plant, reference.dt, x1_0, x2_0, substeps=scenario.substeps)
        self._noise: Callable[[], tuple[float, float]] = noise.source()

        # Sample bookkeeping.  k = index of the last published sample (-1: none yet).
        self._epoch_ns = 0
        self._k = -1
        self._await_ns: int | None = None      # lockstep: stamp a command must carry
        self._t_end_ns: int | None = None
        self._held_pa = self._p0_pa
        self._started = False
        self._complete = False
        self._commands_received = 0
        self._stale_commands = 0
        self._late_commands = 0
        self._samples_before_first_command = 0
        self._missing_commands = 0
        self._tick_overruns = 0
        # Loop statistics (preallocated): state-to-command latency (the state's publish to
        # its command's callback, both in this process), tick lateness after the deadline
        # and |tick period - dt| (realtime).  Counted for samples stamped at or after
        # t0 (the learning iterations: the lead-in and the take-over excluded) once the
        # reference is known, from the first sample until then.
        self._stats_from_ns = _NO_WINDOW
        self._rate_from_k = -1            # lockstep: sample index where iteration 2 starts
        self._rate_mark_ns = 0            # and its send time
        self._sent_ns = array("q", bytes(8 * _SENT_RING))
        self._latency = DurationHistogram()
        self._tick_late = DurationHistogram()
        self._period_jitter = DurationHistogram()
        self._late_in_window = 0
        # realtime: written by the command callback only (one tuple assignment) ...
        self._latest: tuple[float, int] = (0.0, -1)     # (u kPa, answered sample index)
        self._arrivals: deque[int] = deque()            # accepted answer indices, in order
        # ... and by the loop thread only.
        self._last_answered = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._status_lock = threading.Lock()

        # The per-sample messages as CDR templates patched in place (pm_ros_common.cdr:
        # rclpy's conversion was most of a publish); the contract's types, byte for byte.
        js_type = msg_type(STATE)
        state = js_type()
        state.name = [JOINT_NAME]
        state.position = array("d", [_MARKER])
        state.velocity = array("d", [_MARKER * 1.1])
        data = serialize_exact(state)
        self._state_cdr = CdrTemplate(data, [find_double(data, _MARKER),
                                             find_double(data, _MARKER * 1.1)])
        pressure = msg_type(PRESSURE)()
        pressure.header.frame_id = PRESSURE_FRAME
        pressure.fluid_pressure = _MARKER
        pressure.variance = 0.0
        data = serialize_exact(pressure)
        self._pressure_cdr = CdrTemplate(data, [find_double(data, _MARKER)])
        self._clock_cdr = CdrTemplate(serialize_exact(msg_type(CLOCK)()), [])
        self._command_type = msg_type(PRESSURE_COMMAND)
        self._sent = (b"", b"", b"")      # the last sample's (clock, pressure, state) bytes

        self._state_pub = self.create_publisher(js_type, STATE.name, qos_profile(STATE))
        self._pressure_pub = self.create_publisher(msg_type(PRESSURE), PRESSURE.name,
                                                   qos_profile(PRESSURE))
        self._clock_pub = (None if self._realtime else
                           self.create_publisher(msg_type(CLOCK), CLOCK.name, qos_profile(CLOCK)))
        self._status_pub = self.create_publisher(DiagnosticArray, SIM_STATUS.name,
                                                 qos_profile(SIM_STATUS))
        self._publish_state = self._state_pub.publish
        self._publish_pressure = self._pressure_pub.publish
        self._publish_clock = None if self._clock_pub is None else self._clock_pub.publish

        self._command_sub = self.create_subscription(
            msg_type(PRESSURE_COMMAND), PRESSURE_COMMAND.name,
            self._on_command_realtime if self._realtime else self._on_command_lockstep,
            # realtime: the newest command only (zero-order hold); lockstep: one valid
            # command is in flight, and a deeper queue lets stale ones be counted.
            qos_profile(LOOP_CONSUMER_QOS if self._realtime else PRESSURE_COMMAND), raw=True)
        self.create_subscription(msg_type(REFERENCE_TRAJECTORY), REFERENCE_TRAJECTORY.name,
                                 self._on_reference_trajectory, qos_profile(REFERENCE_TRAJECTORY))

        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self._wall = wall
        self._start_timer = self.create_timer(_START_POLL_S, self._try_start, clock=wall)
        self._status_timer = self.create_timer(_STATUS_PERIOD_S, self._publish_status, clock=wall)
        self._stall_s = float(stall_warning)
        if not 0.0 <= spin_us < 1e6 * dt_ns * 1e-9:
            raise ScenarioError(f"{SIM_NODE}: realtime.spin_window = {spin_us!r} us must be in "
                                f"[0, dt)")
        self._spin_window_ns = int(round(spin_us * 1000.0))
        self._stall_k = -2
        self._stall_since = time.monotonic()
        self._stall_warned = False
        self._command_publishers_seen = 0
        self._resend_pending = False
        if not self._realtime:
            self._stall_timer = self.create_timer(min(0.1, self._stall_s / 5.0),
                                                  self._check_stall, clock=wall)

        self.get_logger().info(
            f"clock_mode {mode}; plant '{plant.name}' (substeps {scenario.substeps}); "
            f"x(0) = ({x1_0:.9g} m, {x2_0:.9g} m/s) [{scenario.get('initial_state.mode')}]; "
            f"dt = {dt_ns} ns; noise std ({noise.position_std:g} m, {noise.velocity_std:g} m/s, "
            f"seed {noise.seed}); waiting for {self._min_subscribers} subscriber(s) on "
            f"{STATE.name}; trial.iterations = {self._iterations or 'forever'}")

    # --- start-up --------------------------------------------------------------------

    def _try_start(self) -> None:
        """Poll (20 ms wall) until ``start.min_subscribers`` are matched, then sample 0."""
        if not self._start.gate_open(self._state_pub, self._pressure_pub, self._command_sub):
            return
        self._start_timer.cancel()
        self._started = True
        if self._realtime:
            # CPython's default GIL switch interval (5 ms) is kept: measured with
            # bench-style tick loops, 100 us made ticks far later (p99 68 ms vs 1.1 ms).
            ros_now = self.get_clock().now().nanoseconds
            mono_now = time.monotonic_ns()
            dt = self._dt_ns
            epoch = -(-ros_now // dt) * dt + dt   # next grid point, at least one dt ahead
            self._epoch_ns = epoch
            self._thread = threading.Thread(target=self._realtime_loop,
                                            args=(mono_now + (epoch - ros_now),),
                                            name="pm_sim_realtime", daemon=True)
            self._thread.start()
        else:
            self._publish_sample(0)

    # --- one sample ------------------------------------------------------------------

    def _publish_sample(self, k: int) -> None:
        """Publish sample k: /clock (lockstep), pressure, then the measured state."""
        t = self._epoch_ns + k * self._dt_ns
        # /clock and pressure are published only when matched: a volatile topic's sample
        # reaches no one while no reader is matched, so skipping it then changes nothing
        # seen, and saves its write (the counts are one cheap C call).
        clock = b""
        if self._publish_clock is not None and self._clock_pub.get_subscription_count():
            clock = self._clock_cdr.pack(t, ())
            self._publish_clock(clock)
        n1, n2 = self._noise()
        sim = self._sim
        state = self._state_cdr.pack(t, (sim.x1 + n1, sim.x2 + n2))
        self._k = k            # before the state goes out: its answer may come at once
        self._await_ns = t
        pressure = b""
        if self._pressure_pub.get_subscription_count():
            pressure = self._pressure_cdr.pack1(t, self._held_pa)
            self._publish_pressure(pressure)
        self._sent = (clock, pressure, state)
        sent = self._sent_ns[k % _SENT_RING] = time.monotonic_ns()
        if k == self._rate_from_k:
            self._rate_mark_ns = sent
        self._publish_state(state)

    def _at_end(self, k: int) -> bool:
        """True when sample k's stamp reaches the trial end."""
        t_end = self._t_end_ns
        return t_end is not None and self._epoch_ns + k * self._dt_ns >= t_end

    # --- lockstep --------------------------------------------------------------------

    def _command(self, data: bytes) -> tuple[int, float]:
        """``(stamp_ns, pressure_pa)`` of a ``pressure_command`` as it came over the wire."""
        fast = read_fluid_pressure(data)
        if fast is not None:
            return fast
        msg = deserialize_message(data, self._command_type)
        return stamp_ns(msg.header.stamp), msg.fluid_pressure

    def _on_command_lockstep(self, data: bytes) -> None:
        """A command for the awaited stamp steps the plant and publishes the next sample."""
        self._commands_received += 1
        stamp, pressure_pa = self._command(data)
        if stamp != self._await_ns:
            self._stale_commands += 1
            return
        if self._await_ns >= self._stats_from_ns:
            self._latency.add(time.monotonic_ns() - self._sent_ns[self._k % _SENT_RING])
        u = self._valve(pressure_pa)
        self._held_pa = command_to_pressure(u, self._p0_kpa)
        self._sim.step(u)
        k = self._k + 1
        if self._at_end(k):
            self._finish(k)
            return
        self._publish_sample(k)

    def _check_stall(self) -> None:
        """Warn once per stall when the awaited command does not come (wall timer); resend
        the awaited sample when a new controller appears during a stall (a restart after a
        crash: the sample went out before it subscribed)."""
        now = time.monotonic()
        publishers = self._command_sub.get_publisher_count()
        stalled = self._started and not self._complete and self._k > 0 \
            and self._k == self._stall_k
        if publishers > self._command_publishers_seen and stalled:
            self._resend_pending = True     # a controller appeared while this sample waits
        # A restart takes seconds; a stall of 1 s past sample 0 with a new publisher is
        # one, not discovery finishing late (two hosts) -- a resend there would record a
        # sample twice.
        if self._resend_pending and stalled and now - self._stall_since >= _RESEND_AFTER_S:
            self._resend_pending = False
            self.get_logger().info(f"a new {PRESSURE_COMMAND.name} publisher during a stall: "
                                   f"resending sample {self._k} (stamp {self._await_ns} ns)")
            clock, pressure, state = self._sent
            if clock:
                self._publish_clock(clock)
            if pressure:
                self._publish_pressure(pressure)
            self._publish_state(state)
        if not stalled:
            self._resend_pending = False
        self._command_publishers_seen = publishers
        if self._k != self._stall_k:
            self._stall_k = self._k
            self._stall_since = now
            self._stall_warned = False
            return
        if self._complete or self._stall_warned or now - self._stall_since < self._stall_s:
            return
        self._stall_warned = True
        if not self._started:
            self.get_logger().warn(
                f"still waiting for {self._min_subscribers} subscriber(s) on {STATE.name} "
                f"after {now - self._stall_since:.1f} s (have "
                f"{self._state_pub.get_subscription_count()})")
        else:
            self.get_logger().warn(
                f"no {PRESSURE_COMMAND.name} for sample {self._k} (stamp {self._await_ns} ns) "
                f"for {now - self._stall_since:.1f} s; {self._stale_commands} stale so far")

    # --- realtime --------------------------------------------------------------------

    def _on_command_realtime(self, data: bytes) -> None:
        """Store the newest command as ``(u, sample index)``; older or off-grid: stale.

        A command for the sample answered last replaces that answer (the controller's
        watchdog and faults re-command the safe pressure so); it is no new arrival."""
        self._commands_received += 1
        stamp, pressure_pa = self._command(data)
        j, rem = divmod(stamp - self._epoch_ns, self._dt_ns)
        latest = self._latest[1]
        if rem or not latest <= j <= self._k:
            self._stale_commands += 1
            return
        if j == latest:
            self._latest = (self._valve(pressure_pa), j)
            return
        if stamp >= self._stats_from_ns and self._k - j < _SENT_RING:
            self._latency.add(time.monotonic_ns() - self._sent_ns[j % _SENT_RING])
        self._latest = (self._valve(pressure_pa), j)
        self._arrivals.append(j)

    def _account_arrivals(self) -> None:
        """Loop thread: gaps in the answered samples are missing commands."""
        arrivals = self._arrivals
        last = self._last_answered
        while arrivals:
            j = arrivals.popleft()
            if j > last + 1:
                self._missing_commands += j - last - 1
            last = j
        self._last_answered = last

    def _realtime_loop(self, start_ns: int) -> None:
        """Tick at ``start + k dt`` (monotonic): hold the latest command, step, publish k."""
        try:
            self._run_realtime(start_ns)
        except Exception as exc:  # noqa: BLE001 - a shut-down context ends the loop quietly
            if rclpy.ok(context=self.context) and not self._stop.is_set():
                self.get_logger().error(f"realtime loop stopped: {exc!r}")

    def _run_realtime(self, start_ns: int) -> None:
        dt = self._dt_ns
        stop = self._stop
        monotonic_ns = time.monotonic_ns
        sleep = time.sleep
        sim_step = self._sim.step
        sim_hold = self._sim.hold
        p0_kpa = self._p0_kpa
        window = self._spin_window_ns
        _set_thread_timer_slack(_TIMER_SLACK_NS)
        add_late = self._tick_late.add
        add_jitter = self._period_jitter.add
        epoch = self._epoch_ns
        previous_tick = 0
        k = 0
        while not stop.is_set():
            deadline = start_ns + k * dt
            remaining = deadline - monotonic_ns()
            if remaining > window:
                sleep((remaining - window) * 1e-9)
            while monotonic_ns() < deadline:
                sleep(0)          # (only with a spin window) releases the GIL while spinning
            tick = monotonic_ns()
            if tick - deadline > dt:
                self._tick_overruns += 1
            in_window = epoch + (k - 1) * dt >= self._stats_from_ns
            if in_window:
                add_late(tick - deadline)
                if k > 0:
                    add_jitter(abs(tick - previous_tick - dt))
            previous_tick = tick
            if k > 0:
                u, j = self._latest
                if j != k - 1:
                    self._late_commands += 1
                    if in_window:
                        self._late_in_window += 1
                if self._arrivals:
                    self._account_arrivals()
                if j >= 0:
                    self._held_pa = command_to_pressure(u, p0_kpa)
                    sim_step(u)
                else:
                    # Until the controller takes over, the plant waits where it started
                    # (as a rig waits at its initial state): time runs, nothing moves.
                    sim_hold()
                    self._samples_before_first_command += 1
                if self._at_end(k):
                    self._finish(k)
                    return
            self._publish_sample(k)
            k += 1

    def _count_trailing_missing(self) -> None:
        """Samples published but never answered when the run ends are missing."""
        if self._realtime and self._started:
            self._account_arrivals()
            unanswered = self._k - self._last_answered
            if unanswered > 0:
                self._missing_commands += unanswered
                self._last_answered = self._k

    # --- end, status, close ----------------------------------------------------------

    def _finish(self, k: int) -> None:
        """The trial end: sample k would be at t_end; publish nothing more."""
        self._complete = True
        self._await_ns = None
        self._count_trailing_missing()
        self.get_logger().info(
            f"trial complete after {k} samples (last stamp {self._epoch_ns + (k - 1) * self._dt_ns}"
            f" ns, t_end {self._t_end_ns} ns); late {self._late_commands}, missing "
            f"{self._missing_commands}, stale {self._stale_commands}; "
            + ", ".join(f"{key} {value}" for key, value in self._loop_statistics()))
        self._publish_status()

    def _on_reference_trajectory(self, msg: Any) -> None:
        """Learn t0 and T from the latched trajectory: the trial ends at t0 + iterations T."""
        got = trial_end(self, msg, self._dt_ns, self._iterations)
        if got is None:
            return
        t0_ns, samples, t_end = got
        if self._stats_from_ns != t0_ns:
            self._stats_from_ns = t0_ns
            self._late_in_window = 0
            for histogram in (self._latency, self._tick_late, self._period_jitter):
                histogram.reset()
        self._rate_from_k = (t0_ns - self._epoch_ns) // self._dt_ns + samples
        if t_end is not None:
            self._t_end_ns = t_end

    def _status_message(self) -> DiagnosticArray:
        late, missing = self._late_commands, self._missing_commands
        published = self._k + 1
        status = DiagnosticStatus()
        status.name = SIM_NODE
        status.hardware_id = SIM_NODE
        status.level = DiagnosticStatus.WARN if late or missing else DiagnosticStatus.OK
        if self._complete:
            status.message = "trial complete"
        elif not self._started:
            status.message = (f"waiting for {self._min_subscribers} subscriber(s) on "
                              f"{STATE.name}")
        else:
            status.message = "running"
        values = (("clock_mode", self._mode), ("samples_published", published),
                  ("commands_received", self._commands_received),
                  ("stale_commands", self._stale_commands), ("late_commands", late),
                  ("missing_commands", missing), ("sim_time", repr(self._sim.t)),
                  ("trial_complete", "true" if self._complete else "false"),
                  ("tick_overruns", self._tick_overruns),
                  ("samples_before_first_command", self._samples_before_first_command))
        values += self._loop_statistics()
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values]
        array_msg = DiagnosticArray()
        array_msg.header.stamp = self._wall_stamp()
        array_msg.status = [status]
        return array_msg

    def _loop_statistics(self) -> tuple[tuple[str, Any], ...]:
        """sim_status values of the loop statistics (microseconds; see ``__init__``)."""
        p50, p99, peak = self._latency.summary_us()
        values: tuple[tuple[str, Any], ...] = (
            ("stats_window", "from t0" if self._stats_from_ns != _NO_WINDOW else "from start"),
            ("latency_samples", self._latency.count), ("latency_p50_us", f"{p50:.0f}"),
            ("latency_p99_us", f"{p99:.0f}"), ("latency_max_us", f"{peak:.0f}"))
        span = self._k - self._rate_from_k
        if not self._realtime and self._rate_mark_ns and span > 0:
            # The loop's own rate from the start of learning iteration 2 (start-up, the
            # lead-in and iteration 1 excluded), from the send times it keeps anyway.
            elapsed = self._sent_ns[self._k % _SENT_RING] - self._rate_mark_ns
            if elapsed > 0:
                values += (("loop_samples", span),
                           ("loop_samples_per_s", f"{span * 1e9 / elapsed:.0f}"))
        if self._realtime:
            l50, l99, lmax = self._tick_late.summary_us()
            _j50, j99, jmax = self._period_jitter.summary_us()
            values += (("tick_late_p50_us", f"{l50:.0f}"), ("tick_late_p99_us", f"{l99:.0f}"),
                       ("tick_late_max_us", f"{lmax:.0f}"),
                       ("period_jitter_p99_us", f"{j99:.0f}"),
                       ("period_jitter_max_us", f"{jmax:.0f}"),
                       ("late_commands_in_window", self._late_in_window))
        return values

    def _wall_stamp(self) -> Any:
        stamp = Time()
        set_stamp(stamp, self.get_clock().now().nanoseconds if self._realtime
                  else self._epoch_ns + max(self._k, 0) * self._dt_ns)
        return stamp

    def _publish_status(self) -> None:
        """Publish ``sim_status`` (timer thread or loop thread; serialized)."""
        with self._status_lock:
            self._status_pub.publish(self._status_message())

    def close(self) -> None:
        """Stop the realtime loop (join) and publish a final ``sim_status``."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if not self._complete:
            self._count_trailing_missing()
        if self._started:
            print("[pm_sim] loop statistics at close: "
                  + ", ".join(f"{key} {value}" for key, value in self._loop_statistics()),
                  file=sys.stderr, flush=True)
        if rclpy.ok(context=self.context):
            try:
                self._publish_status()
            except Exception:  # noqa: BLE001 - shutting down; the status is best effort
                pass


def main(args: list[str] | None = None) -> None:
    """``python -m pm_sim_node.sim_node --ros-args ...``"""
    sys.exit(run_node(PmSimNode, args))


if __name__ == "__main__":
    main()
