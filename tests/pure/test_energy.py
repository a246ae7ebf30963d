"""The composite energy E_i(T) of (9): closed forms, finite differences, the plant's rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pm_description.numerics import ARRAY
from pm_description.plant import PlantSimulator
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.simulation import simulate
from pm_ilc_tools.energy import composite_energy, inflation_branches, model_terms, trial_energy

KB1, KB2, P, Q, K1, K2 = 0.0048, 0.006, 100.0, 100.0, 10.0, 50.0


def _energy(e1_end, gamma2_end, u_ilc, u_d, g_r, theta_hat, theta, dt=1e-3, **kw):
    return composite_energy([1] * len(e1_end), e1_end, gamma2_end, KB1, KB2, u_ilc, u_d, g_r,
                            theta_hat, theta, P, Q, dt, **kw)


def _zeros(iterations=1, n=1000):
    return np.zeros((iterations, n)), np.zeros(n), np.ones(n), np.zeros((iterations, n, 2))


def test_the_barrier_terms_are_the_tangent_blf_of_8_in_closed_form():
    u, u_d, g, th = _zeros()
    e1, g2 = 0.3 * KB1, -0.9 * KB2
    out = _energy([e1], [g2], u, u_d, g, th, th)
    assert out.v1_e1[0] == pytest.approx(KB1 ** 2 / math.pi * math.tan(math.pi * e1 ** 2
                                                                       / (2 * KB1 ** 2)))
    assert out.v1_gamma2[0] == pytest.approx(KB2 ** 2 / math.pi
                                             * math.tan(math.pi * g2 ** 2 / (2 * KB2 ** 2)))
    assert out.v2[0] == 0.0 and out.v3[0] == 0.0
    assert out.total[0] == out.v1_e1[0] + out.v1_gamma2[0]


def test_the_blf_derivative_is_the_term_of_10_by_finite_differences():
    # d/de1 [kb^2/pi tan(pi e1^2 / (2 kb^2))] = e1 / cos^2(pi e1^2 / (2 kb^2)), used in (10)
    u, u_d, g, th = _zeros()
    h = 1e-9
    for ratio in (0.1, 0.5, 0.9):
        e1 = ratio * KB1
        up = _energy([e1 + h], [0.0], u, u_d, g, th, th).v1_e1[0]
        down = _energy([e1 - h], [0.0], u, u_d, g, th, th).v1_e1[0]
        exact = e1 / math.cos(math.pi * e1 ** 2 / (2 * KB1 ** 2)) ** 2
        assert (up - down) / (2 * h) == pytest.approx(exact, rel=1e-6)


def test_the_blf_tends_to_the_quadratic_as_the_barrier_recedes():
    # Remark 4: kb -> inf gives V -> gamma^2 / 2
    u, u_d, g, th = _zeros()
    gamma = 0.004
    out = composite_energy([1], [gamma], [0.0], 1e3, 1e3, u, u_d, g, th, th, P, Q, 1e-3)
    assert out.v1_e1[0] == pytest.approx(0.5 * gamma ** 2, rel=1e-9)


def test_at_or_past_a_barrier_the_energy_is_infinite():
    u, u_d, g, th = _zeros(2)
    out = _energy([KB1, 0.0], [0.0, 1.2 * KB2], u, u_d, g, th, th)
    assert np.isinf(out.v1_e1[0]) and np.isinf(out.v1_gamma2[1])
    assert np.isinf(out.total).all()


def test_the_learning_and_estimation_integrals_in_closed_form():
    n, dt, g_r, c = 1000, 1e-3, 0.05, 2.5
    t = np.arange(n) * dt
    u_d = np.cos(2 * np.pi * t)
    u_ilc = (u_d + c * np.sin(2 * np.pi * t))[None, :]
    # sum of sin^2 over whole periods is n/2 exactly: V2 = g_r c^2 (n dt / 2) / (2 p)
    theta = np.broadcast_to([-5.0, -0.7], (1, n, 2))
    theta_hat = np.broadcast_to([-4.0, -0.5], (1, n, 2))
    out = _energy([0.0], [0.0], u_ilc, u_d, np.full(n, g_r), theta_hat, theta, dt)
    assert out.v2[0] == pytest.approx(g_r * c ** 2 * (n * dt / 2) / (2 * P), rel=1e-12)
    assert out.v3[0] == pytest.approx((1.0 ** 2 + 0.2 ** 2) * n * dt / (2 * Q), rel=1e-12)


def test_the_dissipation_of_26_in_closed_form():
    n, dt = 1000, 1e-3
    u, u_d, g, th = _zeros(1, n)
    e1, g2 = np.full((1, n), 1e-3), np.full((1, n), -2e-3)
    out = _energy([0.0], [0.0], u, u_d, g, th, th, dt, k1=K1, k2=K2, e1=e1, gamma2=g2)
    assert out.dissipation[0] == pytest.approx((K1 * 1e-6 + K2 * 4e-6) * n * dt, rel=1e-12)


def test_unrecorded_samples_are_left_out_and_an_unknown_theta_leaves_e_unknown():
    n = 4
    u_ilc = np.array([[1.0, np.nan, 1.0, 1.0]])
    theta_hat = np.zeros((1, n, 2))
    out = _energy([0.0], [0.0], u_ilc, np.zeros(n), np.ones(n), theta_hat,
                  np.full((1, n, 2), np.nan), dt=1.0)
    assert out.v2[0] == pytest.approx(3.0 / (2 * P))
    assert np.isnan(out.v3[0]) and np.isnan(out.total[0])


def test_bad_gains_are_refused_naming_them():
    u, u_d, g, th = _zeros()
    with pytest.raises(ValueError, match="q = 0.0"):
        composite_energy([1], [0.0], [0.0], KB1, KB2, u, u_d, g, th, th, P, 0.0, 1e-3)


def test_the_inflation_branch_is_the_simulators_rule():
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    sim = PlantSimulator(scenario.plant(), 1e-3)
    rng = np.random.default_rng(3)
    u = np.round(rng.normal(size=200), 1)  # rounded: equal neighbours keep the branch
    seen = []
    for value in u.tolist():
        sim.step(value)
        seen.append(sim.inflating)
    assert inflation_branches(u).tolist() == seen


def test_theta_is_the_benchmark_plants_own_dynamics():
    # theta^T f + g u must be the plant's acceleration on the branch model_terms picked
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    plant, reference = scenario.plant(), scenario.reference()
    n = reference.samples
    u = 5.0 * np.sin(2 * np.pi * reference.times)[None, :] - 3.0
    _u_d, g_r, theta = model_terms(scenario, u)
    inflating = inflation_branches(u[0])
    t = reference.times
    x1, x2 = reference.x1, reference.x2
    expected = plant.accelerations(t, x1, x2, u[0], inflating,
                                   plant.is_high_pressure(u[0], ARRAY), ARRAY)
    got = theta[0, :, 0] * x1 + theta[0, :, 1] * x2 + g_r * u[0]
    assert theta.shape == (1, n, 2)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)


def test_the_offline_trials_energy_parts_follow_the_learning():
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    record = simulate(scenario, 5)
    out = trial_energy(scenario, range(1, 6), record.signals)
    assert np.isfinite(out.total).all()
    # the learning error V2 shrinks as u_ilc approaches u_r (Fig. 6)
    assert (np.diff(out.v2) < 0).all()
    assert out.dissipation[0] > out.dissipation[-1] > 0.0


def test_a_scenario_whose_model_cannot_be_built_leaves_v2_and_v3_unknown(monkeypatch):
    from pm_description.scenario import ScenarioError

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    record = simulate(scenario, 2)

    def refuse(self):
        raise ScenarioError("plant.model 'x' is not known")

    monkeypatch.setattr(type(scenario), "plant", refuse)
    out = trial_energy(scenario, [1, 2], record.signals)
    assert np.isnan(out.v2).all() and np.isnan(out.v3).all() and np.isnan(out.total).all()
    assert np.isfinite(out.v1_e1).all() and np.isfinite(out.dissipation).all()
