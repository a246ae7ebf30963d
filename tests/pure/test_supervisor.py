"""The controller's supervisor driven sample by sample, without ROS (docs/faults.md).

Each controller row of the fault table has a test here next to its process test
(tests/ros/test_faults.py, tests/ros/test_recovery.py).  Time is a fake
monotonic clock advanced by the test; commands are compared with the same law
object run in the test on the samples the supervisor should have accepted.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from pm_description import interface as api
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_description.trajectory import plan_lead_in
from pm_ilc_controller.baselines import make_law
from pm_ilc_controller.buffers import LearningBuffers
from pm_ilc_controller.metrics import Limits, trial_table
from pm_ilc_controller.safety import SafetyConfig, safety_parameters
from pm_ilc_controller.simulation import simulate
from pm_ilc_controller.supervisor import ControllerSupervisor, IterationSummary

from support.fault_script import (HOSTILE_REFERENCES, N, P0_KPA, REFERENCE, SAFE_PA, SCENARIO,
                                  WATCHDOG_S, ExpectedLaw, hostile_references, state_of)
from support.hold_loop import ClosedLoop
from support.scenarios import case

DT_NS = api.sample_period_ns(SCENARIO.sample_rate)
WATCHDOG_NS = int(WATCHDOG_S * 1e9)


def same_values(a: LearningBuffers, b: LearningBuffers) -> bool:
    """Return True if two buffers hold the same iteration and values, bit for bit."""
    return a.equals(b.with_scenario(a.scenario_yaml))


class RecordingLog:
    """A Log that keeps its lines as (level, message)."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, message: str) -> None:
        self.lines.append(("info", message))

    def warning(self, message: str) -> None:
        self.lines.append(("warning", message))

    def error(self, message: str) -> None:
        self.lines.append(("error", message))

    def text(self) -> str:
        return "\n".join(message for _, message in self.lines)


def safety_config(scenario: Any = SCENARIO, **values: Any) -> SafetyConfig:
    """Return the safety settings of these tests.

    The states fed here are scripted, not a plant's: the fault answer is the plain safe
    pressure (``hold.mode = safe_pressure``) so that each test can name it exactly.  The
    default hold (a PD regulator) is tested on the plant model, in test_hold.py.
    """
    defaults = {name: default for name, default, _ in safety_parameters(scenario)}
    defaults.update({"watchdog.timeout": WATCHDOG_S, "watchdog.safe_pressure": SAFE_PA,
                     "hold.mode": "safe_pressure"})
    defaults.update({name.replace("__", "."): v for name, v in values.items()})
    return SafetyConfig.from_values(scenario, defaults)


