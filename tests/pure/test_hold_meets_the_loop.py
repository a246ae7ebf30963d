"""Where the safe hold (issue 12) meets the hardened loop (issue 13) and the estimator.

Closed loop, supervisor + plant model (tests/support/hold_loop.py), no ROS:

* a failed buffer save (the loop's ``buffer_save`` fault, latched on the
  supervisor's own thread in ``check_watchdog``) is held like every other fault,
  in realtime and in lockstep (where nothing is commanded from the wall clock: the
  next sample's answer is the hold's), and a reset gets back to learning;
* the stamp rules keep judging samples while the hold answers: a sample from the
  future is rejected and cannot lock the real stream out of the hold, a lockstep
  plant asking again for its answer gets the hold's, and a stream re-anchored
  during the fault stays held until the reset;
* with a length-only sensor (the velocity field carries nothing), the hold
  regulates on the estimator's state, which follows the muscle through the fault,
  so that the lead-in after the reset starts from a current estimate.
"""

from __future__ import annotations

import numpy as np
import pytest

from pm_description.scenario import load_scenario, paper_scenario_path

from support.hold_loop import DT_NS, LIMIT1, LIMIT2, N, ClosedLoop, provoke, reset_and_learn


def _at_rest_inside_the_limits(loop: ClosedLoop, since: int) -> None:
    held = loop.since(since)
    low, high = loop.valve.min_pressure, loop.valve.max_pressure
    assert np.all((held[:, 2] >= low) & (held[:, 2] <= high))
    assert np.all(np.abs(held[:, 0]) < LIMIT1) and np.all(np.abs(held[:, 1]) < LIMIT2)
    assert np.max(np.abs(held[-300:, 0])) < 2e-4 and np.max(np.abs(held[-300:, 1])) < 2e-3


