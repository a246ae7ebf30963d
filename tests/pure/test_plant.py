"""Plant models (paper (1), (2), Fig. 2) and the RK4 zero-order-hold simulator.

Pure logic, no rclpy.  Expected values come from the paper's formulas, closed
forms, or the RK4 stability polynomial -- never from running the code.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pm_description.numerics import ARRAY, SCALAR
from pm_description.plant import (STANDARD_GRAVITY, BenchmarkParameters, BenchmarkPlant,
                                  Friction, PhysicalParameters, PhysicalPlant,
                                  PlantSimulator)

P0_KPA = 338.536
SWITCH_U = 330.0 - 338.536  # u = P - P0 at P = 330 kPa (docs/paper_decisions.md, decision 5)


# -- Fig. 2: B(t), K(t) ------------------------------------------------------

def fig2_b_inflation(t):
    return 0.69 + 0.069 * math.sin(4.0 * math.pi * t)


def fig2_b_deflation(t):
    return 0.72 + 0.072 * math.sin(4.0 * math.pi * t)


def fig2_k_low(t):   # P <= 330 kPa
    return 5.27 + 0.53 * math.sin(4.0 * math.pi * t)


def fig2_k_high(t):  # P > 330 kPa
    return 4.01 + 0.4 * math.sin(4.0 * math.pi * t)


@pytest.mark.parametrize("t", [0.0, 0.05, 0.125, 0.31, 0.5, 0.77, 1.0, 2.43])
def test_benchmark_coefficients_equal_fig2_on_every_branch(t):
    plant = BenchmarkPlant()
    for inflating, high, b_ref, k_ref in [
        (True, True, fig2_b_inflation(t), fig2_k_high(t)),
        (True, False, fig2_b_inflation(t), fig2_k_low(t)),
        (False, True, fig2_b_deflation(t), fig2_k_high(t)),
        (False, False, fig2_b_deflation(t), fig2_k_low(t)),
    ]:
        damping, stiffness = plant.coefficients(t, inflating, high, SCALAR)
        assert damping == pytest.approx(b_ref, rel=1e-14, abs=1e-15)
        assert stiffness == pytest.approx(k_ref, rel=1e-14, abs=1e-15)


@pytest.mark.parametrize("t", [0.0, 0.1, 0.37, 0.9])
def test_benchmark_acceleration_is_model_2(t):
    """Model (2): x'' = -K x - B x' + (a x' + b x + c) u with a, b, c of Section V."""
    plant = BenchmarkPlant()
    a, b, c = 0.5e-4, 0.6e-2, 0.05
    rng = np.random.default_rng(7)
    for _ in range(20):
        x1, x2 = rng.uniform(-0.02, 0.02), rng.uniform(-0.15, 0.15)
        u = rng.uniform(-20.0, 20.0)
        inflating = bool(rng.integers(2))
        high = u > SWITCH_U
        b_ref = fig2_b_inflation(t) if inflating else fig2_b_deflation(t)
        k_ref = fig2_k_high(t) if high else fig2_k_low(t)
        expected = -k_ref * x1 - b_ref * x2 + (a * x2 + b * x1 + c) * u
        got = plant.accelerations(t, x1, x2, u, inflating, plant.is_high_pressure(u, SCALAR),
                                  SCALAR)
        assert got == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_k_branch_switches_at_330_kpa_both_sides():
    """P = P0 + u <= 330 kPa is the low-pressure branch, i.e. u <= -8.536 kPa."""
    plant = BenchmarkPlant()
    assert plant.params.stiffness_switch_u == pytest.approx(-8.536, abs=1e-12)
    for eps in (1e-9, 1e-6, 1e-3, 0.5):
        assert plant.is_high_pressure(-8.536 + eps, SCALAR)
        assert not plant.is_high_pressure(-8.536 - eps, SCALAR)
    assert not plant.is_high_pressure(-20.0, SCALAR)
    assert plant.is_high_pressure(0.0, SCALAR)  # P0 = 338.536 kPa > 330 kPa
    # Array backend agrees.
    u = np.array([-8.536 - 1e-6, -8.536 + 1e-6, -30.0, 0.0])
    np.testing.assert_array_equal(plant.is_high_pressure(u, ARRAY), [False, True, False, True])
    # Physical plant: same switch at 3.3e5 Pa.
    phys = PhysicalPlant()
    assert phys.is_high_pressure(-8.536 + 1e-6, SCALAR)
    assert not phys.is_high_pressure(-8.536 - 1e-6, SCALAR)


def test_k_branch_at_exactly_330_kpa_is_low_branch():
    plant = BenchmarkPlant()
    u = -8.536
    assert P0_KPA + u == 330.0  # the pressure is exactly the switch pressure
    assert not PhysicalPlant().is_high_pressure(u, SCALAR)  # physical plant: low branch
    assert not plant.is_high_pressure(u, SCALAR)


def test_k_branch_switch_through_the_simulator():
    """Stepping u just above/below -8.536 kPa integrates with K_high/K_low."""
    # a = b = c = 0: u acts only through the branch choice; B = 0 too.
    base = BenchmarkParameters(a=0.0, b=0.0, c=0.0, damping_inflation_mean=0.0,
                               damping_inflation_amplitude=0.0, damping_deflation_mean=0.0,
                               damping_deflation_amplitude=0.0,
                               stiffness_low_pressure_amplitude=0.0,
                               stiffness_high_pressure_amplitude=0.0)
    dt = 1e-3
    for u, k_expected in ((-8.536 + 1e-7, 4.01), (-8.536 - 1e-7, 5.27)):
        sim = PlantSimulator(BenchmarkPlant(base), dt, x1=0.01, x2=0.0)
        sim.step(u)
        # RK4 on x'' = -K x from (x1, 0): x1 -> x1 R_cos(z), z = K h^2,
        # with R_cos = 1 - z/2 + z^2/24 (exact RK4 polynomial for the harmonic oscillator).
        z = k_expected * dt * dt
        assert sim.x1 == pytest.approx(0.01 * (1.0 - z / 2.0 + z * z / 24.0), rel=1e-14)
        assert sim.x2 == pytest.approx(0.01 * (-k_expected * dt) * (1.0 - z / 6.0), rel=1e-13)


# -- inflation / deflation rule (docs/paper_decisions.md, decision 6) -------------------------

def _rk4_decay_factor(z):
    """RK4 stability polynomial R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24."""
    return 1.0 + z + z * z / 2.0 + z ** 3 / 6.0 + z ** 4 / 24.0


def test_inflation_deflation_rule_through_simulator():
    """u_k > u_{k-1}: inflation; u_k < u_{k-1}: deflation; equal: unchanged branch."""
    b_in, b_de = 0.69, 0.72
    params = BenchmarkParameters(a=0.0, b=0.0, c=0.0, damping_inflation_amplitude=0.0,
                                 damping_deflation_amplitude=0.0, stiffness_low_pressure_mean=0.0,
                                 stiffness_low_pressure_amplitude=0.0,
                                 stiffness_high_pressure_mean=0.0,
                                 stiffness_high_pressure_amplitude=0.0,
                                 damping_inflation_mean=b_in, damping_deflation_mean=b_de)
    dt = 0.01
    sim = PlantSimulator(BenchmarkPlant(params), dt, x1=0.0, x2=0.1)
    assert sim.inflating is True  # starts in inflation, u_{-1} = 0
    # (command, expected branch): first step 1.0 > 0 (u_{-1}) -> inflation.
    plan = [(1.0, True), (0.5, False), (0.5, False), (0.7, True), (0.7, True), (0.7, True),
            (-3.0, False), (-3.0, False), (2.0, True), (0.0, False)]
    x2 = 0.1
    for u, inflating in plan:
        sim.step(u)
        assert sim.inflating is inflating, (u, inflating)
        x2 *= _rk4_decay_factor(-(b_in if inflating else b_de) * dt)
        assert sim.x2 == pytest.approx(x2, rel=1e-13)
    # The two branches are distinguishable by more than the tolerance.
    assert abs(_rk4_decay_factor(-b_in * dt) - _rk4_decay_factor(-b_de * dt)) > 1e-4


def test_holding_zero_from_start_stays_in_inflation():
    sim = PlantSimulator(BenchmarkPlant(), 1e-3, x1=0.0, x2=0.0)
    for _ in range(5):
        sim.step(0.0)
        assert sim.inflating is True


def test_inflation_rule_batch_is_elementwise():
    sim = PlantSimulator(BenchmarkPlant(), 1e-3, x1=np.zeros(3), x2=np.zeros(3))
    sim.step(np.array([1.0, -1.0, 0.0]))
    np.testing.assert_array_equal(sim.inflating, [True, False, True])
    sim.step(np.array([1.0, -0.5, -2.0]))
    np.testing.assert_array_equal(sim.inflating, [True, True, False])


# -- RK4 against a closed form -------------------------------------------------

def _constant_coefficient_plant(b, k, c):
    params = BenchmarkParameters(
        a=0.0, b=0.0, c=c,
        damping_inflation_mean=b, damping_inflation_amplitude=0.0,
        damping_deflation_mean=b, damping_deflation_amplitude=0.0,
        stiffness_low_pressure_mean=k, stiffness_low_pressure_amplitude=0.0,
        stiffness_high_pressure_mean=k, stiffness_high_pressure_amplitude=0.0)
    return BenchmarkPlant(params)


def _exact_damped_oscillator(t, x10, x20, b, k, forcing):
    """Return the exact (x, x') of x'' + b x' + k x = forcing (underdamped).

    From x(0) = x10, x'(0) = x20.
    """
    xe = forcing / k
    lam = b / 2.0
    w = math.sqrt(k - lam * lam)
    A = x10 - xe
    Bc = (x20 + lam * A) / w
    e = math.exp(-lam * t)
    x = xe + e * (A * math.cos(w * t) + Bc * math.sin(w * t))
    v = e * ((-lam * A + w * Bc) * math.cos(w * t) + (-lam * Bc - w * A) * math.sin(w * t))
    return x, v


def test_rk4_converges_at_fourth_order_to_closed_form():
    b, k, c, u = 0.69, 5.27, 0.05, 2.0
    plant = _constant_coefficient_plant(b, k, c)
    x10, x20, t_end = 0.01, -0.05, 2.0
    x_ex, v_ex = _exact_damped_oscillator(t_end, x10, x20, b, k, c * u)
    errors = []
    for substeps in (1, 2, 4, 8):
        dt = 0.1
        sim = PlantSimulator(plant, dt, x1=x10, x2=x20, substeps=substeps)
        for _ in range(round(t_end / dt)):
            sim.step(u)
        errors.append(math.hypot(sim.x1 - x_ex, sim.x2 - v_ex))
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(len(errors) - 1)]
    for p in orders:
        assert 3.7 < p < 4.3, (errors, orders)
    # At the controller's 1 kHz the integration error is negligible.
    sim = PlantSimulator(plant, 1e-3, x1=x10, x2=x20)
    for _ in range(2000):
        sim.step(u)
    assert abs(sim.x1 - x_ex) < 1e-12 and abs(sim.x2 - v_ex) < 1e-11


def test_simulator_time_is_step_count_times_dt():
    sim = PlantSimulator(BenchmarkPlant(), 1e-3, t0=0.25)
    for _ in range(1234):
        sim.step(0.0)
    assert sim.t == 0.25 + 1234 * 1e-3


def test_simulator_refuses_bad_dt_and_substeps():
    with pytest.raises(ValueError, match="dt"):
        PlantSimulator(BenchmarkPlant(), 0.0)
    with pytest.raises(ValueError, match="dt"):
        PlantSimulator(BenchmarkPlant(), float("nan"))
    with pytest.raises(ValueError, match="substeps"):
        PlantSimulator(BenchmarkPlant(), 1e-3, substeps=0)
    with pytest.raises(ValueError, match="substeps"):
        PlantSimulator(BenchmarkPlant(), 1e-3, substeps=1.5)


# -- physical model (1) ----------------------------------------------------------

def test_physical_equilibrium_holds():
    """K(P0) x0 = F(P0) - M g with the Section V coefficients (P0 > 330 kPa branch)."""
    p = PhysicalParameters()
    p0 = 338536.0
    k_p0 = 0.011 * p0 + 1.8e4           # P0 > 3.3e5 Pa
    f_p0 = 0.0022 * p0 - 202.32
    m = 35.0 / STANDARD_GRAVITY
    x0 = p.equilibrium_contraction()
    assert k_p0 * x0 == pytest.approx(f_p0 - m * STANDARD_GRAVITY, rel=1e-13)
    assert x0 == pytest.approx((f_p0 - 35.0) / k_p0, rel=1e-14)
    # At x = 0, x' = 0, u = 0 the physical plant is at rest.
    plant = PhysicalPlant()
    for inflating in (True, False):
        acc = plant.accelerations(0.0, 0.0, 0.0, 0.0, inflating,
                                  plant.is_high_pressure(0.0, SCALAR), SCALAR)
        assert abs(acc) < 1e-12


def test_physical_normalized_reduction_reproduces_model_1():
    """In P0's K branch, (1) in x = x_s - x0, u = P - P0 (kPa) is exactly (2).

    With B = (B1 P0 + B0)/M, K = (K1 P0 + K0)/M, a = -B1/M, b = -K1/M, c = (F1 - K1 x0)/M.

    This pins the sign of c: the paper prints c = (F1 + K1 x0)/M.
    """
    plant = PhysicalPlant()
    p = plant.params
    m = p.mass
    rng = np.random.default_rng(3)
    for inflating in (True, False):
        n = p.normalized(inflating)
        b1 = 2.27e-4 if inflating else 3.2e-3
        b0 = 2435.0 if inflating else 2522.0
        # Independent recomputation of the reduction (pressures in Pa, per kPa for a, b, c).
        x0 = n.x0
        assert n.B == pytest.approx((b1 * 338536.0 + b0) / m, rel=1e-13)
        assert n.K == pytest.approx((0.011 * 338536.0 + 1.8e4) / m, rel=1e-13)
        assert n.a == pytest.approx(-b1 / m * 1000.0, rel=1e-13)
        assert n.b == pytest.approx(-0.011 / m * 1000.0, rel=1e-13)
        assert n.c == pytest.approx((0.0022 - 0.011 * x0) / m * 1000.0, rel=1e-13)
        for _ in range(200):
            x1 = rng.uniform(-0.02, 0.02)
            x2 = rng.uniform(-0.15, 0.15)
            u = rng.uniform(-8.5, 40.0)  # P0 + u > 330 kPa: P0's K branch
            high = plant.is_high_pressure(u, SCALAR)
            assert high
            acc = plant.accelerations(0.0, x1, x2, u, inflating, high, SCALAR)
            reduced = -n.K * x1 - n.B * x2 + (n.a * x2 + n.b * x1 + n.c) * u
            # Both are sums of O(100) m/s^2 terms that cancel: compare to that scale.
            assert acc == pytest.approx(reduced, abs=1e-9)
            # The paper's printed c = (F1 + K1 x0)/M does not reproduce (1).
            c_paper = (0.0022 + 0.011 * x0) / m * 1000.0
            wrong = -n.K * x1 - n.B * x2 + (n.a * x2 + n.b * x1 + c_paper) * u
            if abs(u) > 1.0:
                assert abs(wrong - acc) > 1e-3


def test_physical_gain_positive_property_2():
    n = PhysicalParameters().normalized()
    assert n.c > 0.0
    plant = PhysicalPlant()
    for x1 in (-0.02, 0.0, 0.02):
        for x2 in (-0.15, 0.0, 0.15):
            assert plant.gain(x1, x2) > 0.0


# -- friction ----------------------------------------------------------------------

def test_friction_lipschitz_bound_holds_on_random_samples():
    rng = np.random.default_rng(11)
    for _ in range(50):
        fr = Friction(coulomb=rng.uniform(-0.5, 0.5), viscous=rng.uniform(-2.0, 2.0),
                      velocity_scale=rng.uniform(0.001, 0.1))
        bound = abs(fr.coulomb) / fr.velocity_scale + abs(fr.viscous)
        assert fr.lipschitz_bound() == pytest.approx(bound, rel=1e-15)
        plant = BenchmarkPlant(BenchmarkParameters(), fr)
        xa = rng.uniform(-0.2, 0.2, size=200)
        xb = xa + rng.normal(scale=rng.choice([1e-4, 1e-2, 0.1]), size=200)

        def d(v):
            # friction part only: acceleration with and without friction, same state
            with_f = plant.accelerations(0.3, 0.0, v, 0.0, True, True, ARRAY)
            without = BenchmarkPlant().accelerations(0.3, 0.0, v, 0.0, True, True, ARRAY)
            return with_f - without
        diff = np.abs(d(xa) - d(xb))
        assert np.all(diff <= bound * np.abs(xa - xb) * (1 + 1e-9) + 1e-15)


def test_friction_lipschitz_bound_is_tight_at_zero_velocity():
    fr = Friction(coulomb=0.2, viscous=0.5, velocity_scale=0.01)
    plant = BenchmarkPlant(BenchmarkParameters(), fr)
    h = 1e-7
    d = [plant.accelerations(0.0, 0.0, v, 0.0, True, True, SCALAR)
         - BenchmarkPlant().accelerations(0.0, 0.0, v, 0.0, True, True, SCALAR)
         for v in (-h, h)]
    slope = abs(d[1] - d[0]) / (2 * h)
    assert slope == pytest.approx(fr.lipschitz_bound(), rel=1e-6)
    # and friction opposes motion
    assert d[1] < 0.0 < d[0]


def test_friction_off_by_default():
    assert not Friction().enabled
    assert Friction().lipschitz_bound() == 0.0


# -- batch integration ---------------------------------------------------------------

@pytest.mark.parametrize("plant", [BenchmarkPlant(),
                                   BenchmarkPlant(friction=Friction(0.1, 0.2, 0.01)),
                                   PhysicalPlant()])
@pytest.mark.parametrize("substeps", [1, 3])
def test_batch_integration_equals_scalar_integration(plant, substeps):
    rng = np.random.default_rng(5)
    s = 6
    x1 = rng.uniform(-0.015, 0.015, size=s)
    x2 = rng.uniform(-0.1, 0.1, size=s)
    scale = 1.0 if plant.name == "benchmark" else 0.05
    commands = rng.uniform(-15.0, 15.0, size=(300, s)) * scale
    commands[50:60] = commands[49]  # held commands: the "unchanged" branch
    commands[100:110, 0] = -8.536 - 1e-3  # both K branches
    batch = PlantSimulator(plant, 1e-3, x1=x1, x2=x2, substeps=substeps)
    singles = [PlantSimulator(plant, 1e-3, x1=float(x1[j]), x2=float(x2[j]), substeps=substeps)
               for j in range(s)]
    for row in commands:
        batch.step(row)
        for j, sim in enumerate(singles):
            sim.step(float(row[j]))
    for j, sim in enumerate(singles):
        np.testing.assert_allclose(batch.x1[j], sim.x1, rtol=1e-15, atol=1e-18)
        np.testing.assert_allclose(batch.x2[j], sim.x2, rtol=1e-15, atol=1e-18)
        assert bool(batch.inflating[j]) is sim.inflating
    assert batch.t == singles[0].t


def test_sup_coefficients_of_benchmark():
    p = BenchmarkParameters()
    assert p.sup_stiffness() == pytest.approx(5.27 + 0.53)
    assert p.sup_damping() == pytest.approx(0.72 + 0.072)
    # a shifted copy keeps its own sup
    q = replace(p, stiffness_high_pressure_mean=7.0)
    assert q.sup_stiffness() == pytest.approx(7.4)
