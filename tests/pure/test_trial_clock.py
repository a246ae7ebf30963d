"""The recorder's clock (pm_bag.trial_clock): receive time on the trial's time base."""

from __future__ import annotations

import itertools

import pytest

from pm_bag.trial_clock import ANCHOR_WINDOW_NS, MAX_STEP_NS, REANCHOR_RUN, TrialClock

DT = 1_000_000
#: the wall clock when the recording starts (pm_sim's lockstep epoch is the wall clock's)
WALL = 1_797_000_000 * 1_000_000_000


def lockstep_clock(wall: int = WALL) -> TrialClock:
    """Return a lockstep clock on a wall clock at ``wall`` (1 ns more per reading)."""
    readings = itertools.count(wall)
    return TrialClock("lockstep", wall_ns=lambda: next(readings))


def test_lockstep_log_times_follow_the_samples_and_other_topics_get_the_newest():
    clock = lockstep_clock()
    assert clock.now() == WALL          # before the first sample: when the recording started
    start = WALL + 2 * 10**9            # the trial began 2 s after the recorder
    assert [clock.on_sample(start + k * DT) for k in range(5)] == [start + k * DT
                                                                   for k in range(5)]
    assert clock.now() == start + 4 * DT
    assert clock.on_sample(start + 2 * DT) == start + 4 * DT   # late or resent: no step back
    assert clock.on_sample(None) == start + 4 * DT             # unreadable: the newest time
    assert clock.ignored_stamps == 0


def test_a_stamp_from_outside_cannot_stretch_a_lockstep_bag():
    clock = lockstep_clock()
    for k in range(10):
        clock.on_sample(WALL + k * DT)
    last = WALL + 9 * DT
    assert clock.on_sample(last + 57 * 365 * 86_400 * 10**9) == last   # 57 years ahead
    assert clock.on_sample(last + 1000 * MAX_STEP_NS) == last          # 1e6 samples ahead
    assert clock.ignored_stamps == 2
    assert clock.on_sample(WALL + 10 * DT) == WALL + 10 * DT   # the real stream goes on
    assert clock.on_sample(-5) == WALL + 10 * DT


def test_a_first_stamp_far_from_the_wall_clock_does_not_anchor_the_clock():
    """A stray stamp a year ahead or years back, before the trial's first sample."""
    clock = lockstep_clock()
    assert clock.on_sample(WALL // 2) == WALL
    assert clock.on_sample(WALL + 365 * 86_400 * 10**9) == WALL
    assert clock.on_sample(WALL + ANCHOR_WINDOW_NS + 10**9) == WALL
    assert not clock.anchored and clock.ignored_stamps == 3
    assert clock.on_sample(WALL + 3 * DT) == WALL + 3 * DT    # the trial's first sample
    assert clock.anchored


def test_a_stream_of_consistent_samples_far_ahead_re_anchors_the_clock():
    """A recorder started by hand beside a loop already running 500 s of sample time."""
    clock = lockstep_clock()
    clock.on_sample(WALL)
    start = WALL + 500 * 1_000_000_000
    times = [clock.on_sample(start + k * DT) for k in range(REANCHOR_RUN + 5)]
    assert times[:REANCHOR_RUN - 1] == [WALL] * (REANCHOR_RUN - 1)
    anchored = range(REANCHOR_RUN - 1, REANCHOR_RUN + 5)
    assert times[REANCHOR_RUN - 1:] == [start + k * DT for k in anchored]


def test_a_plant_stamping_from_0_anchors_the_clock_at_its_first_sample():
    """Any epoch on the grid is allowed: a plant stamping from 0 logs on its sample time."""
    clock = lockstep_clock()
    assert clock.now() == WALL                 # (a message before its first sample)
    assert [clock.on_sample(k * DT) for k in range(5)] == [k * DT for k in range(5)]
    assert clock.anchored and clock.ignored_stamps == 0


def test_a_plant_of_another_epoch_anchors_the_clock_by_its_stream():
    clock = lockstep_clock()
    other = WALL // 2
    times = [clock.on_sample(other + k * DT) for k in range(REANCHOR_RUN + 3)]
    assert times[:REANCHOR_RUN - 1] == [WALL] * (REANCHOR_RUN - 1)
    later = range(REANCHOR_RUN - 1, REANCHOR_RUN + 3)
    assert times[REANCHOR_RUN - 1:] == [other + k * DT for k in later]


def test_alternating_far_stamps_never_re_anchor():
    clock = lockstep_clock()
    for k in range(3 * REANCHOR_RUN):
        clock.on_sample(WALL + k * DT)
        clock.on_sample(WALL + 10**17 + (k % 2) * 10**16)   # jumps about: no stream
    assert clock.now() == WALL + (3 * REANCHOR_RUN - 1) * DT


def test_realtime_log_times_are_the_wall_clock_at_receive_whatever_the_stamp():
    wall = iter(range(100, 200))
    clock = TrialClock("realtime", wall_ns=lambda: next(wall))
    assert clock.on_sample(10**18) == 100
    assert clock.now() == 101


def test_an_unknown_clock_mode_is_refused():
    with pytest.raises(ValueError, match="clock_mode = 'sim' must be one of lockstep, realtime"):
        TrialClock("sim")
