"""The plant side of the loop, shared by ``pm_sim`` and ``pm_rig_driver`` (pure: no rclpy).

What a plant must do (:mod:`pm_description.interface`, "What a plant must do")
as plain bookkeeping: the nodes pass in stamps (ns), monotonic times (ns) and
command pressures (Pa), and publish what this module decides.  Nothing here
reads a clock.

* :class:`PlantStart` -- the start gate (matched readers/writers before sample 0)
  and the trial length (``start.*``, ``trial.iterations``).
* :func:`trial_end` -- ``t_end = t0 + iterations N dt`` from ``reference_trajectory``.
* :class:`LockstepLoop` -- the simulator stepping on each answer: a command
  stamped exactly ``t_k`` (the awaited stamp) advances the plant to sample k+1,
  any other stamp is stale; a stall is warned about once, and the awaited sample
  is sent again when a new controller appears during it; the loop's own rate
  from the start of learning iteration 2 (``loop_samples_per_s``).
* :class:`RealtimeLoop` -- a plant on a clock (the simulator's tick thread or
  the rig's board): the newest command is held (zero-order hold);
  ``late_commands`` counts samples not answered by the time the next one is
  due, ``missing_commands`` the published samples never answered by the time a
  newer one was (or the trial ended); a command older than the newest one
  received, or off the grid, is stale.  The simulator's ticks add their
  lateness after the deadline, ``|period - dt|`` and the overruns.

Loop statistics (preallocated, nothing allocated per sample): the
state-to-command latency (a state's send to its command's arrival), the tick
lateness and period jitter (realtime), counted for the samples stamped at or
after t0 once the reference is known (``stats_window``), from the first sample
until then.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np

from pm_description.interface import LEVEL_OK as OK
from pm_description.interface import LEVEL_WARN as WARN
from pm_description.interface import (PLANT_FAULT_LEVEL, PRESSURE_COMMAND, REFERENCE_TRAJECTORY,
                                      STATE)
from pm_description.scenario import ScenarioError
from pm_description.trajectory import TrajectoryError
from pm_ros_common.reference_codec import check_reference

__all__ = ["CLOCK_MODES", "DurationHistogram", "PlantStart", "TrialEnd", "TrialEndError",
           "trial_end", "judge_reference", "check_sim_settings", "PlantLoop", "LockstepLoop",
           "RealtimeLoop"]

CLOCK_MODES = ("lockstep", "realtime")
SENT_RING = 4096                     # send times kept for the state-to-command latency
RESEND_AFTER_NS = 1_000_000_000      # lockstep: a stall this long + a new controller: resend
_NO_WINDOW = -(1 << 62)              # loop statistics from the first sample until t0 is known


def check_sim_settings(node_name: str, mode: str, stall_warning_s: float, spin_window_us: float,
                       dt_ns: int, command_timeout_s: float = 0.0) -> None:
    """Refuse a clock mode, stall warning, spin window or command timeout pm_sim cannot run."""
    if not 0.0 <= command_timeout_s < float("inf"):
        raise ScenarioError(f"{node_name}: realtime.command_timeout = {command_timeout_s!r} s "
                            "must be >= 0 (0 = none)")
    if mode not in CLOCK_MODES:
        raise ScenarioError(f"{node_name}: clock_mode = {mode!r} must be one of "
                            + ", ".join(CLOCK_MODES))
    if not stall_warning_s > 0.0:
        raise ScenarioError(f"{node_name}: lockstep.stall_warning = {stall_warning_s!r} s "
                            "must be > 0")
    if not 0.0 <= spin_window_us < dt_ns * 1e-3:
        raise ScenarioError(f"{node_name}: realtime.spin_window = {spin_window_us!r} us must "
                            "be in [0, dt)")


class DurationHistogram:
    """Count durations (ns) in fixed bins, preallocated: no allocation per sample.

    1 us bins up to 2 ms, then 100 us bins up to 102 ms; longer durations go
    into the last bin, and the exact maximum is kept.  A percentile is the
    upper edge of the bin holding it (it errs high by less than one bin) and
    never more than the maximum.  A summary scans at most the occupied bins
    once (a few tens of microseconds).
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
        """Count one duration (negative ones in the first bin)."""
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
        """Forget every duration counted (no allocation)."""
        self.counts[:] = self._zeros
        self.count = 0
        self.max_ns = 0
        self._top = 0

    def _upper_edge_ns(self, i: int) -> int:
        if i < self.FINE_BINS:
            return (i + 1) * self.FINE_NS
        return self.FINE_BINS * self.FINE_NS + (i - self.FINE_BINS + 1) * self.COARSE_NS

    def percentiles_ns(self, *fractions: float) -> list[int]:
        """Return the durations below which each fraction of the samples lie (0 if empty)."""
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
        """Return (p50, p99, max) in microseconds."""
        p50, p99 = self.percentiles_ns(0.5, 0.99)
        return (p50 / 1e3, p99 / 1e3, self.max_ns / 1e3)


