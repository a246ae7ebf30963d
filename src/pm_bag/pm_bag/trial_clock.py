"""The recorder's clock: the time at which a message is logged, on the trial's time base.

rosbag2 logs each message at its receive time on the recorder's clock (ROS time:
``/clock`` with ``use_sim_time``), never at a stamp the message carries.  A pm-ilc
trial has two time bases (pm_description.interface, "Timing"):

* lockstep: sample time, which advances only as the plant publishes samples.  The
  recorder's clock is the newest ``joint_states`` stamp it has accepted: pm_sim
  stamps sample k with ``epoch + k dt``, the epoch the trial's start on the wall
  clock, so the clock is anchored by the first sample within
  :data:`ANCHOR_WINDOW_NS` of the wall clock, or within a step of 0 (a plant
  whose epoch is 0); until then it is the time the recording started.  It then
  moves forward by small steps.  A stamp more than
  :data:`MAX_STEP_NS` ahead of the clock is not taken (one stamp far ahead from
  outside would otherwise stretch a lockstep bag over years); a stream of
  :data:`REANCHOR_RUN` consecutive samples, each within a step of the one before,
  moves the clock to them (a recorder started by hand beside a loop that was
  already running, a plant of another epoch).
* realtime: the wall clock (``time.time_ns()`` at receive), as the samples' own
  stamps are.

Pure (no rclpy): the node feeds it and asks it.
"""

from __future__ import annotations

import time
from typing import Callable

__all__ = ["TrialClock", "ANCHOR_WINDOW_NS", "MAX_STEP_NS", "REANCHOR_RUN", "TIME_BASES"]

#: the largest forward step of the lockstep clock a single sample may make [ns] (1 s)
MAX_STEP_NS = 1_000_000_000
#: how near the wall clock the first lockstep sample must be to anchor the clock [ns] (10 s)
ANCHOR_WINDOW_NS = 10_000_000_000
#: consecutive samples, each within a step of the one before, that re-anchor the clock
REANCHOR_RUN = 100
#: the recorder's ``clock_mode`` values
TIME_BASES = ("lockstep", "realtime")


class TrialClock:
    """The log time of each received message, on the trial's time base (module docstring)."""

    def __init__(self, clock_mode: str, wall_ns: Callable[[], int] = time.time_ns) -> None:
        if clock_mode not in TIME_BASES:
            raise ValueError(f"clock_mode = {clock_mode!r} must be one of {', '.join(TIME_BASES)}")
        self.sample_time = clock_mode == "lockstep"
        self._wall_ns = wall_ns
        #: lockstep: the newest accepted stamp; before the first, when the recording started
        self.now_ns = wall_ns() if self.sample_time else 0
        self.anchored = False
        #: samples whose stamp was too far ahead to move the clock (counted, never raised)
        self.ignored_stamps = 0
        self._run_last = -1
        self._run_length = 0

    def on_sample(self, stamp_ns: int | None) -> int:
        """Take one ``joint_states`` stamp (None: unreadable); return that message's log time."""
        if not self.sample_time:
            return self._wall_ns()
        if stamp_ns is None or stamp_ns < 0:
            return self.now_ns
        if not self.anchored:
            if stamp_ns <= MAX_STEP_NS or abs(stamp_ns - self._wall_ns()) <= ANCHOR_WINDOW_NS:
                return self._anchor(stamp_ns)
        elif stamp_ns <= self.now_ns:     # a resend, or a late sample: the clock stays
            return self.now_ns
        elif stamp_ns - self.now_ns <= MAX_STEP_NS:
            self.now_ns = stamp_ns
            self._run_length = 0
            return self.now_ns
        # Far ahead: a stray stamp, unless a whole stream of consistent samples follows.
        if self._run_length and 0 < stamp_ns - self._run_last <= MAX_STEP_NS:
            self._run_length += 1
        else:
            self._run_length = 1
        self._run_last = stamp_ns
        if self._run_length >= REANCHOR_RUN:
            return self._anchor(stamp_ns)
        self.ignored_stamps += 1
        return self.now_ns

    def _anchor(self, stamp_ns: int) -> int:
        self.now_ns = stamp_ns
        self.anchored = True
        self._run_length = 0
        return stamp_ns

    def now(self) -> int:
        """Return the log time of a message that moves no clock (any other topic)."""
        return self.now_ns if self.sample_time else self._wall_ns()