class Rig:
    """A supervisor with the reference known and the gate open; a fake clock."""

    def __init__(self, scenario: Any = SCENARIO, lead: Any = None, trial_iterations: int = 0,
                 initial_buffers: LearningBuffers | None = None, resumed_sha256: str = "",
                 **safety: Any) -> None:
        self.log = RecordingLog()
        self.modes: list[tuple[str, str]] = []
        self.summaries: list[IterationSummary] = []
        self.saved: list[LearningBuffers] = []
        self.now = 1_000_000_000
        self.sup = ControllerSupervisor(
            scenario, safety_config(scenario, **safety), self.log, self._on_status,
            self.summaries.append, save_buffers=self.saved.append,
            trial_iterations=trial_iterations, initial_buffers=initial_buffers,
            resumed_sha256=resumed_sha256)
        self.sup.set_reference(lead, scenario.reference(), 0, DT_NS)
        self.sup.start()
        self.law_samples: dict[int, tuple[float, ...]] = {}

    def _on_status(self) -> None:
        self.modes.append((self.sup.mode, self.sup.reason))

    @property
    def status(self) -> dict[str, str]:
        return dict(self.sup.status_values())

    def step(self, n: int, x1: float | None = None, x2: float | None = None,
             stamp_ns: int | None = None) -> float | None:
        """Feed sample n one sample period later, as the node does; return the answer."""
        if x1 is None or x2 is None:
            x1, x2 = state_of(n)
        self.now += DT_NS
        t_ns = n * DT_NS if stamp_ns is None else stamp_ns
        sup = self.sup
        pressure = sup.on_state(t_ns, x1, x2, self.now)
        if sup.law_sample_ready:
            self.law_samples[t_ns] = tuple(sup.law_values)
        if sup.iteration_complete:
            sup.close_iteration()
        return pressure

    def message(self, n: int, names: list[str], position: list[float], velocity: list[float]
                ) -> float | None:
        self.now += DT_NS
        return self.sup.on_state_message(n * DT_NS, names, position, velocity, self.now)

    def wait(self, ns: int) -> Any:
        """Let ``ns`` pass without samples, asking the watchdog as its timer does."""
        commands = []
        end = self.now + ns
        while self.now < end:
            self.now = min(end, self.now + WATCHDOG_NS // 5)
            command = self.sup.check_watchdog(self.now)
            if command is not None:
                commands.append(command)
        return commands


def test_each_rule_rejects_a_sample_counts_it_and_keeps_it_from_the_law():
    rig = Rig()
    expected = ExpectedLaw()
    bad = {   # after valid sample n: (rule, how the bad sample comes)
        20: ("non_finite", lambda: rig.step(21, math.nan, 0.0)),
        21: ("non_finite", lambda: rig.step(22, 0.0, math.inf)),
        30: ("out_of_range", lambda: rig.step(31, 0.5, 0.0)),
        35: ("out_of_range", lambda: rig.step(36, 0.0, -2.5)),
        40: ("wrong_joint", lambda: rig.message(41, ["some_other_joint"], [0.0], [0.0])),
        45: ("malformed", lambda: rig.message(46, [api.JOINT_NAME], [], [0.0])),
        50: ("stamp_repeated", lambda: rig.step(0, 0.0, 0.0, stamp_ns=50 * DT_NS)),
        60: ("stamp_backwards", lambda: rig.step(0, 0.0, 0.0, stamp_ns=10 * DT_NS)),
        70: ("off_grid", lambda: rig.step(0, 0.0, 0.0, stamp_ns=70 * DT_NS + 400_000)),
        80: ("wrong_joint", lambda: rig.message(
            81, [api.JOINT_NAME, "second"], [0.0, 0.0], [0.0, 0.0])),
    }
    counts: dict[str, int] = {}
    for n in range(100):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2), f"sample {n}"
        if n in bad:
            rule, send = bad[n]
            counts[rule] = counts.get(rule, 0) + 1
            assert send() is None, rule                      # not answered
            assert not rig.sup.law_sample_ready
    status = rig.status
    for rule, count in counts.items():
        assert status[f"rejected_{rule}"] == str(count), rule
    assert status["rejected_total"] == str(sum(counts.values()))
    assert status["mode"] == "running"
    assert sorted(rig.law_samples) == [n * DT_NS for n in range(100)]
    warnings = [m for level, m in rig.log.lines if level == "warning"]
    for rule in counts:
        assert any(f"rejected state sample ({rule}" in m for m in warnings), rule
    text = rig.log.text()
    assert "nan" in text and "0.5" in text and "some_other_joint" in text  # with the value


def test_rejections_of_one_rule_are_logged_first_then_once_a_second():
    rig = Rig()
    rig.step(0)
    for _ in range(5):
        rig.step(1, math.nan, 0.0)                     # 5 ms apart
    assert rig.status["rejected_non_finite"] == "5"
    assert sum("rejected state sample (non_finite" in m for _, m in rig.log.lines) == 1
    rig.now += 1_000_000_000
    rig.step(1, math.nan, 0.0)
    assert sum("rejected state sample (non_finite" in m for _, m in rig.log.lines) == 2


def test_bytes_that_do_not_decode_are_rejected_as_malformed_and_the_law_goes_on():
    rig = Rig()
    expected = ExpectedLaw()
    for n in range(10):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2)
        if n == 4:
            rig.sup.on_undecodable_state(4, rig.now)
            assert not rig.sup.law_sample_ready      # nothing to publish for it
    assert rig.status["rejected_malformed"] == "1" and rig.status["rejected_total"] == "1"
    assert rig.sup.mode == "running"
    assert any("rejected state sample (malformed" in m and "4 bytes that do not decode" in m
               for _, m in rig.log.lines)


def test_watchdog_commands_the_safe_pressure_repeats_it_and_the_law_returns():
    rig = Rig()
    expected = ExpectedLaw()
    for n in range(50):
        x1, x2 = state_of(n)
        expected.pressure(n, x1, x2)
        rig.step(n)
    last_valid = rig.now
    assert rig.sup.check_watchdog(last_valid + WATCHDOG_NS - 1) is None   # not yet
    rig.now = last_valid + WATCHDOG_NS - 1
    commands = rig.wait(1)
    # Stamped as the newest sample answered: a plant takes it as a new answer to it.
    assert commands == [(49 * DT_NS, SAFE_PA)]
    assert rig.sup.mode == "watchdog"
    assert "no valid joint_states for 0.200 s" in rig.sup.reason
    assert rig.status["watchdog_trips"] == "1"
    # Repeated every timeout while the silence lasts, not at every check.
    assert rig.wait(WATCHDOG_NS - 1) == []
    assert rig.wait(1) == [(49 * DT_NS, SAFE_PA)]
    # Bad samples do not end it, and valid ones are not silence.
    assert rig.step(50, math.nan, 0.0) is None
    assert rig.sup.mode == "watchdog"
    n = 50 + 500                                      # the plant's clock went on
    x1, x2 = state_of(n)
    pressure = rig.step(n)
    assert pressure == expected.pressure(n, x1, x2) != SAFE_PA
    assert rig.sup.mode == "running" and rig.sup.reason == "valid samples returned"
    assert rig.status["watchdog_trips"] == "1"
    assert rig.status["missing_samples_total"] == "500"   # held: the previous values
    assert any("WATCHDOG: no valid joint_states" in m for level, m in rig.log.lines
               if level == "error")