# --- start gate and trial end ----------------------------------------------------------

START_PARAMETERS = ("start.min_subscribers", "start.min_pressure_subscribers",
                    "start.min_command_publishers", "trial.iterations")


@dataclass(frozen=True)
class PlantStart:
    """The start gate (matched readers/writers before sample 0) and the trial length."""

    min_subscribers: int           # on joint_states
    min_pressure_subscribers: int  # on pressure (the recorder)
    min_command_publishers: int    # on pressure_command (the controller)
    iterations: int                # 0 = forever

    @classmethod
    def checked(cls, node_name: str, values: Iterable[Any]) -> "PlantStart":
        """Return the settings of :data:`START_PARAMETERS` in order; refuse negative ones."""
        values = tuple(values)
        for name, value in zip(START_PARAMETERS, values):
            if value < 0:
                raise ScenarioError(f"{node_name}: {name} = {value} must be >= 0"
                                    + (" (0 = run forever)" if name == "trial.iterations"
                                       else ""))
        return cls(*(int(v) for v in values))

    def gate_open(self, state_subscribers: int, pressure_subscribers: int,
                  command_publishers: int) -> bool:
        """Return True when enough readers and writers are matched for sample 0."""
        return (state_subscribers >= self.min_subscribers
                and pressure_subscribers >= self.min_pressure_subscribers
                and command_publishers >= self.min_command_publishers)

    def waiting_text(self) -> str:
        """Return the status message while the gate is shut."""
        return f"waiting for {self.min_subscribers} subscriber(s) on {STATE.name}"


class TrialEndError(ValueError):
    """A ``reference_trajectory`` this plant cannot use (another sample period)."""


@dataclass(frozen=True)
class TrialEnd:
    """What ``reference_trajectory`` tells a plant: t0, N and the trial end (None: never)."""

    t0_ns: int
    samples: int
    t_end_ns: int | None

    def describe(self, iterations: int) -> str:
        """Return the log line announcing the trial end."""
        return (f"{REFERENCE_TRAJECTORY.name}: t0 = {self.t0_ns} ns, N = {self.samples}; the "
                f"trial ends at t_end = {self.t_end_ns} ns ({iterations} iterations)")


def trial_end(t0_ns: int, samples: int, reference_dt_ns: int, dt_ns: int,
              iterations: int) -> TrialEnd:
    """Return the trial end ``t_end = t0 + iterations N dt`` (None for iterations = 0).

    Raises :class:`TrialEndError` when the reference's sample period is not this plant's.
    """
    if reference_dt_ns != dt_ns:
        raise TrialEndError(f"its sample period {reference_dt_ns} ns differs from this "
                            f"plant's {dt_ns} ns")
    t_end = t0_ns + iterations * samples * dt_ns if iterations > 0 else None
    return TrialEnd(t0_ns, samples, t_end)