@pytest.mark.parametrize("clock_mode", ["realtime", "lockstep"])
def test_a_failed_buffer_save_is_held_and_reset_like_every_fault(clock_mode):
    loop = ClosedLoop(clock_mode=clock_mode)
    loop.run(N + N // 2)
    learned = loop.sup.law.completed_iterations
    loop.sup.on_save_failed(learned, OSError(28, "No space left on device"))
    command = loop.sup.check_watchdog(loop.now)
    assert loop.sup.mode == "fault" and loop.sup.fault_kind == "buffer_save"
    # realtime: the safe pressure at once, on the newest sample's stamp; lockstep: nothing
    # from the wall clock, the plant waits for the next sample's answer, which is the hold's
    assert (command is None) == (clock_mode == "lockstep")
    at = loop.n
    loop.run(int(1.2 * N))
    assert len({round(row[4]) for row in loop.trace[at:at + 100]}) > 1    # regulated, no step
    _at_rest_inside_the_limits(loop, at + 100)
    accepted, message, reset_at, first = reset_and_learn(loop, "buffer_save", hold_s=0.0,
                                                         after=2 * N)
    assert accepted, message
    assert first is not None and first - reset_at <= 2 * N and first % N == 0
    assert loop.sup.law_values[0] == learned + 1          # on from the last finished iteration
    assert loop.sup.faults_latched == 1 and loop.sup.mode == "running"


def test_a_sample_from_the_future_cannot_lock_the_real_stream_out_of_the_hold():
    loop, at = provoke("barrier")
    far = (loop.n + 10**9) * DT_NS
    assert loop.sup.on_state(far, 0.0, 0.0, loop.now) is None
    assert loop.sup.rejections.counts["stamp_ahead"] == 1
    loop.run(int(1.5 * N))                          # the real stream: still answered, held
    _at_rest_inside_the_limits(loop, at + 100)
    accepted, message, _reset_at, first = reset_and_learn(loop, "barrier", hold_s=0.0,
                                                          after=2 * N)
    assert accepted and first is not None, message
    assert loop.sup.faults_latched == 1


def test_a_lockstep_plant_asking_again_gets_the_hold_s_answer_once_more():
    loop = ClosedLoop(clock_mode="lockstep", faults__valve_range=False)
    loop.run(N + N // 2)
    loop.run_until_fault(N, 25.0)
    loop.run(50)
    last_stamp = (loop.n - 1) * DT_NS
    answered = loop.trace[-1][4]
    # the same sample again: rejected (the hold does not step twice) but to be answered again,
    # and the node resends the command it sent for it (the hold's, not the safe pressure)
    assert loop.sup.on_state(last_stamp, loop.trace[-1][2], loop.trace[-1][3], loop.now) is None
    assert loop.sup.answer_again(last_stamp)
    assert answered != loop.sup.safety.safe_pressure
    # one sample ahead of the next one is a stranger's in lockstep: rejected
    assert loop.sup.on_state((loop.n + 1) * DT_NS, 0.0, 0.0, loop.now) is None
    assert loop.sup.rejections.counts["stamp_ahead"] == 1
    loop.run(int(1.2 * N))
    assert loop.sup.mode == "fault"


def test_a_stream_re_anchored_during_the_fault_stays_held_until_the_reset():
    loop, at = provoke("barrier")
    loop.run(N // 2)
    # the plant restarts on an older epoch after a silence longer than the watchdog
    loop.now += loop.sup.safety.watchdog_timeout_ns + DT_NS
    loop.n -= N // 4
    # its first sample is only a candidate (one stray sample from the past must not become
    # the time base); the same sample again confirms it, and the hold answers on
    assert loop.sup.on_state(loop.n * DT_NS, loop.sim.x1, loop.sim.x2, loop.now) is None
    loop.run(int(1.2 * N))
    assert loop.sup.rebases == 1 and loop.sup.mode == "fault"
    tail = loop.since(loop.n - N // 2)
    assert np.max(np.abs(tail[:, 0])) < 2e-4 and np.max(np.abs(tail[:, 1])) < 2e-3
    accepted, message, _reset_at, first = reset_and_learn(loop, "barrier", hold_s=0.0,
                                                          after=2 * N)
    assert accepted and first is not None, message


LENGTH_ONLY = load_scenario(paper_scenario_path("paper_case1_length_sensor")).with_values(
    plant__noise__position_std=0.0)   # the closed loop here draws no noise


@pytest.mark.parametrize("kind", ["barrier", "constraint"])
def test_with_a_length_only_sensor_the_hold_regulates_on_the_estimate(kind):
    loop = ClosedLoop(LENGTH_ONLY, velocity_measured=False, faults__barrier=(kind == "barrier"),
                      faults__valve_range=False)
    assert loop.sup.law.estimator is not None and loop.sup.law.estimator.length_only
    loop.run(N + N // 2)
    assert loop.sup.mode == "running"
    at = loop.run_until_fault(N, 500.0 if kind == "constraint" else 25.0)
    assert loop.sup.fault_kind == kind
    loop.run(int(1.5 * N))
    held = loop.since(at)
    x1, x2 = held[:, 0], held[:, 1]
    if kind == "barrier":      # as tests/pure/test_hold.py asks of a measured velocity
        assert np.max(np.abs(x1)) < max(LIMIT1, abs(x1[0])) + 1e-3
        inside_from = 100
    else:
        # The constraint is reached by a push no valve command can counter (0.78 m/s at
        # the latch), which the filter's model does not know: its velocity estimate lags
        # the push, and the hold brakes from it, so the muscle overshoots before it is
        # held (a hold on the velocity field, 0 here, still swings at 0.5 m/s after 1.5 s).
        inside_from = N // 2
    assert np.all(np.abs(x1[inside_from:]) < LIMIT1) and np.all(np.abs(x2[inside_from:]) < LIMIT2)
    assert np.max(np.abs(x1[-300:])) < 2e-4 and np.max(np.abs(x2[-300:])) < 2e-3
    # the estimate followed the muscle through the fault (it is what the lead-in starts from)
    x1_hat, x2_hat = loop.sup.law.estimator.estimate
    assert abs(x1_hat - loop.sim.x1) < 1e-4 and abs(x2_hat - loop.sim.x2) < 2e-3
    learned = loop.sup.law.completed_iterations
    accepted, message, reset_at, first = reset_and_learn(loop, kind, hold_s=0.0, after=2 * N)
    assert accepted, message
    assert first is not None and first - reset_at <= 2 * N
    loop.run(N)
    assert loop.sup.mode == "running" and loop.sup.faults_latched == 1
    assert loop.sup.law.completed_iterations >= learned + 1


def test_a_length_only_supervisor_judges_the_velocity_constraint_on_the_estimate():
    """The velocity field reads 0.0: |x2| < k_s2 is judged on the filter's x2_hat.

    Pushed off its orbit (500 kPa, more than the valve can counter), the muscle moves past
    k_s2 while still inside k_s1: the constraint latches on the estimate the law uses,
    before the position reaches its limit, and a reset is refused while the estimated
    velocity is still past the constraint.  The filter is told what this loop is: a
    length all but exact (1e-8 m; no noise is drawn here) and a model that may be off
    by 2 m/s^2, so its estimate follows the push within a few samples.  (The shipped
    0.015 m/s^2 trusts its model: its estimate lags such a push by far more than the
    50 ms the muscle takes to reach k_s1, and the measured position latches first.)
    """
    scenario = LENGTH_ONLY.with_values(estimator__position_std=1e-8,
                                       estimator__process_std=2.0)
    loop = ClosedLoop(scenario, velocity_measured=False, faults__barrier=False,
                      faults__valve_range=False)
    loop.run(N + N // 2)
    assert loop.sup.mode == "running"
    loop.run_until_fault(N, 500.0)
    _n, _mode, x1, x2, _pressure, _iteration = loop.trace[-1]   # the sample that latched
    assert loop.sup.fault_kind == "constraint"
    assert abs(x2) >= LIMIT2 and abs(x1) < LIMIT1       # the true muscle: past k_s2 only
    assert "estimated" in loop.sup.reason
    accepted, message = loop.sup.reset_fault(loop.now)
    assert not accepted and "estimated" in message, message
