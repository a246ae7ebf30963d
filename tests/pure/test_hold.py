"""The safe hold after a latched fault, closed loop: supervisor + plant model, no ROS.

Every latched fault kind (constraint, barrier, valve range, plant) is provoked on
the simulated benchmark plant (a pressure disturbance added to the controller's
command pushes the muscle off its orbit, or a valve too narrow for the law, or a
plant status).  Then the hold (pm_ilc_controller.hold, ``hold.mode = regulate``,
the default) must bring the muscle to rest inside its limits and the valve range,
and ``reset_fault`` must get it back to learning within two iterations, without a
new fault.  The same disturbance under the old answer (``hold.mode =
safe_pressure``: a step to P0) lets the muscle swing past a limit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pm_description.plant import BenchmarkPlant
from pm_description.scenario import ScenarioError
from pm_ilc_controller.hold import HoldSettings, SafeHold

from support.hold_loop import DT, FAULTS, LIMIT1, LIMIT2, N, P0, provoke, reset_and_learn


@pytest.mark.parametrize("kind", FAULTS)
def test_the_hold_brings_the_muscle_to_rest_inside_its_limits(kind):
    loop, at = provoke(kind)
    assert loop.sup.fault_kind == kind
    if kind == "plant":
        loop.sup.on_plant_status([(0, "ok")], loop.now)
    loop.run(int(1.5 * N))
    held = loop.since(at - 1)   # from the sample that latched
    x1, x2, pressure = held[:, 0], held[:, 1], held[:, 2]
    low, high = loop.valve.min_pressure, loop.valve.max_pressure
    assert np.all((pressure >= low) & (pressure <= high))
    # Nothing grows past what latched (a constraint fault latched at or past a limit),
    # and both states are inside their limits within 0.1 s.
    assert np.max(np.abs(x1)) < max(LIMIT1, abs(x1[0])) + 1e-3
    assert np.max(np.abs(x2)) <= max(LIMIT2, abs(x2[0]))
    assert np.all(np.abs(x1[100:]) < LIMIT1) and np.all(np.abs(x2[100:]) < LIMIT2)
    # At rest at hold.rest_position (0: P0's equilibrium) after the 1 s ramp.
    assert np.max(np.abs(x1[-300:])) < 2e-4 and np.max(np.abs(x2[-300:])) < 2e-3
    assert abs(pressure[-1] - P0) < 1000.0
    assert "FAULT" in "\n".join(loop.log.lines) and "ramped PD hold" in "\n".join(loop.log.lines)


@pytest.mark.parametrize("kind", FAULTS)
def test_reset_gets_back_to_learning_within_two_iterations(kind):
    loop, _at = provoke(kind)
    learned = loop.sup.law.completed_iterations
    accepted, message, reset_at, first = reset_and_learn(loop, kind, after=2 * N)
    assert accepted, message
    assert first is not None, "no learning sample within two iterations of the reset"
    assert first - reset_at <= 2 * N and first % N == 0   # learning resumes on phase 0
    # ... from the last finished iteration, and it keeps learning without a new fault.
    assert loop.sup.law.in_iteration and loop.sup.law_values[0] == learned + 1
    loop.run(2 * N)
    assert loop.sup.mode == "running" and loop.sup.faults_latched == 1
    assert loop.sup.law.completed_iterations >= learned + 1
    tail = loop.since(loop.n - N)
    assert np.max(np.abs(tail[:, 0])) < LIMIT1 and np.max(np.abs(tail[:, 1])) < LIMIT2


@pytest.mark.parametrize("kind", FAULTS)
def test_the_old_step_to_the_safe_pressure_lets_the_muscle_swing_past_its_limit(kind):
    # The tests above can fail: the same faults answered by a step to P0 (the answer
    # before the hold) leave the muscle swinging, past k_s1, and not at rest.
    loop, at = provoke(kind, hold_mode="safe_pressure")
    loop.run(int(1.5 * N))
    x1 = loop.since(at)[:, 0]
    assert np.max(np.abs(x1)) > LIMIT1 and np.max(np.abs(x1[-300:])) > 2e-3


def test_hold_gains_come_from_the_plant_model():
    plant = BenchmarkPlant()
    hold = SafeHold(HoldSettings(bandwidth=10.0, damping_ratio=0.8), plant, P0, (0.0, 8e5),
                    DT, 1.0, LIMIT1)
    c = plant.params.c
    assert hold.kp == pytest.approx(100.0 / c, rel=1e-3)     # wn^2 / g, g = da/du = c at rest
    assert hold.kd == pytest.approx(16.0 / c, rel=1e-3)
    assert hold.rest_position == 0.0 and abs(hold.u_rest) < 1e-9
    assert hold.rest_pressure == pytest.approx(P0)
    # The equilibrium input at 5 mm: K x / c, K the period mean of the stiffness at P0.
    off = SafeHold(HoldSettings(rest_position=0.005), plant, P0, (0.0, 8e5), DT, 1.0, LIMIT1)
    k_mean = plant.params.stiffness_high_pressure_mean   # P0 > 330 kPa: the high branch
    assert off.u_rest == pytest.approx(k_mean * 0.005 / c, rel=0.02)
    # Held at rest, the command is the equilibrium pressure; a velocity is braked.
    off.start(0.005)
    for _ in range(int(1.0 / DT) + 1):
        at_rest = off.command(0.005, 0.0)
    assert at_rest == pytest.approx((P0 / 1000.0 + off.u_rest) * 1000.0)
    assert off.command(0.005, 0.05) < at_rest - 1000.0 * off.kd * 0.05 * 0.99


@pytest.mark.parametrize("changes, message", [
    ({"mode": "coast"}, "hold.mode = 'coast' must be one of regulate, safe_pressure"),
    ({"bandwidth": 0.0}, "hold.bandwidth = 0.0 must be a finite value > 0"),
    ({"ramp_duration": math.inf}, "hold.ramp_duration = inf must be a finite value > 0"),
])
def test_bad_hold_settings_are_refused_naming_value_and_rule(changes, message):
    with pytest.raises(ScenarioError, match=message):
        HoldSettings(**changes)


def test_a_rest_position_near_a_limit_is_refused():
    with pytest.raises(ScenarioError, match=r"hold.rest_position = 0.015 m must be within half "
                                            r"the position limit \(\|x\| < 0.01 m\)"):
        SafeHold(HoldSettings(rest_position=0.015), BenchmarkPlant(), P0, (0.0, 8e5), DT, 1.0,
                 LIMIT1)


def test_while_the_plant_reports_its_fault_the_answer_is_the_safe_pressure():
    # A plant in fault applies none of our commands (a board holds its own safe pressure):
    # the safe pressure then; the hold from where the muscle is once the fault clears.
    loop, _at = provoke("plant")
    safe = loop.sup.safety.safe_pressure
    loop.run(50)
    assert {row[4] for row in loop.trace[-50:]} == {safe}
    loop.sup.on_plant_status([(0, "ok")], loop.now)
    loop.run(int(1.5 * N))
    held = loop.since(loop.n - int(1.5 * N))
    assert len({row[2] for row in held[:50]}) > 1          # the hold's commands, not one value
    assert np.max(np.abs(held[-300:, 0])) < 2e-4 and np.all(np.abs(held[:, 0]) < LIMIT1)
