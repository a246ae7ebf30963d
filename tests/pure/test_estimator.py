"""The state estimator, against closed forms and Monte Carlo, and what it buys a noisy trial.

Its Riccati solution, its error against its own covariance, its wiring into every law,
its refusals, the noise precondition, and the issue-12 targets on shortened runs.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pm_description.scenario import (ControllerSettings, ScenarioError, load_scenario,
                                     paper_scenario_path)
from pm_ilc_controller.baselines import PdFeedbackLaw
from pm_ilc_controller.estimator import (SteadyStateKalman, estimation_error_std,
                                         riccati_steady_state)
from pm_ilc_controller.law import BlfIlcLaw
from pm_ilc_controller.metrics import Limits, trial_table
from pm_ilc_controller.preconditions import check_preconditions, noise_problems
from pm_ilc_controller.simulation import simulate

KALMAN = dict(estimator="kalman", estimator_position_std=1e-5, estimator_velocity_std=1e-3,
              estimator_process_std=0.01)


def _settings(**changes) -> ControllerSettings:
    return replace(ControllerSettings(), **{**KALMAN, **changes})


@pytest.mark.parametrize("sensing", ["length_velocity", "length"])
def test_the_gain_and_covariance_are_a_fixed_point_of_the_riccati_recursion(sensing):
    f = SteadyStateKalman(_settings(estimator_sensing=sensing))
    h = 1e-3
    transition = np.array([[1 - 0.5 * h * h * 4.01, h - 0.5 * h * h * 0.705],
                           [-h * 4.01, 1 - h * 0.705]])
    g = np.array([[0.5 * h * h], [h]])
    q = 0.01 ** 2 * g @ g.T
    sensor = np.array([[1.0, 0.0]]) if sensing == "length" else np.eye(2)
    r = np.diag([1e-10] if sensing == "length" else [1e-10, 1e-6])
    predicted = transition @ f.covariance @ transition.T + q
    gain = predicted @ sensor.T @ np.linalg.inv(sensor @ predicted @ sensor.T + r)
    np.testing.assert_allclose(gain, f.gain, rtol=1e-8)
    keep = np.eye(2) - gain @ sensor
    np.testing.assert_allclose(keep @ predicted @ keep.T + gain @ r @ gain.T, f.covariance,
                               rtol=1e-8)
    again = riccati_steady_state(transition, q, sensor, r)
    np.testing.assert_allclose(again[1], f.covariance, rtol=1e-10)


@pytest.mark.parametrize("sensing", ["length_velocity", "length"])
def test_on_its_own_model_the_error_has_the_covariance_the_filter_claims(sensing):
    """Monte Carlo on the model the filter assumes: sample error variances match P."""
    s = _settings(estimator_sensing=sensing)
    f = SteadyStateKalman(s)
    rng = np.random.default_rng(7)
    h, k, b = 1e-3, 4.01, 0.705
    x1, x2, errors = 0.0, 0.0, []
    steps = 60_000
    accel = rng.standard_normal(steps) * 0.01
    noise = rng.standard_normal((steps, 2)) * [1e-5, 1e-3]
    for n in range(steps):
        u = 2.0 * np.sin(2 * np.pi * n * h)
        e1, e2 = f.update(x1 + noise[n, 0], x2 + noise[n, 1], x2)
        errors.append((e1 - x1, e2 - x2))
        f.predict(u)
        acc = -k * x1 - b * x2 + (0.5e-4 * x2 + 0.6e-2 * x1 + 0.05) * u
        x1, x2 = x1 + h * x2 + 0.5 * h * h * (acc + accel[n]), x2 + h * (acc + accel[n])
    err = np.array(errors[2000:])
    measured = np.cov(err.T)
    np.testing.assert_allclose(np.diag(measured), np.diag(f.covariance), rtol=0.2)
    # ... and the filter beats the raw samples by far on the velocity
    assert np.sqrt(measured[1, 1]) < 0.2 * 1e-3


def test_length_only_sensing_never_reads_the_velocity_sample():
    a, b = SteadyStateKalman(_settings(estimator_sensing="length")), \
        SteadyStateKalman(_settings(estimator_sensing="length"))
    for n in range(50):
        z1 = 1e-3 * np.sin(0.1 * n)
        assert a.update(z1, 0.0, 0.05) == b.update(z1, 123.0 * n, 0.05)
        a.predict(1.0)
        b.predict(1.0)
    assert a.estimate[1] != 0.0  # a velocity was estimated from the lengths


@pytest.mark.parametrize("law_class", [BlfIlcLaw, PdFeedbackLaw])
def test_every_law_is_given_the_filter_s_state_and_feeds_it_its_input(law_class):
    """step, alignment_step and hold_until all go through the estimator, for any law."""
    s = _settings(law=law_class.name)
    law = law_class(s, 10)
    twin = SteadyStateKalman(s)
    rng = np.random.default_rng(3)
    out = law.alignment_step(0.001, 0.01, 0.0, 0.0, 0.0)
    x1, _ = twin.update(0.001, 0.01, 0.0)
    assert out.e1 == x1
    twin.predict(out.u)
    law.start_iteration()
    for k in range(10):
        if k == 4:
            assert law.hold_until(6) == 2
            twin.coast()
            twin.coast()
            continue
        if k == 5:
            continue
        z1, z2 = rng.normal(0.0, 1e-3), rng.normal(0.0, 1e-2)
        out = law.step(k, z1, z2, 0.002, 0.01, 0.0)
        x1, x2 = twin.update(z1, z2, 0.01)
        assert out.e1 == x1 - 0.002 and out.e2 == x2 - 0.01
        twin.predict(out.u)
    law.finish_iteration()
    assert law.estimator is not None and law.estimator.estimate == twin.estimate


def test_without_an_estimator_the_law_gets_the_samples_untouched():
    law = BlfIlcLaw(ControllerSettings(), 3)
    assert law.estimator is None
    law.start_iteration()
    out = law.step(0, 0.0123, 0.045, 0.012, 0.04, 0.0)
    assert out.e1 == 0.0123 - 0.012 and out.e2 == 0.045 - 0.04


def test_new_settings_keep_the_estimate_and_a_non_finite_sample_never_enters_it():
    law = BlfIlcLaw(_settings(), 2)
    law.start_iteration()
    law.step(0, 0.001, 0.0, 0.0, 0.0, 0.0)
    law.step(1, 0.001, 0.0, 0.0, 0.0, 0.0)
    law.finish_iteration()
    before = law.estimator.estimate
    law.update_settings(_settings(estimator_process_std=0.02))
    assert law.estimator.estimate == before
    law.start_iteration()
    with pytest.raises(ValueError, match="non-finite input to the law: x1 = nan"):
        law.step(0, float("nan"), 0.0, 0.0, 0.0, 0.0)
    assert law.estimator.estimate == before


@pytest.mark.parametrize("changes, message", [
    (dict(estimator_position_std=0.0), "estimator.position_std = 0 must be > 0 with "
                                       "estimator.kind = kalman"),
    (dict(estimator_velocity_std=0.0), "estimator.velocity_std = 0 must be > 0 with "
                                       "estimator.sensing = length_velocity"),
    (dict(estimator_process_std=-1.0), "estimator.process_std = -1 must be >= 0"),
    (dict(estimator="luenberger"), "estimator.kind = 'luenberger' must be one of none, kalman"),
    (dict(estimator_sensing="velocity"), "estimator.sensing = 'velocity' must be one of"),
    (dict(estimator_position_std=np.array([1e-5, 2e-5])), "must be one number"),
])
def test_bad_estimator_settings_are_refused_naming_value_and_rule(changes, message):
    with pytest.raises(ScenarioError, match=message.replace("(", r"\(")):
        BlfIlcLaw(_settings(**changes), 10)


def test_the_scenario_schema_carries_the_estimator():
    sc = load_scenario(paper_scenario_path("paper_case1"))
    assert sc.controller().estimator == "none" and sc.controller().sample_period == 0.001
    with pytest.raises(ScenarioError, match="estimator.kind = 'ekf' must be one of none, kalman"):
        sc.with_values(estimator__kind="ekf")
    with pytest.raises(ScenarioError, match="estimator.process_std = 1 must be a double"):
        sc.with_values(estimator__process_std=1)
    s = sc.with_values(sample_rate=500.0, estimator__kind="kalman",
                       estimator__position_std=1e-5, estimator__velocity_std=1e-3).controller()
    assert s.sample_period == 0.002


# --- the noise precondition ------------------------------------------------------------------

def _noisy(case: str, kind: str, sensing: str = "length_velocity", position: float = 1e-5,
           velocity: float = 1e-3):
    return load_scenario(paper_scenario_path(case)).with_values(
        alignment__position_tolerance=5 * position, alignment__velocity_tolerance=5 * velocity,
        plant__noise__position_std=position, plant__noise__velocity_std=velocity,
        plant__noise__seed=1, estimator__kind=kind, estimator__sensing=sensing,
        estimator__position_std=position, estimator__velocity_std=velocity)


def _check(sc):
    check_preconditions(sc.controller(), sc.reference(), sc.position_limit, sc.velocity_limit,
                        sc.plant(), sample_period=sc.dt, sensor_noise=sc.noise())


def test_raw_samples_at_10_um_and_1_mm_per_s_leave_the_barriers_no_room():
    with pytest.raises(ScenarioError, match=r"5-sigma error of the state the law is given "
                       r"\(estimator.kind = none: the sensor noise itself\) is 5e-05 m on e1 "
                       r"and 0.00502 m/s on gamma2; Remark 2 with it requires kb2 \+ 0.00502"):
        _check(_noisy("paper_case1", "none"))
    with pytest.raises(ScenarioError, match="on gamma2 it reaches 1.12 of the barrier"):
        _check(_noisy("paper_case2", "none"))


@pytest.mark.parametrize("case", ["paper_case1", "paper_case2"])
@pytest.mark.parametrize("sensing", ["length_velocity", "length"])
def test_the_filter_makes_room_at_the_paper_s_bounds(case, sensing):
    _check(_noisy(case, "kalman", sensing))
    std = estimation_error_std(_noisy(case, "kalman", sensing).controller())
    raw = estimation_error_std(_noisy(case, "none").controller())
    assert raw.gamma2 == pytest.approx(np.hypot(1e-3, 10 * 1e-5))
    assert std.gamma2 < raw.gamma2 / 5 and std.e1 < raw.e1 / 2


def test_a_sensor_noisier_than_the_controller_assumes_is_refused():
    sc = _noisy("paper_case1", "kalman").with_values(plant__noise__position_std=3e-5)
    problems = noise_problems(sc.controller(), sc.reference(), sc.position_limit,
                              sc.velocity_limit, sc.noise())
    assert problems == ["the sensor noise plant.noise.position_std = 3e-05 exceeds what the "
                        "controller assumes, estimator.position_std = 1e-05: the noise "
                        "precondition would be checked against too little noise"]


def test_noise_free_paper_cases_pass_the_noise_precondition_untouched():
    for case in ("paper_case1", "paper_case2"):
        sc = load_scenario(paper_scenario_path(case))
        assert noise_problems(sc.controller(), sc.reference(), sc.position_limit,
                              sc.velocity_limit, sc.noise()) == []


# --- the issue-12 targets, shortened (bench/estimation.py prints the full ones) ----------------

def _table(sc, iterations, check=True):
    s = sc.controller()
    record = simulate(sc, iterations, check=check)
    return record, trial_table(record.signals, Limits(s.kb1, s.kb2, sc.position_limit,
                                                      sc.velocity_limit))


@pytest.mark.parametrize("case", ["paper_case1", "paper_case2"])
def test_at_10_um_the_filter_keeps_every_barrier_and_constraint(case):
    record, rows = _table(_noisy(case, "kalman"), 20)
    assert sum(r["barrier_samples"] for r in rows) == 0
    assert all(r["margin_ks1"] > 0 and r["margin_ks2"] > 0 for r in rows)
    assert rows[19]["rms_e1_true"] <= 3e-5
    # the table's true error is the plant's own, not the law's
    e1_true = record.signals["x1"][19] - record.signals["x1r"][19]
    assert rows[19]["rms_e1_true"] == np.sqrt(np.mean(e1_true ** 2)) != rows[19]["rms_e1"]
    # ... where the raw samples cross the clamp (the precondition refuses that run)
    _, raw = _table(_noisy(case, "none"), 20, check=False)
    assert sum(r["barrier_samples"] for r in raw) > 0


def test_the_shipped_length_sensor_scenario_learns_inside_its_barriers():
    sc = load_scenario(paper_scenario_path("paper_case1_length_sensor"))
    assert (sc.controller().estimator, sc.controller().estimator_sensing) == ("kalman", "length")
    assert sc.controller().kb1 == 0.0048 and sc.controller().kb2 == 0.006
    _, rows = _table(sc, 20)
    assert sum(r["barrier_samples"] for r in rows) == 0
    assert all(r["margin_ks1"] > 0 and r["margin_ks2"] > 0 for r in rows)
    assert rows[19]["rms_e1_true"] <= 5e-5


def test_offline_plans_the_lead_in_from_the_first_measured_sample_as_pm_reference_does():
    sc = load_scenario(paper_scenario_path("paper_case1_length_sensor")).with_values(
        initial_state__mode="rest")
    first = np.random.default_rng(1).standard_normal(2) * [1e-5, 0.0]
    record = simulate(sc, 1)
    assert record.lead_in["x1r"][0] == 0.0 + first[0] != 0.0   # the quintic starts there
    # a plant on the orbit, measured within the alignment tolerance (5 sigma): no lead-in
    on_orbit = simulate(load_scenario(paper_scenario_path("paper_case1_length_sensor")), 1)
    assert on_orbit.lead_in == {}
    # ... and measured off it with a tolerance below the noise: a lead-in from the noise
    tight = sc.with_values(initial_state__mode="on_orbit", alignment__position_tolerance=1e-6)
    assert simulate(tight, 1).lead_in["x1r"][0] == pytest.approx(first[0])


def test_the_docs_results_table_is_what_the_bench_computes_at_iteration_20():
    """docs/estimation.md's table is bench/estimation.py's: its iteration-20 column, recomputed.

    Each row is rebuilt by the rules the page states (the controller is told the noise it
    runs at, the filter 1 um / 0.1 mm/s at noise 0; alignment tolerances 5 sigma; seed 1).
    """
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[2] / "docs" / "estimation.md").read_text()
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in page.splitlines() if re.match(r"\|\s+paper_case", line)]
    assert len(rows) == 15
    for case, sensing, kind, noise, *_, at20, _at100, _u in rows:
        um, mm_per_s = re.findall(r"[\d.]+", noise)
        position, velocity = float(f"{um}e-6"), float(f"{mm_per_s}e-3")  # the bench's floats
        told = (max(position, 1e-6), max(velocity, 1e-4)) if kind == "kalman" else \
            (position, velocity)
        sc = load_scenario(paper_scenario_path(case)).with_values(
            alignment__position_tolerance=max(5 * position, 1e-6),
            alignment__velocity_tolerance=max(5 * velocity, 1e-5),
            plant__noise__position_std=position, plant__noise__velocity_std=velocity,
            plant__noise__seed=1, estimator__kind=kind, estimator__position_std=told[0],
            estimator__velocity_std=told[1])
        assert sc.controller().estimator_sensing == ("length" if sensing == "length"
                                                     else "length_velocity")
        _, table = _table(sc, 20, check=False)
        assert f"{table[19]['rms_e1_true']:.3e}" == at20, (case, kind, noise)


def test_the_law_and_its_estimator_step_one_sample_period():
    """The Q-filter's dt and the estimator's model step are one sample period.

    They come from two places: ``sample_period`` given to the law (issue 12's learning
    branch) and ``settings.sample_period``, filled from ``sample_rate`` (the estimation
    branch).
    """
    sc = load_scenario(paper_scenario_path("paper_case1_length_sensor"))
    s = replace(sc.controller(), q_filter_cutoff_hz=20.0)
    BlfIlcLaw(s, 1000, sample_period=sc.dt)
    BlfIlcLaw(s, 1000, sample_period=1_000_000 * 1e-9)     # the supervisor's dt_ns * 1e-9
    with pytest.raises(ScenarioError, match=r"the law runs at sample_period = 0.002 s but the "
                                            r"estimator's model steps settings.sample_period "
                                            r"= 0.001 s"):
        BlfIlcLaw(s, 1000, sample_period=0.002)
    law = BlfIlcLaw(s, 1000, sample_period=sc.dt)
    with pytest.raises(ScenarioError, match="sample_period = 0.002 s"):
        law.update_settings(replace(s, sample_period=0.002))
    assert law.estimator is not None and law.settings.sample_period == sc.dt
    # without the estimator settings.sample_period is not used: nothing to agree on
    BlfIlcLaw(replace(s, estimator="none"), 500, sample_period=0.002)
