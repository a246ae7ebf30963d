"""The plant side of the loop without ROS: pm_sim_node.plant_loop driven by plain numbers."""

from __future__ import annotations

import pytest

from pm_description.scenario import ScenarioError
from pm_description.interface import LEVEL_OK as OK
from pm_description.interface import LEVEL_WARN as WARN
from pm_description.interface import PLANT_FAULT_LEVEL as ERROR
from pm_description import interface as api
from pm_sim_node.plant_loop import (DurationHistogram, LockstepLoop, PlantStart, judge_reference,
                                    RealtimeLoop, TrialEnd, TrialEndError, check_sim_settings,
                                    trial_end)
from support.fault_script import (HOSTILE_REFERENCES, N, REFERENCE, SCENARIO,
                                  hostile_references)

DT = 1_000_000            # 1 kHz
S = 1_000_000_000
P0_PA = 338536.0


def applied(pressure_pa: float) -> float:
    """Return u in kPa (no valve range: these tests do not clip)."""
    return (pressure_pa - P0_PA) / 1000.0


def values(loop, sim_time: str = "0.0") -> dict:
    return dict(loop.status_values(sim_time))


# --- the histogram ------------------------------------------------------------------------

def test_histogram_percentiles_are_the_upper_bin_edges_of_hand_counted_ranks():
    h = DurationHistogram()
    assert h.percentiles_ns(0.5, 0.99) == [0, 0] and h.summary_us() == (0.0, 0.0, 0.0)
    for i in range(100):                # one duration in each 1 us bin 0..99
        h.add(i * 1_000 + 500)
    # rank ceil(0.5 * 100) = 50 -> the 50th value, in bin 49: upper edge 50 us
    # rank ceil(0.99 * 100) = 99 -> bin 98: 99 us; the maximum is kept exactly
    assert h.percentiles_ns(0.5, 0.99, 1.0) == [50_000, 99_000, 99_500]
    assert h.summary_us() == (50.0, 99.0, 99.5)
    assert h.count == 100


def test_histogram_coarse_bins_overflow_and_reset():
    h = DurationHistogram()
    for ns in (-5, 0, 2_000_000, 5_000_000, 250_000_000):
        h.add(ns)
    assert h.counts[0] == 2                       # negative and zero: the first bin
    assert h.counts[2_000] == 1                   # 2 ms: the first 100 us bin
    assert h.counts[2_030] == 1                   # 5 ms = 2 ms + 30 x 100 us
    assert h.counts[2_999] == 1                   # longer than 102 ms: the last bin
    # p60: rank 3 -> the 2 ms bin, upper edge 2.1 ms; p80: rank 4 -> 5.1 ms; p100: the last
    # bin's upper edge (102 ms), while the maximum itself is kept exactly
    assert h.percentiles_ns(0.6, 0.8, 1.0) == [2_100_000, 5_100_000, 102_000_000]
    assert h.max_ns == 250_000_000 and h.summary_us()[2] == 250_000.0
    h.reset()
    assert h.count == 0 and h.max_ns == 0 and not any(h.counts)
    h.add(1_500)
    assert h.percentiles_ns(0.5) == [1_500]       # never above the maximum


# --- start gate, trial end, settings ---------------------------------------------------------

def test_start_gate_waits_for_every_reader_and_writer_it_names():
    start = PlantStart.checked("pm_sim", (2, 1, 1, 0))
    assert not start.gate_open(1, 1, 1)
    assert not start.gate_open(2, 0, 1)
    assert not start.gate_open(2, 1, 0)
    assert start.gate_open(2, 1, 1) and start.gate_open(5, 3, 2)
    assert start.waiting_text() == "waiting for 2 subscriber(s) on joint_states"


@pytest.mark.parametrize("index, name", [(0, "start.min_subscribers"),
                                         (2, "start.min_command_publishers"),
                                         (3, "trial.iterations")])
def test_start_gate_refuses_negative_values_by_name(index, name):
    raw = [1, 0, 0, 0]
    raw[index] = -1
    with pytest.raises(ScenarioError, match=f"pm_sim: {name} = -1 must be >= 0"):
        PlantStart.checked("pm_sim", raw)