def judge_reference(decoded: tuple[Any, Any, int, int] | str, loop: "PlantLoop", dt_ns: int,
                    iterations: int, position_limit: float, velocity_limit: float,
                    ros_now_ns: int) -> TrialEnd:
    """Return the trial end of a decoded ``reference_trajectory``, or raise TrialEndError.

    ``decoded`` is the codec's result or why the bytes do not decode.  Refused
    (:func:`pm_ros_common.reference_codec.check_reference`): another sample
    period, a point at or past the constraints, a start ahead of this plant's
    clock (:meth:`PlantLoop.clock_ns`); and a reference other than the one the
    trial already has (the first valid one is kept).
    """
    if isinstance(decoded, str):
        raise TrialEndError(decoded)
    lead, reference, t0_ns, msg_dt_ns = decoded
    try:
        check_reference(lead, reference, t0_ns, msg_dt_ns, dt_ns, position_limit,
                        velocity_limit, loop.clock_ns(ros_now_ns))
    except TrajectoryError as exc:
        raise TrialEndError(str(exc)) from None
    end = trial_end(t0_ns, reference.samples, msg_dt_ns, dt_ns, iterations)
    known = loop.reference
    if known is not None and known != (end.t0_ns, end.samples):
        raise TrialEndError(f"it (t0 = {end.t0_ns} ns, N = {end.samples}) differs from the "
                            f"trial's (t0 = {known[0]} ns, N = {known[1]}): the first is kept")
    return end


# --- the loop ----------------------------------------------------------------------------