def test_a_constraint_breach_latches_until_reset_and_resumes_at_the_boundary():
    rig = Rig()
    expected = ExpectedLaw()
    for n in range(N + 100):                 # iteration 1 finished, iteration 2 started
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2)
    assert [b.iteration for b in rig.saved] == [1]
    x1 = SCENARIO.position_limit * 1.01      # past k_s1, within the sensor's range
    assert rig.step(N + 100, x1, 0.0) == SAFE_PA
    assert rig.sup.mode == "fault" and rig.sup.fault_kind == "constraint"
    assert repr(x1) in rig.sup.reason
    assert rig.modes[-1][0] == "fault"       # a status change went out
    for n in range(N + 101, N + 150):         # latched: valid samples get the safe pressure
        assert rig.step(n) == SAFE_PA
    # A reset while the samples have stopped is refused (its cause can't be judged) ...
    rig.wait(WATCHDOG_NS)
    accepted, message = rig.sup.reset_fault(rig.now)
    assert not accepted and "no valid state" in message
    # ... as it is while the state is still past the constraint ...
    rig.step(N + 150, x1, 0.0)
    accepted, message = rig.sup.reset_fault(rig.now)
    assert not accepted and "still at or past a constraint" in message
    # ... and accepted once valid samples inside the constraints flow again.
    rig.step(N + 151)
    accepted, message = rig.sup.reset_fault(rig.now)
    assert accepted and "cleared" in message, message
    assert rig.sup.mode == "resuming"
    accepted, message = rig.sup.reset_fault(rig.now)
    assert not accepted and message == "no latched fault to reset (mode resuming)"
    for n in range(N + 152, 2 * N):           # the safe pressure until the boundary
        assert rig.step(n) == SAFE_PA
    # At the boundary the state is on the orbit: no lead-in; the abandoned iteration 2 is
    # discarded and learning resumes from iteration 1's buffers.
    expected.law.start_iteration()
    expected.iteration = 2
    on_orbit = float(REFERENCE.x1[0]), float(REFERENCE.x2[0])
    assert rig.step(2 * N, *on_orbit) == expected.pressure(2 * N, *on_orbit)
    assert rig.sup.mode == "running" and "resumed after a reset" in rig.sup.reason
    assert rig.law_samples[2 * N * DT_NS][:2] == (2.0, 0.0)   # learned iteration 2, phase 0
    for n in range(2 * N + 1, 3 * N):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2), n
    assert [s.row["iteration"] for s in rig.summaries] == [1, 2]
    assert [b.iteration for b in rig.saved] == [1, 2]
    assert rig.status["faults_latched"] == "1"
    assert "FAULT (constraint)" in rig.log.text()


def test_a_reset_away_from_the_orbit_plans_a_lead_in_from_the_measured_state():
    rig = Rig()
    for n in range(100):
        rig.step(n)
    rig.step(100, SCENARIO.position_limit * 1.01, 0.0)
    rig.step(101, 0.0, 0.0)
    assert rig.sup.reset_fault(rig.now)[0]
    for n in range(102, N):
        rig.step(n, 0.0, 0.0)
    lead = plan_lead_in(REFERENCE, 0.0, 0.0, float(SCENARIO.get("alignment.lead_in_duration")),
                        SCENARIO.sample_rate, float(SCENARIO.get("alignment.position_tolerance")),
                        float(SCENARIO.get("alignment.velocity_tolerance")),
                        float(SCENARIO.get("alignment.dwell")))
    assert lead is not None
    law = make_law(SCENARIO.controller(), N)
    out = law.alignment_step(0.0, 0.0, float(lead.x1[0]), float(lead.x2[0]),
                             float(lead.x2_dot[0]))
    assert rig.step(N, 0.0, 0.0) == (P0_KPA + out.u) * api.PA_PER_KPA
    assert f"lead-in of {lead.samples} samples" in rig.sup.reason
    assert rig.law_samples[N * DT_NS][:2] == (0.0, 0.0)        # iteration 0: the lead-in
    rig.step(N + 7, 0.0, 0.0)
    assert rig.law_samples[(N + 7) * DT_NS][:2] == (0.0, 7.0)