def test_trial_end_is_t0_plus_iterations_periods():
    end = trial_end(300 * DT, 100, DT, DT, 2)
    assert end == TrialEnd(300 * DT, 100, 500 * DT)
    assert "t_end = 500000000 ns (2 iterations)" in end.describe(2)
    assert trial_end(300 * DT, 100, DT, DT, 0).t_end_ns is None   # 0: run forever
    with pytest.raises(TrialEndError, match="its sample period 2000000 ns differs from this "
                                            "plant's 1000000 ns"):
        trial_end(0, 100, 2 * DT, DT, 2)


def test_the_loop_ends_where_the_trial_ends_and_not_before_the_reference_is_known():
    loop = LockstepLoop(DT, applied, 5.0)
    assert not loop.at_end(10 ** 9)               # no reference: no end
    loop.set_trial_end(trial_end(300 * DT, 100, DT, DT, 2))
    assert not loop.at_end(499) and loop.at_end(500)
    loop.set_trial_end(trial_end(300 * DT, 100, DT, DT, 0))
    assert loop.at_end(500), "a reference without an end keeps the one known"


@pytest.mark.parametrize("args, words", [
    (("fast", 5.0, 0.0), "clock_mode = 'fast' must be one of lockstep, realtime"),
    (("lockstep", 0.0, 0.0), "lockstep.stall_warning = 0.0 s must be > 0"),
    (("realtime", 5.0, 1000.0), "realtime.spin_window = 1000.0 us must be in [0, dt)"),
])
def test_sim_settings_are_refused_by_name(args, words):
    with pytest.raises(ScenarioError, match=words.replace("[", r"\[").replace("(", r"\(")
                       .replace(")", r"\)")):
        check_sim_settings("pm_sim", *args, DT)
    check_sim_settings("pm_sim", "realtime", 5.0, 999.0, DT)


# --- lockstep -----------------------------------------------------------------------------

def test_lockstep_advances_only_on_the_answer_to_the_awaited_stamp():
    loop = LockstepLoop(DT, applied, 5.0)
    loop.start(0)
    for k in range(3):
        t = loop.publishing(k)
        assert t == k * DT and loop.await_ns == t
        loop.mark_sent(k, 10 * S + k * DT)
        assert loop.on_command(t + 1, P0_PA, 0) is None            # off by 1 ns: stale
        assert loop.on_command(t - DT, P0_PA, 0) is None           # the previous stamp
        assert loop.on_command(t, P0_PA + 2000.0, 10 * S + k * DT + 40_000) == 2.0
    assert loop.commands_received == 9 and loop.stale_commands == 6
    # the latency of each answer: its send to its arrival (40 us)
    assert loop.latency.count == 3 and loop.latency.max_ns == 40_000
    v = values(loop)
    assert v["clock_mode"] == "lockstep" and v["samples_published"] == 3
    assert v["stale_commands"] == 6 and v["late_commands"] == v["missing_commands"] == 0
    assert v["latency_p50_us"] == "40" and v["stats_window"] == "from start"
    assert loop.status_level() == OK
    loop.finish()
    assert loop.await_ns is None and loop.on_command(2 * DT, P0_PA, 0) is None
    assert loop.status_message(PlantStart(1, 0, 0, 0)) == "trial complete"


def test_lockstep_warns_once_per_stall_and_names_what_it_waits_for():
    start = PlantStart(1, 0, 0, 0)
    loop = LockstepLoop(DT, applied, 2.0)
    assert loop.check_stall(0, 0) == (False, 0.0)                 # the stall begins
    assert loop.check_stall(int(1.9 * S), 0) == (False, 0.0)
    resend, stalled_s = loop.check_stall(int(2.5 * S), 0)
    assert not resend and stalled_s == 2.5
    assert loop.stall_text(start, stalled_s, 0) == (
        "still waiting for 1 subscriber(s) on joint_states after 2.5 s (have 0)")
    assert loop.check_stall(10 * S, 0) == (False, 0.0), "once per stall"
    loop.start(0)
    for k in range(3):
        loop.publishing(k)
    assert loop.check_stall(11 * S, 1) == (False, 0.0)            # progress: a new stall
    assert loop.check_stall(13 * S + 1, 1)[1] > 2.0
    assert loop.stall_text(start, 2.0, 1) == (
        "no pressure_command for sample 2 (stamp 2000000 ns) for 2.0 s; 0 stale so far")


