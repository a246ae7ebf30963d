"""The shipped physical-plant scenario (config/physical.yaml) and the initial learned input.

The three-element model (1) with the paper's Section V coefficients, offline: 20
iterations learn inside every constraint and barrier, and reduce RMS e1 at least
tenfold (docs/physical.md).  Without its initial learned input, or without its
Q-filter, the same scenario crosses the barrier.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from pm_description.plant import PhysicalPlant
from pm_description.scenario import ScenarioError, load_scenario, paper_scenario_path
from pm_ilc_controller.metrics import Limits, trial_table
from pm_ilc_controller.preconditions import (desired_input_profile, initial_learned_input,
                                             linearised_coefficients, nominal_desired_input)
from pm_ilc_controller.simulation import simulate

from support.hold_loop import ClosedLoop

PHYSICAL = paper_scenario_path("physical")


def test_the_physical_scenario_is_shipped_beside_the_paper_cases():
    assert PHYSICAL.parent == paper_scenario_path("paper_case1").parent
    scenario = load_scenario(PHYSICAL)
    assert scenario.get("plant.model") == "physical" and scenario.name == "physical"
    assert isinstance(scenario.plant(), PhysicalPlant)


def _run(scenario, iterations=20):
    record = simulate(scenario, iterations)
    s = record.settings
    table = trial_table(record.signals, Limits(s.kb1, s.kb2, scenario.position_limit,
                                               scenario.velocity_limit))
    return record, table


def test_physical_scenario_learns_tenfold_inside_every_constraint_and_barrier():
    scenario = load_scenario(PHYSICAL)
    record, table = _run(scenario)
    rms = [row["rms_e1"] for row in table]
    assert rms[19] <= 0.1 * rms[0], rms
    sig = record.signals
    assert not sig["barrier_reached"].any() and not sig["barrier_clamped"].any()
    assert np.all(sig["margin_e1"] > 0.0) and np.all(sig["margin_gamma2"] > 0.0)
    assert np.max(np.abs(sig["x1"])) < scenario.position_limit
    assert np.max(np.abs(sig["x2"])) < scenario.velocity_limit
    valve = scenario.valve()
    pressure = scenario.nominal_pressure + sig["u"] * 1000.0
    assert valve.min_pressure < pressure.min() and pressure.max() < valve.max_pressure
    # u_ilc_0 is the nominal model's desired input, ~120 kPa above P0 at t = 0 on the
    # paper's reference; here (x1r = 8 + 5 sin mm) between 9 and 186 kPa.
    u0 = initial_learned_input("nominal_model", scenario.plant(), scenario.reference())
    assert 5.0 < u0.min() and u0.max() < 200.0


@pytest.mark.parametrize("override, why", [
    ({"learning__initial_input": "zero"}, "no initial learned input: the barrier in iteration 1"),
    ({"learning__q_filter_cutoff_hz": 0.0}, "no Q-filter: the learning diverges"),
])
def test_without_its_initial_input_or_its_q_filter_the_physical_plant_crosses_the_barrier(
        override, why):
    record, _table = _run(load_scenario(PHYSICAL).with_values(**override))
    assert record.signals["barrier_reached"].any(), why


def test_the_linearised_coefficients_of_model_1_are_its_normalized_form():
    plant = PhysicalPlant()
    got = linearised_coefficients(plant, 1.0)
    exact = plant.params.normalized(True)
    for name in ("B", "K", "a", "b", "c"):
        assert got[name] == pytest.approx(getattr(exact, name), rel=1e-6), name


def test_the_nominal_desired_input_holds_the_linearised_model_on_the_reference():
    scenario = load_scenario(PHYSICAL)
    ref, plant = scenario.reference(), scenario.plant()
    m = linearised_coefficients(plant, ref.period)
    u = nominal_desired_input(plant, ref)
    residual = (ref.x2_dot + m["B"] * ref.x2 + m["K"] * ref.x1
                - (m["a"] * ref.x2 + m["b"] * ref.x1 + m["c"]) * u)
    assert np.max(np.abs(residual)) < 1e-9
    # On the paper's reference: about 120 kPa at t = 0 (issue 12; docs/physical.md).
    paper = load_scenario(paper_scenario_path("paper_case1")).reference()
    assert nominal_desired_input(plant, paper)[0] == pytest.approx(122.0, abs=3.0)
    assert desired_input_profile(plant, paper)[0] == pytest.approx(123.2, abs=1.0)
    assert np.array_equal(initial_learned_input("zero", plant, ref), np.zeros(ref.samples))


def test_an_unknown_initial_input_is_refused_naming_value_and_choices():
    with pytest.raises(ScenarioError, match=re.escape(
            "learning.initial_input = 'learned' must be one of zero, nominal_model, "
            "plant_model")):
        load_scenario(PHYSICAL).with_values(learning__initial_input="learned")


def test_the_physical_page_quotes_what_the_scenario_gives():
    text = (Path(__file__).resolve().parents[2] / "docs" / "physical.md").read_text()
    _record, table = _run(load_scenario(PHYSICAL))
    assert f"{table[0]['rms_e1']:.3e}" in text and f"{table[19]['rms_e1']:.3e}" in text


def test_the_supervisor_runs_the_physical_scenario_as_the_offline_run_does():
    """The node's path: u_ilc_0 from learning.initial_input, the Q-filter, then the hold."""
    scenario = load_scenario(PHYSICAL)
    loop = ClosedLoop(scenario)
    n = scenario.reference().samples
    loop.run(3 * n)
    offline = simulate(scenario, 3)
    pressures = np.array([row[4] for row in loop.trace])
    expected = (scenario.nominal_pressure / 1000.0 + offline.signals["u"].reshape(-1)) * 1000.0
    assert loop.sup.mode == "running" and loop.sup.faults_latched == 0
    assert np.max(np.abs(pressures - expected)) < 1e-6 * scenario.nominal_pressure
    # A fault: the hold brings the stiff muscle to rest at x = 0 (P0) inside its limits;
    # after the 1 s ramp it settles with the muscle's own slow pole, K/B ~ 8.6 1/s.
    loop.sup.on_plant_status([(2, "test fault")], loop.now)
    loop.sup.on_plant_status([(0, "ok")], loop.now)
    loop.run(2 * n)
    held = loop.since(loop.n - 2 * n)
    assert np.all(np.abs(held[:, 0]) < scenario.position_limit)
    assert np.max(np.abs(held[-200:, 0])) < 1e-4
    assert abs(held[-1, 2] - scenario.nominal_pressure) < 500.0