def test_a_barrier_crossing_latches_a_fault_and_is_answered_with_the_safe_pressure():
    rig = Rig()
    for n in range(10):
        rig.step(n)
    x1 = float(REFERENCE.x1[10]) + SCENARIO.controller().kb1 * 1.02   # |e1| >= kb1
    assert abs(x1) < SCENARIO.position_limit
    assert rig.step(10, x1, float(REFERENCE.x2[10])) == SAFE_PA
    assert rig.sup.mode == "fault" and rig.sup.fault_kind == "barrier"
    assert rig.law_samples[10 * DT_NS][13] == 1.0               # the law sample says so
    assert rig.step(11) == SAFE_PA


def test_with_faults_barrier_off_a_barrier_crossing_is_answered_by_the_law():
    rig = Rig(faults__barrier=False)
    expected = ExpectedLaw()
    for n in range(10):
        rig.step(n)
        expected.pressure(n, *state_of(n))
    x1, x2 = float(REFERENCE.x1[10]) + SCENARIO.controller().kb1 * 1.02, float(REFERENCE.x2[10])
    assert rig.step(10, x1, x2) == expected.pressure(10, x1, x2)
    assert rig.sup.mode == "running"


@pytest.mark.parametrize("name, clamp_ratio", [("paper_case2", 0.95), ("paper_case1", 0.92)])
def test_barrier_samples_count_the_clamp_per_iteration_as_the_offline_run_does(name, clamp_ratio):
    """A clamp below the first iteration's excursion: clamped samples, none past the barrier.

    The node's iteration_summary and the offline table count the same samples (the
    clamp, metrics' module docstring), and no barrier fault latches.
    """
    scenario = load_scenario(paper_scenario_path(name)).with_values(
        barrier__clamp_ratio=clamp_ratio)
    iterations = 2
    offline = simulate(scenario, iterations)
    s = scenario.controller()
    limits = Limits(float(s.kb1), float(s.kb2), scenario.position_limit,
                    scenario.velocity_limit)
    expected = [row["barrier_samples"] for row in trial_table(offline.signals, limits)]
    assert expected[0] > 0 and not offline.signals["barrier_reached"].any()
    loop = ClosedLoop(scenario)
    loop.run(iterations * scenario.reference().samples)
    assert loop.sup.mode == "running" and loop.sup.faults_latched == 0
    counted = [int(dict(summary.values)["barrier_samples"]) for summary in loop.summaries]
    assert counted == expected
    assert [summary.level for summary in loop.summaries] == [
        api.LEVEL_WARN if count else api.LEVEL_OK for count in expected]


def test_a_command_outside_the_valve_range_latches_a_fault():
    p0 = SCENARIO.nominal_pressure
    scenario = case(valve__min_pressure=p0 - 200.0, valve__max_pressure=p0 + 200.0)
    rig = Rig(scenario, watchdog__safe_pressure=p0)
    expected = ExpectedLaw()
    for n in range(50):
        x1, x2 = state_of(n)
        law_pressure = expected.pressure(n, x1, x2)
        pressure = rig.step(n)
        if rig.sup.mode == "fault":
            break
        assert pressure == law_pressure and abs(pressure - p0) <= 200.0
    assert abs(law_pressure - p0) > 200.0 and pressure == p0
    assert rig.sup.fault_kind == "valve_range"
    assert "outside the valve range" in rig.sup.reason and repr(law_pressure) in rig.sup.reason
    assert rig.step(n + 1) == p0


def test_a_plant_fault_latches_and_reset_is_refused_while_the_plant_still_reports_it():
    rig = Rig()
    for n in range(20):
        rig.step(n)
    fault = [(0, "pm_sim"), (api.PLANT_FAULT_LEVEL, "board: pressure sensor fault")]
    assert rig.sup.on_plant_status(fault, rig.now) == (19 * DT_NS, SAFE_PA)
    assert rig.sup.mode == "fault" and rig.sup.fault_kind == "plant"
    assert "board: pressure sensor fault" in rig.sup.reason
    assert rig.sup.on_plant_status(fault, rig.now) is None     # latched once
    assert rig.status["faults_latched"] == "1"
    assert rig.step(20) == SAFE_PA
    accepted, message = rig.sup.reset_fault(rig.now)
    assert not accepted and "still reports a fault" in message
    assert rig.sup.on_plant_status([(0, "pm_sim")], rig.now) is None
    rig.step(21)
    accepted, message = rig.sup.reset_fault(rig.now)
    assert accepted, message
    assert rig.sup.mode == "resuming"


def test_a_plant_fault_before_the_start_gate_is_remembered_not_latched():
    rig = Rig()
    sup = ControllerSupervisor(SCENARIO, safety_config(), rig.log, lambda: None,
                               lambda summary: None)
    assert sup.on_plant_status([(api.PLANT_FAULT_LEVEL, "board")], 0) is None
    assert sup.mode == "waiting" and sup.faults_latched == 0