def test_lockstep_resends_the_awaited_sample_to_a_controller_that_appears_during_a_stall():
    loop = LockstepLoop(DT, applied, 5.0)
    loop.start(0)
    loop.publishing(0)
    loop.check_stall(0, 1)
    loop.publishing(1)
    assert loop.check_stall(S, 1) == (False, 0.0)                  # stalled at sample 1
    assert loop.check_stall(int(1.5 * S), 0) == (False, 0.0)       # the controller died
    assert loop.check_stall(int(1.6 * S), 1) == (False, 0.0)       # a new one, < 1 s stalled
    assert loop.check_stall(2 * S, 1) == (True, 0.0)               # 1 s: resend, once
    assert loop.check_stall(int(2.1 * S), 1) == (False, 0.0)


def test_lockstep_does_not_resend_sample_0_to_a_controller_found_late():
    loop = LockstepLoop(DT, applied, 5.0)
    loop.start(0)
    loop.publishing(0)
    loop.check_stall(0, 0)
    assert loop.check_stall(2 * S, 1) == (False, 0.0)
    assert loop.check_stall(4 * S, 1) == (False, 0.0)


def test_lockstep_rate_is_measured_from_learning_iteration_2():
    loop = LockstepLoop(DT, applied, 5.0)
    loop.set_trial_end(trial_end(10 * DT, 5, DT, DT, 0))   # iteration 2 starts at sample 15
    loop.start(0)
    for k in range(25):
        loop.publishing(k)
        loop.mark_sent(k, k * 2 * DT)                       # 2 ms per sample: 500 Hz
    v = values(loop)
    assert v["loop_samples"] == 9 and v["loop_samples_per_s"] == "500"
    assert v["stats_window"] == "from t0"


# --- realtime -----------------------------------------------------------------------------

def run_ticks(loop: RealtimeLoop, answers: dict[int, list[int]], ticks: int,
              late_by: dict[int, int] | None = None) -> list[float | None]:
    """Tick 0..ticks-1; before tick k, send the answers listed under k (sample indices)."""
    held = []
    late_by = late_by or {}
    for k in range(ticks):
        for j in answers.get(k, ()):
            loop.on_command(loop.epoch_ns + j * DT, P0_PA + 1000.0 * j, 0)
        deadline = k * DT
        held.append(loop.tick(k, deadline, deadline + late_by.get(k, 0)))
        if k > 0 and loop.at_end(k):
            loop.finish()
            break
        loop.publishing(k)
    return held


def test_realtime_holds_the_newest_answer_and_counts_late_and_missing_commands():
    loop = RealtimeLoop(DT, applied)
    loop.start(0)
    # sample 0 answered at once, 1 late (after tick 2), 2 and 3 never, 4 on time
    answers = {1: [0], 3: [1], 5: [4]}
    held = run_ticks(loop, answers, 6)
    assert held == [None, 0.0, 0.0, 1.0, 1.0, 4.0]      # zero-order hold of the newest
    # late: samples 1, 2, 3 not answered by the next tick
    assert loop.late_commands == 3
    # missing: 2 and 3, skipped once 4 was answered (1 came late but came)
    assert loop.missing_commands() == 2
    assert values(loop)["missing_commands"] == 2 and loop.status_level() == WARN


def test_undecodable_commands_are_counted_in_sim_status_and_only_the_first_is_logged():
    for loop in (RealtimeLoop(DT, applied), LockstepLoop(DT, applied, 5.0)):
        assert dict(loop.status_values("0.0"))["malformed_commands"] == 0
        assert loop.on_malformed_command() is True            # the first: log it
        assert loop.on_malformed_command() is False
        assert dict(loop.status_values("0.0"))["malformed_commands"] == 2
        assert loop.commands_received == 0 and loop.stale_commands == 0