class PlantLoop:
    """What both clock modes keep: sample index, trial end, counts and loop statistics.

    ``k`` is the index of the last published sample (-1: none yet); sample k is
    stamped ``epoch_ns + k dt_ns``.  ``applied`` turns a command's pressure (Pa)
    into what the plant holds (the simulator: the valve's u in kPa).
    """

    mode = ""

    def __init__(self, dt_ns: int, applied: Callable[[float], float]) -> None:
        self.dt_ns = dt_ns
        self._applied = applied
        self.epoch_ns = 0
        self.k = -1
        self.started = False
        self.complete = False
        self.t_end_ns: int | None = None
        self.reference: tuple[int, int] | None = None   # the trial's (t0, N), once known
        self.references_refused = 0
        self.commands_received = 0
        self.stale_commands = 0
        self.malformed_commands = 0
        self.foreign_commands = 0       # arrived while more than one publisher was matched
        self.non_finite_commands = 0
        #: while more than one publisher is matched on pressure_command: the ERROR text
        self.commander_error = ""
        self.late_commands = 0
        self.tick_overruns = 0
        self.samples_before_first_command = 0
        self.stats_from_ns = _NO_WINDOW
        self._sent_ns = array("q", bytes(8 * SENT_RING))
        self.latency = DurationHistogram()

    def screen_command(self, pressure_pa: float, publishers: int) -> str:
        """Judge a decoded command; return '' to obey it, else why it is refused (counted).

        One commander: with more than one publisher matched on ``pressure_command``
        no command can be trusted (rclpy 7.1 gives no publisher id per message), so
        every one is refused (``'foreign'``) until one publisher is left; a NaN or
        infinite pressure is refused (``'non_finite'``).  The caller applies the safe
        pressure instead of a refused command.  Called only off the usual path (see
        :meth:`needs_screening`).
        """
        if publishers > 1:
            self.foreign_commands += 1
            return "foreign"
        if not math.isfinite(pressure_pa):
            self.non_finite_commands += 1
            return "non_finite"
        return ""

    def needs_screening(self, pressure_pa: float, publishers: int) -> bool:
        """Return True unless the command is the usual one: one publisher, a finite value."""
        return publishers > 1 or self.commander_error != "" or not math.isfinite(pressure_pa)

    def on_malformed_command(self) -> bool:
        """Count a ``pressure_command`` that does not decode; return True for the first."""
        self.malformed_commands += 1
        return self.malformed_commands == 1

    def start(self, epoch_ns: int) -> None:
        """Open the gate: sample 0 is stamped ``epoch_ns``."""
        self.epoch_ns = epoch_ns
        self.started = True

    def at_end(self, k: int) -> bool:
        """Return True when sample k's stamp reaches the trial end."""
        t_end = self.t_end_ns
        return t_end is not None and self.epoch_ns + k * self.dt_ns >= t_end

    def publishing(self, k: int) -> int:
        """Make k the last published sample (before its state goes out); return its stamp."""
        self.k = k
        return self.epoch_ns + k * self.dt_ns

    def mark_sent(self, k: int, now_ns: int) -> None:
        """Record when sample k's state went out (the latency's start)."""
        self._sent_ns[k % SENT_RING] = now_ns

    def clock_ns(self, ros_now_ns: int) -> int:
        """Return this plant's clock: the last published stamp; before sample 0 ``ros_now_ns``.

        (The epoch of both modes is the start's ROS time on the grid.)
        """
        if self.k >= 0:
            return self.epoch_ns + self.k * self.dt_ns
        return ros_now_ns

    def set_trial_end(self, end: TrialEnd) -> None:
        """Take t0 and t_end; the statistics window starts at t0 (counted again from there)."""
        self.reference = (end.t0_ns, end.samples)
        if self.stats_from_ns != end.t0_ns:
            self.stats_from_ns = end.t0_ns
            self._reset_window()
        if end.t_end_ns is not None:
            self.t_end_ns = end.t_end_ns

    def _reset_window(self) -> None:
        self.latency.reset()

    def finish(self) -> None:
        """End the trial: nothing more is published."""
        self.complete = True

    def published(self) -> int:
        """Return the number of samples published."""
        return self.k + 1

    def missing_commands(self) -> int:
        return 0

    def freeze_missing(self) -> None:
        """Fix the missing count at the trial's end (realtime only: lockstep misses none)."""

    def status_level(self) -> int:
        """Return ERROR with a second commander; WARN for late, missing or refused commands."""
        if self.commander_error:
            return PLANT_FAULT_LEVEL
        return WARN if (self.late_commands or self.missing_commands()
                        or self.non_finite_commands) else OK

    def status_message(self, start: PlantStart) -> str:
        """Return the status message: a second commander, trial complete, waiting or running."""
        if self.commander_error:
            return self.commander_error
        if self.complete:
            return "trial complete"
        return "running" if self.started else start.waiting_text()

    def counts(self, sim_time: str) -> tuple[tuple[str, Any], ...]:
        """Return the ``sim_status`` counts every plant reports (the simulator and the rig)."""
        return (("clock_mode", self.mode), ("samples_published", self.published()),
                ("commands_received", self.commands_received),
                ("stale_commands", self.stale_commands),
                ("malformed_commands", self.malformed_commands),
                ("foreign_commands", self.foreign_commands),
                ("non_finite_commands", self.non_finite_commands),
                ("references_refused", self.references_refused),
                ("late_commands", self.late_commands),
                ("missing_commands", self.missing_commands()), ("sim_time", sim_time),
                ("trial_complete", "true" if self.complete else "false"),
                ("samples_before_first_command", self.samples_before_first_command))

    def status_values(self, sim_time: str) -> tuple[tuple[str, Any], ...]:
        """Return the simulator's ``sim_status`` key/value pairs (see the module docstring)."""
        return (self.counts(sim_time) + (("tick_overruns", self.tick_overruns),)
                + self.loop_statistics())

    def loop_statistics(self) -> tuple[tuple[str, Any], ...]:
        """Return the loop statistics of ``sim_status`` (microseconds)."""
        p50, p99, peak = self.latency.summary_us()
        return (("stats_window", "from t0" if self.stats_from_ns != _NO_WINDOW else "from start"),
                ("latency_samples", self.latency.count), ("latency_p50_us", f"{p50:.0f}"),
                ("latency_p99_us", f"{p99:.0f}"), ("latency_max_us", f"{peak:.0f}"))

    def statistics_text(self) -> str:
        """Return the loop statistics as one log line's tail."""
        return ", ".join(f"{key} {value}" for key, value in self.loop_statistics())

    def completion_text(self, k: int) -> str:
        """Return the log line of the trial end at sample k."""
        return (f"trial complete after {k} samples (last stamp "
                f"{self.epoch_ns + (k - 1) * self.dt_ns} ns, t_end {self.t_end_ns} ns); late "
                f"{self.late_commands}, missing {self.missing_commands()}, stale "
                f"{self.stale_commands}; " + self.statistics_text())