def test_runtime_parameters_are_checked_and_take_effect_at_the_next_iteration():
    rig = Rig()
    old = SCENARIO.controller()
    expected = ExpectedLaw(old)
    for n in range(300):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2)
    # Remark 2: kb1 < ks1 - sup|x1r| = 5 mm.  Refused, naming the rule and the value.
    accepted, reason = rig.sup.request_parameters({"bounds.kb1": 0.006})
    assert not accepted and "Remark 2" in reason and "0.006" in reason
    accepted, reason = rig.sup.request_parameters({"controller.law": "pd"})
    assert not accepted and "cannot change while the node runs" in reason
    accepted, reason = rig.sup.request_parameters({"gains.k2": 70.0})
    assert accepted
    assert reason == "accepted gains.k2 = 70.0: applied at the next iteration boundary"
    assert reason in rig.log.text()
    for n in range(300, N):                      # the rest of iteration 1: the old gains
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2), f"sample {n}"
    expected.law.finish_iteration()              # iteration 2: the new ones, same buffers
    expected.law.update_settings(SCENARIO.with_values(gains__k2=70.0).controller())
    expected.law.start_iteration()
    expected.iteration = 1
    for n in range(N, N + 200):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2), f"sample {n}"
    assert rig.sup.settings.k2 == 70.0
    assert "new settings from iteration 2" in rig.log.text()


def test_reference_liveliness_lost_commands_the_safe_pressure_until_it_returns():
    rig = Rig()
    expected = ExpectedLaw()
    for n in range(30):
        expected.pressure(n, *state_of(n))
        rig.step(n)
    assert rig.sup.on_reference_liveliness(False, rig.now) == (29 * DT_NS, SAFE_PA)
    assert rig.sup.mode == "watchdog"
    assert "pm_reference" in rig.sup.reason and "liveliness" in rig.sup.reason
    for n in range(30, 40):                       # valid samples: still the safe pressure
        assert rig.step(n) == SAFE_PA
    assert rig.sup.mode == "watchdog"
    assert rig.sup.on_reference_liveliness(True, rig.now) is None
    assert rig.sup.mode == "running"
    assert rig.sup.reason == "pm_reference's liveliness returned"
    x1, x2 = state_of(40)
    assert rig.step(40) == expected.pressure(40, x1, x2)
    assert rig.status["watchdog_trips"] == "1"


def test_reference_liveliness_back_while_no_state_flows_keeps_the_watchdog():
    rig = Rig()
    for n in range(30):
        rig.step(n)
    rig.sup.on_reference_liveliness(False, rig.now)
    rig.wait(WATCHDOG_NS)
    rig.sup.on_reference_liveliness(True, rig.now)
    assert rig.sup.mode == "watchdog"
    rig.step(30)
    assert rig.sup.mode == "running" and rig.sup.reason == "valid samples returned"


def test_a_controller_restarted_mid_iteration_learns_on_from_its_saved_buffers():
    first = Rig()
    for n in range(N + 500):                  # killed in the middle of iteration 2
        first.step(n)
    (saved,) = first.saved
    assert saved.iteration == 1
    restarted = Rig(initial_buffers=saved, resumed_sha256=saved.sha256())
    assert restarted.status["resumed_sha256"] == saved.sha256()
    assert "resuming after iteration 1" in restarted.log.text()
    expected = ExpectedLaw(initial_buffers=saved)
    for n in range(N + 700, 3 * N):           # it sees samples again from N + 700 on
        x1, x2 = state_of(n)
        assert restarted.step(n) == expected.pressure(n, x1, x2), n
    interrupted, full = restarted.summaries
    assert interrupted.row["iteration"] == 2 and interrupted.partial
    assert interrupted.level == api.LEVEL_WARN
    assert dict(interrupted.values)["missing_samples_total"] == "700"
    assert "(partial: samples missing)" in interrupted.message
    assert full.row["iteration"] == 3 and not full.partial
    assert [b.iteration for b in restarted.saved] == [2, 3]
    expected.law.finish_iteration()
    assert same_values(restarted.saved[-1], expected.law.finished)


def test_a_sample_missing_inside_an_iteration_keeps_the_previous_values_and_is_counted():
    rig = Rig()
    expected = ExpectedLaw()
    for n in list(range(0, 100)) + list(range(103, N)):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2)
    (summary,) = rig.summaries
    assert not summary.partial and summary.level == api.LEVEL_WARN
    assert dict(summary.values)["missing_samples_total"] == "3"
    assert same_values(rig.saved[0], expected.law.finish_iteration())