def test_realtime_counts_stale_commands_and_a_re_command_is_no_new_answer():
    loop = RealtimeLoop(DT, applied)
    loop.start(5 * S)
    run_ticks(loop, {}, 3)                                  # samples 0..2 published
    assert loop.on_command(5 * S + 2 * DT + 1, P0_PA, 0) == -1     # off the grid
    assert loop.on_command(5 * S + 3 * DT, P0_PA, 0) == -1         # not published yet
    assert loop.on_command(5 * S - DT, P0_PA, 0) == -1             # before sample 0
    assert loop.on_command(5 * S + 2 * DT, P0_PA + 1000.0, 0) == 2
    assert loop.on_command(5 * S + DT, P0_PA, 0) == -1             # older than the newest
    assert loop.on_command(5 * S + 2 * DT, P0_PA + 3000.0, 0) == 2  # replaces the answer
    assert loop.latest == (3.0, 2, 1)
    assert loop.stale_commands == 4 and loop.commands_received == 6
    assert loop.missing_commands() == 2                    # 0 and 1 never answered


def test_realtime_waits_for_the_first_answer_and_freezes_missing_at_the_end():
    loop = RealtimeLoop(DT, applied)
    loop.start(0)
    loop.set_trial_end(trial_end(0, 4, DT, DT, 2))        # t_end = sample 8
    held = run_ticks(loop, {4: [3], 6: [5]}, 20)
    assert held[:4] == [None, None, None, None] and held[4] == 3.0
    assert loop.samples_before_first_command == 3          # ticks 1..3 held still
    assert loop.complete and loop.k == 7 and loop.published() == 8
    # answered 3 and 5: missing 0, 1, 2, 4 and the unanswered 6, 7 at the end
    assert loop.missing_commands() == 6
    loop.on_command(7 * DT, P0_PA, 0)                      # a late answer after the end
    assert loop.missing_commands() == 6, "frozen at the trial end"
    assert values(loop)["trial_complete"] == "true"
    # late: ticks 1, 2, 3 (no answer yet), 5, 7 and 8 (samples 4, 6, 7 unanswered)
    assert loop.late_commands == 6
    assert "trial complete after 8 samples (last stamp 7000000 ns, t_end 8000000 ns); " \
           "late 6, missing 6, stale 0" in loop.completion_text(8)


def test_realtime_tick_lateness_jitter_and_overruns_against_hand_counts():
    loop = RealtimeLoop(DT, applied)
    loop.start(0)
    # ticks late by 10, 30, 20 us and one by 1.5 periods (an overrun)
    late_by = {0: 10_000, 1: 30_000, 2: 20_000, 3: 1_500_000}
    run_ticks(loop, {k: [k - 1] for k in range(1, 5)}, 5, late_by)
    assert loop.tick_overruns == 1
    assert loop.tick_late.count == 5 and loop.tick_late.max_ns == 1_500_000
    # |period - dt|: 20, 10, 1480, 1500 us
    assert loop.period_jitter.count == 4 and loop.period_jitter.max_ns == 1_500_000
    # p50 of the jitter: rank 2 -> 20 us falls in bin 20: upper edge 21 us
    assert loop.period_jitter.percentiles_ns(0.5) == [21_000]
    v = values(loop)
    assert v["tick_late_max_us"] == "1500" and v["period_jitter_max_us"] == "1500"
    assert v["tick_overruns"] == 1 and v["late_commands_in_window"] == 0


def test_realtime_statistics_window_starts_at_t0_once_known():
    loop = RealtimeLoop(DT, applied)
    loop.start(0)
    run_ticks(loop, {}, 5, {k: 5_000 for k in range(5)})
    assert loop.tick_late.count == 5 and loop.late_in_window == 4
    loop.set_trial_end(trial_end(10 * DT, 10, DT, DT, 0))
    assert loop.tick_late.count == 0 and loop.late_in_window == 0     # counted from t0 again
    for k in range(5, 15):
        loop.tick(k, k * DT, k * DT + 5_000)
        loop.publishing(k)
    # ticks 11..14 account samples 10..13, stamped at or after t0
    assert loop.tick_late.count == 4 and loop.late_in_window == 4
    assert values(loop)["stats_window"] == "from t0"


