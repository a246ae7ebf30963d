"""The controller's safety rules without ROS (pm_ilc_controller.safety), and the lead-in dwell."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pm_description.interface import JOINT_NAME
from pm_description.scenario import ScenarioError, load_scenario, paper_scenario_path
from pm_description.trajectory import plan_lead_in, sinusoid
from pm_ilc_controller.safety import (REJECTION_RULES, RUNTIME_PARAMETERS, RejectionCounter,
                                      SafetyConfig, SafetyLimits, check_state, runtime_change,
                                      safety_parameters)

LIMITS = SafetyLimits(position_range=0.1, velocity_range=2.0, position_limit=0.02,
                      velocity_limit=0.15)
NAMES = [JOINT_NAME]


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(paper_scenario_path("paper_case1"))


def test_a_good_sample_passes():
    assert check_state([JOINT_NAME], [0.01], [0.05], NAMES, LIMITS) is None


@pytest.mark.parametrize("names, position, velocity, rule", [
    (["other_joint"], [0.0], [0.0], "wrong_joint"),
    ([JOINT_NAME, "second"], [0.0, 0.0], [0.0, 0.0], "wrong_joint"),
    ([], [], [], "wrong_joint"),
    ([JOINT_NAME], [], [0.0], "malformed"),
    ([JOINT_NAME], [0.0], [], "malformed"),
    ([JOINT_NAME], [math.nan], [0.0], "non_finite"),
    ([JOINT_NAME], [0.0], [math.inf], "non_finite"),
    ([JOINT_NAME], [-math.inf], [0.0], "non_finite"),
    ([JOINT_NAME], [0.1000001], [0.0], "out_of_range"),
    ([JOINT_NAME], [0.0], [-2.5], "out_of_range"),
])
def test_each_rule_names_the_bad_sample(names, position, velocity, rule):
    assert check_state(names, position, velocity, NAMES, LIMITS) == rule
    assert rule in dict(REJECTION_RULES)


def test_a_reading_past_the_constraint_but_in_range_is_valid_so_that_it_can_fault():
    # |x1| >= ks1 is a latched fault, not a rejected sample: the sample itself is good.
    assert check_state(NAMES, [0.05], [0.0], NAMES, LIMITS) is None


@pytest.mark.parametrize("kwargs, match", [
    (dict(position_range=0.0), "position_range = 0.0 must be a finite value > 0"),
    (dict(velocity_range=math.nan), "velocity_range = nan"),
    (dict(position_range=0.01), "must exceed constraints.position_limit"),
    (dict(velocity_range=0.1), "must exceed constraints.velocity_limit"),
])
def test_bad_safety_limits_are_refused_naming_the_value(kwargs, match):
    base = dict(position_range=0.1, velocity_range=2.0, position_limit=0.02, velocity_limit=0.15)
    with pytest.raises(ScenarioError, match=match):
        SafetyLimits(**{**base, **kwargs})


def test_rejections_are_counted_and_logged_first_then_once_a_period():
    counter = RejectionCounter(log_period_ns=1000)
    assert counter.add("non_finite", 0) is True
    assert counter.add("non_finite", 500) is False
    assert counter.add("off_grid", 600) is True          # each rule logs its own first
    assert counter.add("non_finite", 1000) is True
    assert counter.counts["non_finite"] == 3 and counter.counts["off_grid"] == 1
    assert counter.total == 4


def test_an_accepted_runtime_change_returns_the_new_settings(scenario):
    changed = runtime_change(scenario, {"gains.k2": 60.0}, None, 1e-3)
    assert changed.controller().k2 == 60.0
    assert scenario.controller().k2 == 50.0                  # the original is untouched


def test_a_change_breaking_remark_2_is_refused_with_the_inequality(scenario):
    # Remark 2: kb1 < ks1 - sup|x1r| = 0.02 - 0.015 = 0.005 m.
    with pytest.raises(ScenarioError, match="Remark 2") as info:
        runtime_change(scenario, {"bounds.kb1": 0.006}, scenario.reference(), 1e-3)
    assert "0.006" in str(info.value)


def test_a_non_positive_gain_is_refused(scenario):
    with pytest.raises(ScenarioError, match="k2"):
        runtime_change(scenario, {"gains.k2": -1.0}, None, 1e-3)


def test_an_integer_for_a_double_is_refused_with_the_hint(scenario):
    with pytest.raises(ScenarioError, match=r"write 60\.0"):
        runtime_change(scenario, {"gains.k2": 60}, None, 1e-3)


@pytest.mark.parametrize("name", ["controller.law", "sample_rate", "nominal_pressure",
                                  "trajectory.amplitude", "watchdog.timeout"])
def test_what_defines_the_trial_cannot_change_at_runtime(scenario, name):
    assert name not in RUNTIME_PARAMETERS
    with pytest.raises(ScenarioError, match="cannot change while the node runs"):
        runtime_change(scenario, {name: 1.0}, None, 1e-3)


def test_the_lead_in_dwells_at_rest_then_moves_and_spans_whole_periods():
    ref = sinusoid(0.015, 1.0, 1000.0)
    lead = plan_lead_in(ref, 0.0, 0.0, 1.0, 1000.0, 1e-6, 1e-5, dwell=0.25)
    assert lead.samples % ref.samples == 0
    assert np.all(lead.x1[:250] == 0.0) and np.all(lead.x2[:250] == 0.0)
    assert lead.x1[251] != 0.0 or lead.x1[300] != 0.0        # then the quintic moves
    assert "0.25 s dwell" in lead.description
    # The end joins the orbit: learning starts at phase 0.
    assert lead.x1[-1] == ref.x1[-1]


def test_a_moving_start_gets_no_dwell():
    ref = sinusoid(0.015, 1.0, 1000.0)
    lead = plan_lead_in(ref, 0.0, 0.01, 1.0, 1000.0, 1e-6, 1e-5, dwell=0.25)
    assert lead.x2[0] == pytest.approx(0.01)
    assert "dwell" not in lead.description


def test_a_negative_dwell_is_refused():
    from pm_description.trajectory import TrajectoryError

    ref = sinusoid(0.015, 1.0, 1000.0)
    with pytest.raises(TrajectoryError, match="alignment.dwell = -0.1"):
        plan_lead_in(ref, 0.0, 0.0, 1.0, 1000.0, 1e-6, 1e-5, dwell=-0.1)


def _safety_values(scenario, **values):
    defaults = {name: default for name, default, _ in safety_parameters(scenario)}
    defaults.update({name.replace("__", "."): v for name, v in values.items()})
    return defaults


def test_the_safety_parameters_default_to_the_documented_values(scenario):
    config = SafetyConfig.from_values(scenario, _safety_values(scenario))
    assert config.watchdog_timeout_s == 0.1 and config.watchdog_timeout_ns == 100_000_000
    assert config.safe_pressure == scenario.nominal_pressure          # P0
    assert config.limits == SafetyLimits(0.1, 2.0, scenario.position_limit,
                                         scenario.velocity_limit)
    assert dict(config.fault_on) == {"constraint": True, "barrier": True, "valve_range": True}
    valve = scenario.valve()
    assert config.valve_range == (valve.min_pressure, valve.max_pressure)


@pytest.mark.parametrize("values, match", [
    (dict(watchdog__timeout=0.0), "watchdog.timeout = 0.0 s must be a finite time > 0"),
    (dict(watchdog__timeout=math.inf), "watchdog.timeout = inf"),
    (dict(watchdog__safe_pressure=-1.0), "watchdog.safe_pressure = -1.0 Pa must be within"),
    (dict(input__position_range=0.01), "must exceed constraints.position_limit"),
])
def test_bad_safety_parameters_are_refused_naming_the_value(scenario, values, match):
    with pytest.raises(ScenarioError, match=match):
        SafetyConfig.from_values(scenario, _safety_values(scenario, **values))


def test_a_fault_kind_can_be_switched_off(scenario):
    config = SafetyConfig.from_values(scenario, _safety_values(scenario, faults__barrier=False))
    assert dict(config.fault_on) == {"constraint": True, "barrier": False, "valve_range": True}