def test_the_lead_in_is_iteration_0_and_learning_starts_at_t0_on_phase_0():
    lead = plan_lead_in(REFERENCE, 0.0, 0.0, 1.0, SCENARIO.sample_rate, 1e-6, 1e-5, dwell=0.25)
    rig = Rig(lead=lead)
    law = make_law(SCENARIO.controller(), N)
    for m in range(lead.samples):
        n = m - lead.samples
        x1, x2 = float(lead.x1[m]) + 1e-5, float(lead.x2[m])   # a plant following the lead-in
        out = law.alignment_step(x1, x2, float(lead.x1[m]), float(lead.x2[m]),
                                 float(lead.x2_dot[m]))
        assert rig.step(n, x1, x2) == (P0_KPA + out.u) * api.PA_PER_KPA
        assert rig.law_samples[n * DT_NS][:2] == (0.0, float(m))
    assert law.completed_iterations == 0 and not law.in_iteration   # nothing stored
    x1, x2 = state_of(0)
    assert rig.step(0, x1, x2) == ExpectedLaw().pressure(0, x1, x2)
    assert rig.law_samples[0][:2] == (1.0, 0.0)


def test_the_trial_ends_after_trial_iterations_with_the_safe_pressure():
    rig = Rig(trial_iterations=2)
    for n in range(2 * N):
        assert rig.step(n) != SAFE_PA
    assert rig.sup.mode == "done" and "trial.iterations = 2" in rig.sup.reason
    assert rig.step(2 * N) == SAFE_PA
    assert rig.sup.check_watchdog(rig.now + 10 * WATCHDOG_NS) is None
    assert "trial complete: 2 iterations" in rig.log.text()


def test_the_status_values_carry_the_interface_keys():
    rig = Rig()
    keys = [key for key, _ in rig.sup.status_values()]
    for key in ("mode", "reason", "fault_kind", "safe_pressure_pa", "watchdog_timeout_s",
                "watchdog_trips", "faults_latched", "rejected_total", "missing_samples_total",
                "learned_iterations", "resumed_sha256", "rejected_off_grid"):
        assert key in keys, key
    assert rig.modes[-1] == ("running", "the law is running")


def test_a_reference_with_another_sample_period_is_refused():
    from pm_description.scenario import ScenarioError

    sup = ControllerSupervisor(SCENARIO, safety_config(), RecordingLog(), lambda: None,
                               lambda summary: None)
    with pytest.raises(ScenarioError, match="sample_rate"):
        sup.set_reference(None, REFERENCE, 0, 2 * DT_NS)


def test_samples_missing_at_the_end_of_an_iteration_are_held_when_the_next_one_starts():
    rig = Rig()
    expected = ExpectedLaw()
    for n in list(range(0, N - 5)) + [N]:
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2)
    (summary,) = rig.summaries
    assert summary.partial and summary.row["iteration"] == 1
    assert summary.stamp_ns == N * DT_NS          # closed by the sample that started the next
    assert dict(summary.values)["missing_samples_total"] == "5"
    assert rig.status["missing_samples_total"] == "5"
    assert same_values(rig.saved[0], expected.law.finished)


# -- issue 13: stamps judged against the trial's time base ----------------------------------

def test_a_stamp_far_ahead_is_rejected_and_cannot_lock_the_real_stream_out():
    rig = Rig()
    expected = ExpectedLaw()
    for n in range(60):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2), n
        if n == 20:    # 1e9 samples ahead: far more than input.max_stamp_lead (0.5 s)
            assert rig.step(0, *state_of(0), stamp_ns=(n + 10**9) * DT_NS) is None
        if n == 30:    # just past the bound: 0.5 s + 2 dt ahead of the plant's clock
            assert rig.step(0, *state_of(0), stamp_ns=(n + 2 + 500) * DT_NS) is None
    assert rig.status["rejected_stamp_ahead"] == "2"
    assert rig.status["rejected_stamp_backwards"] == "0"
    assert rig.sup.mode == "running"
    assert any("rejected state sample (stamp_ahead" in m and str((20 + 10**9) * DT_NS) in m
               for _, m in rig.log.lines)


def test_a_stamp_within_the_bound_after_a_silence_is_the_plant_clock_going_on():
    rig = Rig()
    expected = ExpectedLaw()
    for n in range(10):
        expected.pressure(n, *state_of(n))
        rig.step(n)
    rig.now += 300 * DT_NS             # the controller was starved for 0.3 s
    x1, x2 = state_of(310)             # the plant's clock went on: 300 samples later
    assert rig.step(310) == expected.pressure(310, x1, x2)
    assert rig.status["rejected_total"] == "0"


def test_in_lockstep_only_the_next_sample_is_accepted():
    rig = Rig(clock_mode="lockstep")
    for n in range(10):
        assert rig.step(n) is not None
    assert rig.step(12) is None        # the simulator publishes n + 1 only after answering n
    assert rig.status["rejected_stamp_ahead"] == "1"
    assert rig.step(10) is not None