def test_realtime_latency_is_from_the_state_sent_to_its_answer():
    loop = RealtimeLoop(DT, applied)
    loop.start(0)
    loop.publishing(0)
    loop.mark_sent(0, 100_000)
    loop.on_command(0, P0_PA, 350_000)
    loop.on_command(0, P0_PA, 900_000)                    # a re-command: not measured
    assert loop.latency.count == 1 and loop.latency.max_ns == 250_000
    quiet = RealtimeLoop(DT, applied, latency=False)      # the rig: no send times kept
    quiet.start(0)
    quiet.publishing(0)
    quiet.on_command(0, P0_PA, 350_000)
    assert quiet.latency.count == 0 and quiet.latest[1] == 0


def test_lost_samples_are_neither_published_nor_missing():
    loop = RealtimeLoop(DT, applied, latency=False)
    loop.start(0)
    loop.publishing(0)
    loop.on_command(0, P0_PA, 0)
    loop.samples_lost_at(1, 3)                            # 1..3 never reached the topic
    loop.answer_due()
    loop.publishing(4)
    assert loop.late_commands == 0, "sample 0 was answered before sample 4 came"
    loop.on_command(4 * DT, P0_PA, 0)
    assert loop.published() == 2 and loop.samples_lost == 3
    assert loop.missing_commands() == 0
    loop.answer_due()
    loop.publishing(5)
    loop.answer_due()
    loop.publishing(6)
    assert loop.late_commands == 1
    loop.finish()
    assert loop.missing_commands() == 2                   # 5 and 6


# -- issue 13: the plants judge reference_trajectory before using its t0 and N --------------

@pytest.mark.parametrize("variant", HOSTILE_REFERENCES)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_hostile_reference_is_refused_by_the_plant_and_never_replaces_the_good_one(
        variant, mode):
    from pm_ros_common.reference_codec import message_to_trajectory, trajectory_to_message

    dt = api.sample_period_ns(SCENARIO.sample_rate)
    loop = LockstepLoop(dt, applied, 5.0) if mode == "lockstep" else RealtimeLoop(dt, applied)
    limits = (SCENARIO.position_limit, SCENARIO.velocity_limit)
    ros_now = 0 if mode == "lockstep" else 5 * S     # the hostile t0 is 1000 s
    loop.start(0 if mode == "lockstep" else ros_now)
    loop.publishing(0)
    with pytest.raises(TrialEndError) as refused:
        judge_reference(hostile_references()[variant], loop, dt, 3, *limits, ros_now)
    assert str(refused.value)           # the reason, for the log line
    t0 = loop.clock_ns(ros_now)
    good = message_to_trajectory(trajectory_to_message(None, REFERENCE, t0))
    end = judge_reference(good, loop, dt, 3, *limits, ros_now)
    assert end.t_end_ns == t0 + 3 * N * dt
    loop.set_trial_end(end)
    assert judge_reference(good, loop, dt, 3, *limits, ros_now) == end   # sent again: same
    other = message_to_trajectory(trajectory_to_message(None, REFERENCE, t0 + dt))
    with pytest.raises(TrialEndError, match="the first is kept"):
        judge_reference(other, loop, dt, 3, *limits, ros_now)
    assert loop.t_end_ns == t0 + 3 * N * dt


def test_a_reference_planned_ahead_of_the_plant_clock_is_refused_with_the_numbers():
    from pm_ros_common.reference_codec import message_to_trajectory, trajectory_to_message

    dt = api.sample_period_ns(SCENARIO.sample_rate)
    loop = LockstepLoop(dt, applied, 5.0)
    loop.start(0)
    loop.publishing(0)
    ahead = message_to_trajectory(trajectory_to_message(None, REFERENCE, 11 * 10**9))
    with pytest.raises(TrialEndError, match=r"11\.000 s after the newest state stamp 0 ns"):
        judge_reference(ahead, loop, dt, 3, SCENARIO.position_limit, SCENARIO.velocity_limit, 0)
    within = message_to_trajectory(trajectory_to_message(None, REFERENCE, 9 * 10**9))
    assert judge_reference(within, loop, dt, 3, SCENARIO.position_limit,
                           SCENARIO.velocity_limit, 0).t0_ns == 9 * 10**9