class LockstepLoop(PlantLoop):
    """The simulator stepping on each answer (see the module docstring)."""

    mode = "lockstep"

    def __init__(self, dt_ns: int, applied: Callable[[float], float], stall_warning_s: float
                 ) -> None:
        super().__init__(dt_ns, applied)
        self.await_ns: int | None = None    # the stamp a command must carry
        self._rate_from_k = -1              # the sample where learning iteration 2 starts
        self._rate_mark_ns = 0              # and its send time
        self._stall_ns = int(stall_warning_s * 1e9)
        self._stall_k = -2
        self._stall_since = 0
        self._resent_ns = 0
        self._stall_warned = False
        self._publishers_seen = 0
        self._resend_pending = False
        #: why check_stall asked for a resend (for the log line)
        self.resend_reason = ""

    def publishing(self, k: int) -> int:
        t = self.epoch_ns + k * self.dt_ns
        self.k = k
        self.await_ns = t
        return t

    def mark_sent(self, k: int, now_ns: int) -> None:
        self._sent_ns[k % SENT_RING] = now_ns
        if k == self._rate_from_k:
            self._rate_mark_ns = now_ns

    def on_command(self, stamp_ns: int, pressure_pa: float, now_ns: int) -> float | None:
        """Return what the plant holds for the answer to the awaited stamp; None: stale."""
        self.commands_received += 1
        if stamp_ns != self.await_ns:
            self.stale_commands += 1
            return None
        if stamp_ns >= self.stats_from_ns:
            self.latency.add(now_ns - self._sent_ns[self.k % SENT_RING])
        return self._applied(pressure_pa)

    def finish(self) -> None:
        self.complete = True
        self.await_ns = None

    def set_trial_end(self, end: TrialEnd) -> None:
        super().set_trial_end(end)
        self._rate_from_k = (end.t0_ns - self.epoch_ns) // self.dt_ns + end.samples

    def check_stall(self, now_ns: int, command_publishers: int) -> tuple[bool, float]:
        """Return (resend the awaited sample?, seconds to warn about a stall, or 0.0).

        Called by a wall timer.  A stall is warned about once.  A new controller
        during a stall of at least 1 s past sample 0 means a restart after a crash
        (the sample went out before it subscribed): resend.  Earlier, it is
        discovery finishing late (two hosts), and a resend would record a sample twice.
        A stall past sample 0 is resent, too, every ``lockstep.stall_warning`` while
        it lasts: the sample may have been lost in a flood on ``joint_states`` (the
        controller reads it keep-last 1), or its answer in one on ``pressure_command``
        (a lockstep controller answers the sample it answered last again).
        """
        k = self.k
        stalled = self.started and not self.complete and k > 0 and k == self._stall_k
        if command_publishers > self._publishers_seen and stalled:
            self._resend_pending = True
        resend = False
        if (self._resend_pending and stalled
                and now_ns - self._stall_since >= RESEND_AFTER_NS):
            self._resend_pending = False
            resend = True
            self.resend_reason = f"a new {PRESSURE_COMMAND.name} publisher during a stall"
        if not stalled:
            self._resend_pending = False
        self._publishers_seen = command_publishers
        if k != self._stall_k:
            self._stall_k = k
            self._stall_since = self._resent_ns = now_ns
            self._stall_warned = False
            return resend, 0.0
        if stalled and not resend and now_ns - self._resent_ns >= self._stall_ns:
            resend = True
            self._resent_ns = now_ns
            self.resend_reason = ("a stall as long as lockstep.stall_warning (the sample or "
                                  "its answer lost in a flood?)")
        if self.complete or self._stall_warned or now_ns - self._stall_since < self._stall_ns:
            return resend, 0.0
        self._stall_warned = True
        return resend, (now_ns - self._stall_since) / 1e9

    def stall_text(self, start: PlantStart, stalled_s: float, state_subscribers: int) -> str:
        """Return the stall warning (the gate still shut, or the awaited command missing)."""
        if not self.started:
            return (f"still waiting for {start.min_subscribers} subscriber(s) on {STATE.name} "
                    f"after {stalled_s:.1f} s (have {state_subscribers})")
        return (f"no {PRESSURE_COMMAND.name} for sample {self.k} (stamp {self.await_ns} ns) "
                f"for {stalled_s:.1f} s; {self.stale_commands} stale so far")

    def loop_statistics(self) -> tuple[tuple[str, Any], ...]:
        values = super().loop_statistics()
        span = self.k - self._rate_from_k
        if self._rate_mark_ns and span > 0:
            # The loop's own rate from the start of learning iteration 2 (start-up, the
            # lead-in and iteration 1 excluded), from the send times it keeps anyway.
            elapsed = self._sent_ns[self.k % SENT_RING] - self._rate_mark_ns
            if elapsed > 0:
                values += (("loop_samples", span),
                           ("loop_samples_per_s", f"{span * 1e9 / elapsed:.0f}"))
        return values