def test_a_first_sample_past_the_trial_end_is_rejected():
    rig = Rig(trial_iterations=2)
    assert rig.step(2 * N + 7) is None
    assert rig.status["rejected_stamp_ahead"] == "1"
    assert rig.step(0) is not None and rig.sup.mode == "running"


def test_a_future_stamp_taken_first_is_dropped_once_the_stream_stays_behind_it():
    """The supervisor recovers from the watchdog a stamp from the future caused."""
    rig = Rig()
    assert rig.step(10**9) is not None              # no time base yet: taken
    behind = WATCHDOG_NS // DT_NS - 2
    for n in range(behind):                         # the real stream: all older
        assert rig.step(n) is None
    assert rig.status["rejected_stamp_backwards"] == str(behind)
    rig.now += 2 * DT_NS                            # the deadline passed without a valid one
    assert rig.sup.check_watchdog(rig.now) == (10**9 * DT_NS, SAFE_PA)
    assert rig.sup.mode == "watchdog"
    assert rig.step(behind + 1) is None                 # a candidate time base ...
    pressure = rig.step(behind + 2)                     # ... confirmed by the next sample
    assert pressure is not None and pressure != SAFE_PA
    assert rig.sup.mode == "running"
    assert rig.status["stream_rebases"] == "1"
    assert any(level == "error" and "re-anchored on joint_states" in m
               for level, m in rig.log.lines)
    for n in range(behind + 3, behind + 20):        # and the stream goes on
        assert rig.step(n) is not None
    # a latched fault in that state can be reset once the stream is back
    rig.sup.on_plant_status([(api.PLANT_FAULT_LEVEL, "x")], rig.now)
    rig.sup.on_plant_status([(0, "ok")], rig.now)
    assert rig.sup.reset_fault(rig.now)[0]


def test_a_joint_state_with_one_name_and_two_positions_is_malformed():
    rig = Rig()
    rig.step(0)
    assert rig.message(1, [api.JOINT_NAME], [0.0, 0.0], [0.0]) is None
    assert rig.message(2, [api.JOINT_NAME], [0.0], [0.0, 1.0]) is None
    assert rig.status["rejected_malformed"] == "2"
    assert rig.message(3, [api.JOINT_NAME], [0.0], [0.0]) is not None


# -- issue 13: lockstep is immune to the wall clock -------------------------------------------

def test_in_lockstep_the_watchdog_and_the_reference_liveliness_never_command():
    rig = Rig(clock_mode="lockstep")
    expected = ExpectedLaw()
    for n in range(30):
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2)
    assert rig.wait(5 * WATCHDOG_NS) == []          # a loaded machine: no command
    assert rig.sup.on_reference_liveliness(False, rig.now) is None
    for n in range(30, 60):                         # every answer is still the law's
        x1, x2 = state_of(n)
        assert rig.step(n) == expected.pressure(n, x1, x2)
    assert rig.sup.mode == "running"
    assert "lockstep: the plant waits" in rig.log.text()
    assert "lockstep: the trial goes on unchanged" in rig.log.text()


# -- issue 13: every loss is loud --------------------------------------------------------------

def test_a_failed_buffer_save_latches_a_buffer_save_fault():
    rig = Rig()
    for n in range(N + 5):
        rig.step(n)
    rig.sup.on_save_failed(1, OSError(28, "No space left on device"))   # the saver's thread
    assert rig.sup.mode == "running"                 # latched on the supervisor's thread
    assert rig.sup.check_watchdog(rig.now) == ((N + 4) * DT_NS, SAFE_PA)
    assert rig.sup.mode == "fault" and rig.sup.fault_kind == "buffer_save"
    assert "iteration 1" in rig.sup.reason and "No space left on device" in rig.sup.reason
    assert any(level == "error" and "FAULT (buffer_save)" in m for level, m in rig.log.lines)
    assert rig.step(N + 5) == SAFE_PA
    assert rig.sup.reset_fault(rig.now)[0]


def test_in_lockstep_a_failed_buffer_save_latches_without_a_wall_clock_command():
    rig = Rig(clock_mode="lockstep")
    for n in range(5):
        rig.step(n)
    rig.sup.on_save_failed(0, OSError(30, "Read-only file system"))
    assert rig.sup.check_watchdog(rig.now) is None
    assert rig.sup.fault_kind == "buffer_save" and rig.step(5) == SAFE_PA


# -- issue 13: a hostile reference_trajectory is refused, never replaces a good one ---------