# -- issue 13: one commander, finite commands, a command timeout in realtime ---------------

def test_with_a_second_publisher_every_command_is_refused_and_counted():
    for loop in (RealtimeLoop(DT, applied), LockstepLoop(DT, applied, 5.0)):
        assert not loop.needs_screening(P0_PA, 1)              # the usual command: no cost
        assert loop.needs_screening(P0_PA, 2)
        assert loop.screen_command(P0_PA, 2) == "foreign"
        loop.commander_error = "2 publishers on pressure_command (/a, /b)"   # plant_side's
        assert loop.needs_screening(P0_PA, 1)                  # until plant_side clears it
        assert loop.status_level() == ERROR
        assert loop.status_message(PlantStart(1, 0, 0, 0)) == loop.commander_error
        assert dict(loop.status_values("0.0"))["foreign_commands"] == 1
        assert loop.screen_command(P0_PA, 1) == ""             # one publisher: obeyed
        loop.commander_error = ""
        assert loop.status_level() == OK


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_command_is_refused_and_counted(value):
    loop = LockstepLoop(DT, applied, 5.0)
    assert loop.needs_screening(value, 1)
    assert loop.screen_command(value, 1) == "non_finite"
    assert dict(loop.status_values("0.0"))["non_finite_commands"] == 1
    assert loop.status_level() == WARN


def test_realtime_command_timeout_brings_the_valve_to_its_safe_value_and_back():
    loop = RealtimeLoop(DT, applied)
    loop.set_command_timeout(3 * DT, -7.0)        # 3 ms; the safe value (u of the safe pressure)
    loop.start(0)
    # answers for samples 0..2 on time, then silence until tick 9, then answers again
    answers = {k + 1: [k] for k in range(3)} | {10: [9], 11: [10]}
    held = run_ticks(loop, answers, 12)
    assert held[:4] == [None, 0.0, 1.0, 2.0]
    assert held[4:6] == [2.0, 2.0]                # 1 and 2 samples late: the last answer held
    assert held[6:10] == [-7.0] * 4               # older than 3 ms: the safe value
    assert held[10:] == [9.0, 10.0]               # answers again: obeyed at once
    assert loop.command_timeouts == 1
    assert dict(loop.status_values("0.0"))["command_timeouts"] == 1


def test_realtime_without_a_command_timeout_holds_the_last_answer():
    loop = RealtimeLoop(DT, applied)              # the rig: its board has the timeout
    loop.start(0)
    held = run_ticks(loop, {1: [0]}, 200)
    assert held[1:] == [0.0] * 199 and loop.command_timeouts == 0


def test_sim_settings_refuse_a_negative_command_timeout():
    with pytest.raises(ScenarioError, match="realtime.command_timeout = -1.0 s"):
        check_sim_settings("pm_sim", "realtime", 5.0, 0.0, DT, -1.0)


def test_lockstep_resends_the_awaited_sample_every_stall_warning_while_a_stall_lasts():
    """A flood on joint_states can push the awaited sample out of a keep-last-1 reader."""
    loop = LockstepLoop(DT, applied, 2.0)
    loop.start(0)
    for k in range(5):
        loop.publishing(k)
    assert loop.check_stall(0, 1) == (False, 0.0)                  # stalled at sample 4
    assert loop.check_stall(int(1.9 * S), 1) == (False, 0.0)
    resend, stalled_s = loop.check_stall(2 * S, 1)
    assert resend and stalled_s == 2.0 and "stall_warning" in loop.resend_reason
    assert loop.check_stall(3 * S, 1) == (False, 0.0)              # warned once
    assert loop.check_stall(4 * S, 1) == (True, 0.0)               # resent again
    loop.publishing(5)                                              # progress: no resend
    assert loop.check_stall(5 * S, 1) == (False, 0.0)
    assert loop.check_stall(6 * S, 1) == (False, 0.0)
