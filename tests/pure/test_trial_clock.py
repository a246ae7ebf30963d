"""The recorder's clock (pm_bag.trial_clock): receive time on the trial's time base."""

from __future__ import annotations

import pytest

from pm_bag.trial_clock import MAX_STEP_NS, REANCHOR_RUN, TrialClock

DT = 1_000_000


def test_lockstep_log_times_follow_the_samples_and_other_topics_get_the_newest():
    clock = TrialClock("lockstep")
    assert clock.now() == 0
    assert [clock.on_sample(k * DT) for k in range(5)] == [k * DT for k in range(5)]
    assert clock.now() == 4 * DT
    assert clock.on_sample(2 * DT) == 4 * DT       # a late or resent sample: no step back
    assert clock.on_sample(None) == 4 * DT         # an unreadable one: the newest time


def test_a_stamp_from_outside_cannot_stretch_a_lockstep_bag():
    clock = TrialClock("lockstep")
    for k in range(10):
        clock.on_sample(k * DT)
    far = 1_797_000_000 * 1_000_000_000            # `stamp: now`, 57 years after 0
    assert clock.on_sample(far) == 9 * DT
    assert clock.on_sample(9 * DT + 1000 * MAX_STEP_NS) == 9 * DT   # 1e9 samples ahead
    assert clock.ignored_stamps == 2
    assert clock.on_sample(10 * DT) == 10 * DT     # the real stream goes on, unlocked
    assert clock.on_sample(-5) == 10 * DT


def test_a_stream_of_consistent_samples_far_ahead_re_anchors_the_clock():
    """A recorder started by hand beside a loop already running at sample time 500 s."""
    clock = TrialClock("lockstep")
    start = 500 * 1_000_000_000
    times = [clock.on_sample(start + k * DT) for k in range(REANCHOR_RUN + 5)]
    assert times[:REANCHOR_RUN - 1] == [0] * (REANCHOR_RUN - 1)
    anchored = range(REANCHOR_RUN - 1, REANCHOR_RUN + 5)
    assert times[REANCHOR_RUN - 1:] == [start + k * DT for k in anchored]


def test_alternating_far_stamps_never_re_anchor():
    clock = TrialClock("lockstep")
    for k in range(3 * REANCHOR_RUN):
        clock.on_sample(k * DT)
        clock.on_sample(10**18 + (k % 2) * 10**17)   # jumps about: no consistent stream
    assert clock.now() == (3 * REANCHOR_RUN - 1) * DT


def test_realtime_log_times_are_the_wall_clock_at_receive_whatever_the_stamp():
    wall = iter(range(100, 200))
    clock = TrialClock("realtime", wall_ns=lambda: next(wall))
    assert clock.on_sample(10**18) == 100
    assert clock.now() == 101


def test_an_unknown_clock_mode_is_refused():
    with pytest.raises(ValueError, match="clock_mode = 'sim' must be one of lockstep, realtime"):
        TrialClock("sim")