@pytest.mark.parametrize("variant", HOSTILE_REFERENCES)
def test_a_hostile_reference_is_refused_with_the_reason_and_the_good_one_is_taken(variant):
    from pm_ros_common.reference_codec import message_to_trajectory, trajectory_to_message

    log = RecordingLog()
    sup = ControllerSupervisor(SCENARIO, safety_config(), log, lambda: None,
                               lambda summary: None)
    reason = {"amplitude x100": "constraint", "empty points": "a period needs at least 2",
              "NaN position": "positions = [nan] is not finite",
              "t0 + 1000 s": "after the newest state stamp", "inconsistent dt": "expected",
              "another dt": "dt = 2000000 ns"}[variant]
    assert not sup.offer_reference(hostile_references()[variant], None, 0)
    assert not sup.has_reference and sup.references_refused == 1
    (line,) = [m for level, m in log.lines if level == "error"]
    assert line.startswith("refused reference_trajectory: ") and reason in line, line
    good = message_to_trajectory(trajectory_to_message(None, REFERENCE, 0))
    assert sup.offer_reference(good, 0, 0) and sup.has_reference
    # once the trial has its reference, nothing replaces it
    assert not sup.offer_reference(hostile_references()[variant], 0, 0)
    assert sup.t0_ns == 0 and sup.reference is not None and sup.samples == N


def test_a_reference_is_judged_against_the_newest_state_or_the_node_s_clock():
    from pm_ros_common.reference_codec import message_to_trajectory, trajectory_to_message

    def offer(t0_s: float, newest: int | None, ros_now: int, **safety: Any) -> bool:
        sup = ControllerSupervisor(SCENARIO, safety_config(**safety), RecordingLog(),
                                   lambda: None, lambda summary: None)
        decoded = message_to_trajectory(trajectory_to_message(None, REFERENCE, int(t0_s * 1e9)))
        return sup.offer_reference(decoded, newest, ros_now)

    day = 86_400 * 10**9
    assert offer(2.0, 0, 0) and not offer(20.0, 0, 0)               # the newest state seen
    assert offer(20.0, 15 * 10**9, 0)
    # no state yet: the node's clock, in both modes (pm_sim's epoch is the ROS clock's)
    for mode in ("lockstep", "realtime"):
        assert offer(86_402.0, None, day, clock_mode=mode), mode
        assert not offer(87_400.0, None, day, clock_mode=mode), mode
        assert not offer(2.0 + 1000.0, None, 0, clock_mode=mode), mode


def test_in_lockstep_the_sample_answered_last_coming_again_is_answered_again():
    rig = Rig(clock_mode="lockstep")
    for n in range(5):
        rig.step(n)
    assert rig.step(4) is None and rig.sup.answer_again(4 * DT_NS)   # the same answer again
    assert not rig.sup.answer_again(3 * DT_NS)
    assert rig.status["rejected_stamp_repeated"] == "1"
    assert not Rig().sup.answer_again(0)                              # realtime: never


def test_in_lockstep_a_sample_ahead_is_never_re_anchored_on():
    """Even after the deadline: a lockstep plant never runs ahead of its controller."""
    rig = Rig(clock_mode="lockstep")
    for n in range(10):
        rig.step(n)
    rig.now += 3 * WATCHDOG_NS
    assert rig.step(10 + 10**9) is None and rig.step(12) is None
    assert rig.status["stream_rebases"] == "0" and rig.status["rejected_stamp_ahead"] == "2"
    assert rig.step(10) is not None                      # the awaited sample, resent


def test_in_realtime_a_stream_ahead_is_never_re_anchored_on_but_catches_up():
    rig = Rig()
    for n in range(10):
        rig.step(n)
    rig.now += WATCHDOG_NS * 3
    assert rig.step(10**6) is None                       # 1000 s ahead after 0.6 s: refused
    assert rig.status["stream_rebases"] == "0"
    assert rig.step(10 + WATCHDOG_NS * 3 // DT_NS) is not None   # the plant's clock: taken


def test_stray_samples_from_the_past_never_become_the_time_base():
    """Only a stream confirms itself: the next sample, or the same one again bit for bit."""
    rig = Rig(clock_mode="lockstep")
    for n in range(10):
        rig.step(n)
    rig.now += 2 * WATCHDOG_NS                          # the loop stalled past the deadline
    x1, x2 = state_of(3)
    assert rig.step(3, x1, x2) is None                  # a stray one: a candidate only
    assert rig.step(3, x1 + 1e-3, x2) is None           # same stamp, other values: no
    assert rig.step(7, x1, x2) is None                  # not the next one: no
    assert rig.step(0, 0.5, 0.0) is None                # out of the sensor's range: no
    assert rig.status["stream_rebases"] == "0"
    assert rig.step(10) is not None                     # the awaited sample, resent: taken
    assert rig.step(11) is not None and rig.status["stream_rebases"] == "0"
    rig.now += 2 * WATCHDOG_NS
    assert rig.step(4) is None and rig.step(4) is not None   # a resend bit for bit confirms
    assert rig.status["stream_rebases"] == "1"