class RealtimeLoop(PlantLoop):
    """A plant on a clock: zero-order hold, late / missing / stale accounting.

    ``latest`` = ``(held value, answered sample index, samples answered)`` is
    written by the command callback only, in one assignment, and read by the
    clock's thread: it needs no lock.  ``latency = False`` (the rig: no send
    times are marked) leaves the latency histogram empty.
    """

    mode = "realtime"

    def __init__(self, dt_ns: int, applied: Callable[[float], float], latency: bool = True
                 ) -> None:
        super().__init__(dt_ns, applied)
        self.latest: tuple[float, int, int] = (0.0, -1, 0)
        self._measure_latency = latency
        self._lost: list[tuple[int, int]] = []   # (first k, count) of samples never published
        self.samples_lost = 0
        self._final_missing: int | None = None
        self.tick_late = DurationHistogram()
        self.period_jitter = DurationHistogram()
        self.late_in_window = 0
        self._previous_tick = 0
        self._timeout_ns = 0              # 0: hold the last answer for ever (the rig's board
        self._safe_value = 0.0            # has its own command timeout)
        self._timed_out = False
        self.command_timeouts = 0

    def set_command_timeout(self, timeout_ns: int, safe_value: float) -> None:
        """Hold ``safe_value`` once the newest answer is older than ``timeout_ns`` (0 = never).

        What the rig's board does (its 50 ms command timeout): a controller that
        stops answering leaves the valve at the safe pressure, not at its last command.
        """
        self._timeout_ns = timeout_ns
        self._safe_value = safe_value

    def on_command(self, stamp_ns: int, pressure_pa: float, now_ns: int) -> int:
        """Hold the newest command; return the sample it answers, or -1 (stale).

        A command for the sample answered last replaces that answer (the
        controller's watchdog and faults re-command the safe pressure so); it
        is no new answer.
        """
        self.commands_received += 1
        j, rem = divmod(stamp_ns - self.epoch_ns, self.dt_ns)
        _held, latest, answered = self.latest
        if rem or j < 0 or j < latest or j > self.k:
            self.stale_commands += 1
            return -1
        if j == latest:
            self.latest = (self._applied(pressure_pa), j, answered)
            return j
        if self._measure_latency and stamp_ns >= self.stats_from_ns and self.k - j < SENT_RING:
            self.latency.add(now_ns - self._sent_ns[j % SENT_RING])
        self.latest = (self._applied(pressure_pa), j, answered + 1)
        return j

    def answer_due(self) -> None:
        """Count a late command when the last sample is unanswered as the next one is due."""
        if self.k >= 0 and self.latest[1] != self.k:
            self.late_commands += 1

    def tick(self, k: int, deadline_ns: int, tick_ns: int) -> float | None:
        """Account the simulator's tick k; return the value to hold, or None (hold still).

        None for sample 0 and until the first answer (the plant waits where it
        started, as a rig at rest does).  Lateness after the deadline and
        ``|period - dt|`` are counted in the statistics window; a tick more than
        one period late is an overrun.
        """
        dt = self.dt_ns
        if tick_ns - deadline_ns > dt:
            self.tick_overruns += 1
        in_window = self.epoch_ns + (k - 1) * dt >= self.stats_from_ns
        if in_window:
            self.tick_late.add(tick_ns - deadline_ns)
            if k > 0:
                self.period_jitter.add(abs(tick_ns - self._previous_tick - dt))
        self._previous_tick = tick_ns
        if k == 0:
            return None
        latest = self.latest
        if latest[1] != self.k:
            self.late_commands += 1
            if in_window:
                self.late_in_window += 1
        if latest[1] < 0:
            self.samples_before_first_command += 1
            return None
        if self._timeout_ns and (k - latest[1]) * dt > self._timeout_ns:
            if not self._timed_out:
                self._timed_out = True
                self.command_timeouts += 1
            return self._safe_value
        self._timed_out = False
        return latest[0]

    def samples_lost_at(self, first: int, count: int) -> None:
        """Record ``count`` samples from ``first`` on that were never published."""
        self.samples_lost += count
        self._lost.append((first, count))

    def published_upto(self, j: int) -> int:
        """Return the number of samples published up to and including sample j."""
        return j + 1 - sum(n for first, n in self._lost if first <= j)

    def published(self) -> int:
        return self.published_upto(self.k) if self.k >= 0 else 0

    def missing_commands(self) -> int:
        """Return the published samples never answered so far.

        Those before the newest answer; once the trial ended, all of them (frozen then).
        """
        if self._final_missing is not None:
            return self._final_missing
        _held, latest, answered = self.latest
        if latest < 0:
            return 0
        return max(0, self.published_upto(latest) - answered)

    def freeze_missing(self) -> None:
        """Count every published sample not answered by now as missing, for good."""
        if self._final_missing is None and self.started:
            self._final_missing = max(0, self.published() - self.latest[2])

    def finish(self) -> None:
        self.freeze_missing()
        self.complete = True

    def _reset_window(self) -> None:
        self.late_in_window = 0
        for histogram in (self.latency, self.tick_late, self.period_jitter):
            histogram.reset()

    def loop_statistics(self) -> tuple[tuple[str, Any], ...]:
        l50, l99, lmax = self.tick_late.summary_us()
        _j50, j99, jmax = self.period_jitter.summary_us()
        return super().loop_statistics() + (
            ("tick_late_p50_us", f"{l50:.0f}"), ("tick_late_p99_us", f"{l99:.0f}"),
            ("tick_late_max_us", f"{lmax:.0f}"), ("period_jitter_p99_us", f"{j99:.0f}"),
            ("period_jitter_max_us", f"{jmax:.0f}"),
            ("late_commands_in_window", self.late_in_window),
            ("command_timeouts", self.command_timeouts))
