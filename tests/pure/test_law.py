"""The BLF-ILC law (4)-(6), sigma, sigma' and the tangent BLF (8).

Every expected value is written here from the paper as corrected by
docs/paper_decisions.md (decisions 1, 2, 3, 8, 9), independently of law.py.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pm_description.plant import BenchmarkPlant, PlantSimulator
from pm_description.scenario import ControllerSettings, ScenarioError
from pm_description.trajectory import sinusoid
from pm_ilc_controller.buffers import LearningBuffers
from pm_ilc_controller.law import (BlfIlcLaw, LawSample, settings_from_arrays,
                                   stabilizing_function, stabilizing_function_derivative,
                                   tangent_blf)

PI = math.pi
CASE1 = ControllerSettings()  # Section V gains, kb1 = 0.0048, kb2 = 0.006


# -- independent formulas ---------------------------------------------------------

def sigma_hand(e1, x2r, k1, kb1):
    return x2r - math.cos(PI * e1 * e1 / (2 * kb1 * kb1)) ** 2 * k1 * e1


def sigma_dot_hand(e1, e2, x2r_dot, k1, kb1):
    """Return d sigma/dt by hand: d/dt [x2r - cos^2(phi) k1 e1], phi = pi e1^2/(2 kb1^2).

    With e1' = e2:
    = x2r' - k1 (cos^2(phi) e2 + e1 d/dt cos^2(phi)),
    d/dt cos^2(phi) = -2 cos(phi) sin(phi) phi',  phi' = pi e1 e2 / kb1^2.
    """
    phi = PI * e1 * e1 / (2 * kb1 * kb1)
    dphi = PI * e1 * e2 / (kb1 * kb1)
    dcos2 = -2.0 * math.cos(phi) * math.sin(phi) * dphi
    return x2r_dot - k1 * (math.cos(phi) ** 2 * e2 + e1 * dcos2)


def sigma_dot_paper_eq7(e1, e2, x2r_dot, k1, kb1):
    """(7) exactly as printed (with k_{b,i} read as k_{b,1})."""
    phi = PI * e1 * e1 / (2 * kb1 * kb1)
    return (x2r_dot - k1 * math.cos(phi) ** 2 * e2
            + k1 * e1 * e1 / (kb1 * kb1) * math.sin(phi) * e2)


def sgn(v):
    return (v > 0) - (v < 0)


def hand_law(s: ControllerSettings, x1, x2, x1r, x2r, x2r_dot, u_prev, th_prev,
             switch=None, literal=False):
    """Compute (4)-(6) from the paper and docs/paper_decisions.md, decisions 2 and 3 (no clamp)."""
    e1, e2 = x1 - x1r, x2 - x2r
    c1 = math.cos(PI * e1 ** 2 / (2 * s.kb1 ** 2)) ** 2
    sigma = x2r - c1 * s.k1 * e1
    sdot = sigma_dot_hand(e1, e2, x2r_dot, s.k1, s.kb1)
    gamma = x2 - sigma
    c2 = math.cos(PI * gamma ** 2 / (2 * s.kb2 ** 2)) ** 2
    clip = lambda v, b: min(max(v, -b), b)  # noqa: E731
    u_ilc = clip(u_prev, s.u_ilc_bound) - s.p * gamma / c2                      # (5)
    th1 = clip(th_prev[0], s.theta_bound[0]) + s.q * gamma * e1 / c2            # (6)
    th2 = clip(th_prev[1], s.theta_bound[1]) + s.q * gamma * e2 / c2
    sg = sgn(gamma) if switch is None else switch(gamma)
    norm_e = math.hypot(e1, e2)
    if not literal:
        u_r = -(s.alpha * abs(u_ilc) * sg * norm_e
                + s.beta * sg * norm_e
                + abs(th1 * e1 + th2 * e2) * sg
                + abs(x2r_dot - sdot) * sg
                + s.k2 * gamma * c2
                + abs(e1) * sg * c2 / c1) / s.g_min
    else:  # (4) as printed: no |.| on (x2r' - sigma'), |theta^T| Delta f, e1 sgn(e1 gamma2)
        u_r = -(s.alpha * abs(u_ilc) * sg * norm_e
                + s.beta * sg * norm_e
                + (abs(th1) * e1 + abs(th2) * e2) * sg
                + (x2r_dot - sdot) * sg
                + s.k2 * gamma * c2
                + e1 * sgn(e1 * gamma) * c2 / c1) / s.g_min
    return dict(e1=e1, e2=e2, sigma=sigma, sigma_dot=sdot, gamma2=gamma, u_ilc=u_ilc,
                theta_hat_1=th1, theta_hat_2=th2, u_r=u_r, u=u_ilc + u_r)


def one_sample_law(settings, u_prev=0.0, th_prev=(0.0, 0.0), samples=2):
    buffers = LearningBuffers(np.full(samples, u_prev), np.tile(th_prev, (samples, 1)), 1)
    law = BlfIlcLaw(settings, samples, initial_buffers=buffers)
    law.start_iteration()
    return law


def copy_sample(out: LawSample) -> dict:
    return {k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v)
            for k, v in out.as_dict().items()}


# -- sigma and sigma' (docs/paper_decisions.md, decision 1) ---------------------------------------

def _smooth_path(t, kb1):
    """Return a smooth error path staying inside |e1| < 0.8 kb1, and a reference."""
    e1 = 0.55 * kb1 * math.sin(3.0 * t) + 0.2 * kb1 * math.cos(7.0 * t)
    e2 = 0.55 * kb1 * 3.0 * math.cos(3.0 * t) - 0.2 * kb1 * 7.0 * math.sin(7.0 * t)
    x1r = 0.015 * math.sin(2 * PI * t)
    x2r = 0.015 * 2 * PI * math.cos(2 * PI * t)
    x2r_dot = -0.015 * (2 * PI) ** 2 * math.sin(2 * PI * t)
    return e1, e2, x1r, x2r, x2r_dot


@pytest.mark.parametrize("t", np.linspace(0.05, 2.0, 17))
def test_stabilizing_function_derivative_is_d_sigma_dt(t):
    k1, kb1, h = 10.0, 0.0048, 1e-6

    def sigma_at(tt):
        e1, _e2, _x1r, x2r, _a = _smooth_path(tt, kb1)
        return float(stabilizing_function(e1, x2r, k1, kb1))
    fd = (sigma_at(t + h) - sigma_at(t - h)) / (2 * h)
    e1, e2, _x1r, x2r, x2r_dot = _smooth_path(t, kb1)
    assert float(stabilizing_function(e1, x2r, k1, kb1)) == pytest.approx(
        sigma_hand(e1, x2r, k1, kb1), rel=1e-14, abs=1e-17)
    got = float(stabilizing_function_derivative(e1, e2, x2r_dot, k1, kb1))
    assert got == pytest.approx(fd, rel=1e-6, abs=1e-9)
    assert got == pytest.approx(sigma_dot_hand(e1, e2, x2r_dot, k1, kb1), rel=1e-12, abs=1e-15)


@pytest.mark.parametrize("use_step", [False, True])
def test_law_sigma_dot_is_central_difference_of_law_sigma(use_step):
    """Drive the law itself on a synthetic state path (x1 = x1r + e1, x2 = x2r + e2)."""
    h = 1e-6
    for t in np.linspace(0.1, 1.9, 10):
        values = []
        law = BlfIlcLaw(CASE1, 3)
        law.start_iteration()
        for k, tt in enumerate((t - h, t, t + h)):
            e1, e2, x1r, x2r, x2r_dot = _smooth_path(tt, CASE1.kb1)
            if use_step:
                out = law.step(k, x1r + e1, x2r + e2, x1r, x2r, x2r_dot)
            else:
                out = law.alignment_step(x1r + e1, x2r + e2, x1r, x2r, x2r_dot)
            values.append(copy_sample(out))
        fd = (values[2]["sigma"] - values[0]["sigma"]) / (2 * h)
        assert values[1]["sigma_dot"] == pytest.approx(fd, rel=1e-6, abs=1e-9)


def test_paper_equation_7_is_not_the_derivative():
    """docs/paper_decisions.md, decision 1: (7) as printed is not d sigma/dt.

    It misses pi and has sin(phi) for sin(2 phi); it disagrees with the finite
    difference far beyond the FD tolerance.
    """
    k1, kb1, h = 10.0, 0.0048, 1e-7
    worst = 0.0
    for t in np.linspace(0.05, 2.0, 40):
        def sigma_at(tt):
            e1, _e2, _x1r, x2r, _a = _smooth_path(tt, kb1)
            return sigma_hand(e1, x2r, k1, kb1)
        fd = (sigma_at(t + h) - sigma_at(t - h)) / (2 * h)
        e1, e2, _x1r, _x2r, x2r_dot = _smooth_path(t, kb1)
        ours = float(stabilizing_function_derivative(e1, e2, x2r_dot, k1, kb1))
        assert abs(ours - fd) < 1e-6 * (1 + abs(fd))
        worst = max(worst, abs(sigma_dot_paper_eq7(e1, e2, x2r_dot, k1, kb1) - fd))
    assert worst > 1e-3  # 3+ orders of magnitude above the FD tolerance
    # A single point, by hand: e1 = 0.7 kb1, e2 = 0.05 m/s.
    e1, e2 = 0.7 * kb1, 0.05
    phi = PI * 0.49 / 2
    ours = -k1 * e2 * (math.cos(phi) ** 2 - PI * 0.49 * math.sin(2 * phi))
    assert float(stabilizing_function_derivative(e1, e2, 0.0, k1, kb1)) == pytest.approx(ours)
    paper = sigma_dot_paper_eq7(e1, e2, 0.0, k1, kb1)
    assert abs(paper - ours) > 0.5


# -- tangent BLF (8) ----------------------------------------------------------------

def test_tangent_blf_value():
    kb = 0.006
    for r in (0.0, 0.1, 0.5, 0.9):
        g = r * kb
        assert float(tangent_blf(g, kb)) == pytest.approx(
            kb * kb / PI * math.tan(PI * g * g / (2 * kb * kb)), rel=1e-14, abs=1e-300)
    assert float(tangent_blf(0.5 * kb, kb)) == pytest.approx(kb * kb / PI * math.tan(PI / 8))
    assert float(tangent_blf(-0.5 * kb, kb)) == float(tangent_blf(0.5 * kb, kb))


def test_tangent_blf_goes_to_infinity_at_the_barrier():
    kb = 0.0045
    values = [float(tangent_blf(kb * (1 - eps), kb)) for eps in (1e-2, 1e-4, 1e-6, 1e-8)]
    assert all(b > a * 50 for a, b in zip(values, values[1:]))
    # near the barrier: tan(pi/2 (1 - 2 eps)) ~ 1/(pi eps)
    assert values[-1] == pytest.approx(kb * kb / PI / (PI * 1e-8), rel=1e-4)
    assert math.isinf(float(tangent_blf(kb, kb)))
    assert math.isinf(float(tangent_blf(-1.5 * kb, kb)))
    np.testing.assert_array_equal(np.isinf(tangent_blf(np.array([0.5, 1.0, 2.0]) * kb, kb)),
                                  [False, True, True])


def test_tangent_blf_tends_to_quadratic_remark_4():
    gamma = 0.003
    errors = []
    for kb in (0.01, 0.1, 1.0, 10.0):
        v = float(tangent_blf(gamma, kb))
        errors.append(abs(v - gamma * gamma / 2) / (gamma * gamma / 2))
    # tan x = x + x^3/3: relative error = (pi^2/12) (gamma/kb)^4
    assert errors[-1] < 1e-12
    assert errors[0] == pytest.approx(PI ** 2 / 12 * (gamma / 0.01) ** 4, rel=0.05)
    assert all(b < a for a, b in zip(errors, errors[1:]))


# -- the robust part (4) by hand -------------------------------------------------------

SAMPLE = dict(x1r=0.01, x2r=0.05, x2r_dot=-0.4)


def _sample_state(s, e1=0.002, gamma=-0.003, **ref):
    """Return a state with the given e1 and gamma2.

    gamma2 = x2 - sigma, with the law's sigma: beyond the clamp ratio cos^2(phi1) is
    held at its clamp value (see law.py).
    """
    ref = {**SAMPLE, **ref}
    x1 = ref["x1r"] + e1
    if abs(e1) < s.barrier_clamp_ratio * s.kb1:
        sigma = sigma_hand(e1, ref["x2r"], s.k1, s.kb1)
    else:
        sigma = ref["x2r"] - math.cos(PI / 2 * s.barrier_clamp_ratio ** 2) ** 2 * s.k1 * e1
    x2 = sigma + gamma
    return x1, x2, ref["x1r"], ref["x2r"], ref["x2r_dot"]


def test_robust_part_matches_hand_computation():
    s = replace(CASE1, beta=0.3)
    u_prev, th_prev = 12.0, (-4.0, -0.5)
    state = _sample_state(s)
    exp = hand_law(s, *state, u_prev, th_prev)
    # the sample exercises every absolute value of docs/paper_decisions.md, decision 2
    assert exp["gamma2"] < 0 < exp["e1"]                       # e1 gamma2 < 0
    assert SAMPLE["x2r_dot"] - exp["sigma_dot"] < 0            # x2r' - sigma' < 0
    assert exp["e2"] < 0                                       # |theta|^T Df != |theta^T Df|
    law = one_sample_law(s, u_prev, th_prev)
    out = law.step(0, *state)
    for key, value in exp.items():
        assert getattr(out, key) == pytest.approx(value, rel=1e-12, abs=1e-15), key
    # The literal (4) (no absolute values) gives a different u_r here.
    literal = hand_law(s, *state, u_prev, th_prev, literal=True)
    assert abs(literal["u_r"] - out.u_r) > 1.0
    # u = u_ilc + u_r
    assert out.u == pytest.approx(out.u_ilc + out.u_r, rel=1e-15)
    assert not out.barrier_reached
    assert out.margin_e1 == pytest.approx(1 - abs(exp["e1"]) / s.kb1)
    assert out.margin_gamma2 == pytest.approx(1 - abs(exp["gamma2"]) / s.kb2)


@pytest.mark.parametrize("e1,gamma,x2r_dot", [(0.0015, 0.002, 0.3), (-0.003, 0.004, -0.5),
                                              (-0.001, -0.005, 0.0), (0.0, 0.001, 0.1),
                                              (0.0031, 0.0, -0.2)])
def test_robust_part_matches_hand_computation_many_signs(e1, gamma, x2r_dot):
    s = replace(CASE1, beta=0.05)
    state = _sample_state(s, e1=e1, gamma=gamma, x2r_dot=x2r_dot)
    exp = hand_law(s, *state, -7.0, (3.0, 0.2))
    out = one_sample_law(s, -7.0, (3.0, 0.2)).step(0, *state)
    for key in ("u_r", "u_ilc", "u", "sigma", "sigma_dot", "gamma2", "theta_hat_1",
                "theta_hat_2"):
        assert getattr(out, key) == pytest.approx(exp[key], rel=1e-12, abs=1e-14), key


def test_robust_part_pushes_gamma2_back():
    """The robust part g u_r has the sign opposite to gamma2 (the purpose of (4), proof (13))."""
    for gamma in (-0.004, -1e-4, 1e-4, 0.004):
        out = one_sample_law(CASE1).step(0, *_sample_state(CASE1, gamma=gamma))
        assert out.u_r * gamma < 0


# -- learning laws (5), (6) with projection -----------------------------------------------

def test_learning_laws_with_projection():
    s = CASE1  # u_bar = 30 kPa, theta_bar = (10, 1)
    u_prev = np.array([50.0, -50.0, 10.0, 30.5])
    th_prev = np.array([[-20.0, 5.0], [20.0, -5.0], [3.0, 0.5], [-10.5, -1.0]])
    law = BlfIlcLaw(s, 4, initial_buffers=LearningBuffers(u_prev, th_prev, 7))
    law.start_iteration()
    states = [_sample_state(s, e1=0.001, gamma=0.002), _sample_state(s, e1=-0.002, gamma=-0.001),
              _sample_state(s, e1=0.0005, gamma=0.004), _sample_state(s, e1=0.0, gamma=0.0)]
    outs = []
    for k, st in enumerate(states):
        out = law.step(k, *st)
        exp = hand_law(s, *st, float(u_prev[k]), tuple(th_prev[k]))
        e1, e2, gamma = exp["e1"], exp["e2"], exp["gamma2"]
        c2 = math.cos(PI * gamma ** 2 / (2 * s.kb2 ** 2)) ** 2
        clip_u = float(np.clip(u_prev[k], -30.0, 30.0))
        assert out.u_ilc == pytest.approx(clip_u - s.p * gamma / c2, rel=1e-13, abs=1e-14)
        assert out.theta_hat_1 == pytest.approx(
            float(np.clip(th_prev[k, 0], -10, 10)) + s.q * gamma * e1 / c2, rel=1e-13, abs=1e-14)
        assert out.theta_hat_2 == pytest.approx(
            float(np.clip(th_prev[k, 1], -1, 1)) + s.q * gamma * e2 / c2, rel=1e-13, abs=1e-14)
        assert out.u_r == pytest.approx(exp["u_r"], rel=1e-12, abs=1e-14)
        outs.append((out.u_ilc, out.theta_hat_1, out.theta_hat_2))
    buffers = law.finish_iteration()
    assert buffers.iteration == 8
    np.testing.assert_array_equal(buffers.u_ilc, [o[0] for o in outs])
    np.testing.assert_array_equal(buffers.theta_hat, [[o[1], o[2]] for o in outs])
    # The clip values sit exactly on the bounds at k = 0, 1 (gamma = 0 at k = 3).
    assert buffers.u_ilc[3] == 30.0 and tuple(buffers.theta_hat[3]) == (-10.0, -1.0)


def test_zero_initial_buffers_give_pure_feedback_first_iteration():
    s = CASE1
    st = _sample_state(s, e1=0.001, gamma=0.002)
    out = BlfIlcLaw(s, 2)
    out.start_iteration()
    o = out.step(0, *st)
    c2 = math.cos(PI * 0.002 ** 2 / (2 * s.kb2 ** 2)) ** 2
    assert o.u_ilc == pytest.approx(-s.p * 0.002 / c2, rel=1e-9)


# -- boundary layer (docs/paper_decisions.md, decision 9) -----------------------------------------

def test_boundary_layer_is_continuous_and_sign_jumps():
    s_sign = replace(CASE1, beta=0.1)
    s_layer = replace(s_sign, switching="boundary_layer", boundary_layer_width=0.0006)
    eps = 1e-10
    u_r = {}
    for name, s in (("sign", s_sign), ("layer", s_layer)):
        for side in (-1, 1):
            out = one_sample_law(s, 5.0, (2.0, 0.3)).step(
                0, *_sample_state(s, e1=0.0015, gamma=side * eps))
            u_r[name, side] = out.u_r
    # Boundary layer: continuous through gamma2 = 0 (difference O(eps)).
    assert abs(u_r["layer", 1] - u_r["layer", -1]) < 1e-5
    # Sign: jumps by 2 M / g_min, M the switched magnitude at gamma2 = 0.
    exp0 = hand_law(s_sign, *_sample_state(s_sign, e1=0.0015, gamma=0.0), 5.0, (2.0, 0.3),
                    switch=lambda g: 1.0)
    k2_part = 0.0  # k2 gamma2 cos^2 vanishes at gamma2 = 0
    magnitude = -exp0["u_r"] * s_sign.g_min - k2_part
    assert magnitude > 0
    jump = u_r["sign", -1] - u_r["sign", 1]
    assert jump == pytest.approx(2 * magnitude / s_sign.g_min, rel=1e-6)
    assert jump > 1.0


def test_boundary_layer_saturation_value():
    s = replace(CASE1, switching="boundary_layer", boundary_layer_width=0.0006)
    for gamma in (0.0003, -0.00015, 0.0012, -0.004):
        st = _sample_state(s, e1=-0.001, gamma=gamma)
        exp = hand_law(s, *st, 1.0, (0.5, 0.1),
                       switch=lambda g: min(max(g / 0.0006, -1.0), 1.0))
        out = one_sample_law(s, 1.0, (0.5, 0.1)).step(0, *st)
        assert out.u_r == pytest.approx(exp["u_r"], rel=1e-12)


# -- barrier handling (docs/paper_decisions.md, decision 8) ---------------------------------------

def _all_finite(out):
    return all(np.all(np.isfinite(np.asarray(v, dtype=float))) for v in out.as_dict().values())


@pytest.mark.parametrize("ratio", [1.0 + 1e-12, 1.000001, 1.02, 1.3, math.sqrt(2.0), 2.0, 10.0])
def test_e1_at_or_beyond_barrier_is_finite_flagged_and_keeps_sign(ratio):
    s = CASE1
    e1 = ratio * s.kb1
    inside = one_sample_law(s).step(0, *_sample_state(s, e1=0.98 * s.kb1, gamma=0.001))
    inside = copy_sample(inside)
    out = one_sample_law(s).step(0, *_sample_state(s, e1=e1, gamma=0.001))
    assert _all_finite(out)
    assert out.barrier_reached
    assert out.margin_e1 <= 0.0
    assert out.margin_e1 == pytest.approx(1.0 - ratio)
    # The stabilizing term -cos^2 k1 e1 keeps the sign of -e1 just inside and outside.
    assert (SAMPLE["x2r"] - inside["sigma"]) > 0 and (SAMPLE["x2r"] - out.sigma) > 0
    # Beyond the clamp, cos^2(phi1) is held at its clamp value (the formula does not
    # "come back" as cos^2 does past the barrier): sigma = x2r - cos^2(phi_c) k1 e1.
    c_clamp = math.cos(PI / 2 * s.barrier_clamp_ratio ** 2) ** 2
    assert out.sigma == pytest.approx(SAMPLE["x2r"] - c_clamp * s.k1 * e1, rel=1e-12)
    raw = math.cos(PI * e1 ** 2 / (2 * s.kb1 ** 2)) ** 2
    if ratio >= 1.3:
        assert raw > 10 * c_clamp  # the raw formula would have silently changed meaning
    # sigma' is the derivative of the clamped sigma: x2r' - k1 e2 cos^2(phi_c)
    assert out.sigma_dot == pytest.approx(SAMPLE["x2r_dot"] - s.k1 * out.e2 * c_clamp, rel=1e-12)
    # the robust part keeps pushing gamma2 > 0 down, as inside
    assert out.u_r < 0 and inside["u_r"] < 0


@pytest.mark.parametrize("ratio", [1.0 + 1e-9, 1.05, 1.3, math.sqrt(2.0), 3.0])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_gamma2_at_or_beyond_barrier_is_finite_flagged_and_keeps_sign(ratio, sign):
    s = CASE1
    u_prev = 4.0
    inside = copy_sample(one_sample_law(s, u_prev).step(
        0, *_sample_state(s, e1=0.001, gamma=sign * 0.98 * s.kb2)))
    out = one_sample_law(s, u_prev).step(0, *_sample_state(s, e1=0.001, gamma=sign * ratio * s.kb2))
    assert _all_finite(out)
    assert out.barrier_reached
    assert out.margin_gamma2 <= 0.0
    assert out.margin_gamma2 == pytest.approx(1.0 - ratio, abs=1e-12)
    # learning term -p gamma2 / cos^2: same sign as -gamma2 inside and outside, and it does
    # not collapse past the barrier (the raw 1/cos^2 is 1 at ratio sqrt(2)).
    term_in = inside["u_ilc"] - u_prev
    term_out = out.u_ilc - u_prev
    assert term_in * sign < 0 and term_out * sign < 0
    assert abs(term_out) >= abs(term_in)
    c_clamp = math.cos(PI / 2 * s.barrier_clamp_ratio ** 2) ** 2
    assert term_out == pytest.approx(-s.p * out.gamma2 / c_clamp, rel=1e-12)
    raw_term = -s.p * out.gamma2 / math.cos(PI * out.gamma2 ** 2 / (2 * s.kb2 ** 2)) ** 2
    if ratio == math.sqrt(2.0):
        assert abs(raw_term) * 100 < abs(term_out)
    # robust part keeps its sign
    assert out.u_r * sign < 0 and inside["u_r"] * sign < 0


def test_inside_barrier_not_flagged():
    out = one_sample_law(CASE1).step(0, *_sample_state(CASE1, e1=0.999 * CASE1.kb1,
                                                       gamma=0.999 * CASE1.kb2))
    assert not out.barrier_reached
    assert out.margin_e1 > 0 and out.margin_gamma2 > 0


@pytest.mark.parametrize("bad", ["x1", "x2", "x1r", "x2r", "x2r_dot"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_input_raises(bad, value):
    args = dict(zip(("x1", "x2", "x1r", "x2r", "x2r_dot"), _sample_state(CASE1)))
    args[bad] = value
    law = one_sample_law(CASE1)
    with pytest.raises(ValueError, match="non-finite"):
        law.step(0, **args)
    with pytest.raises(ValueError, match="non-finite"):
        law.alignment_step(**args)
    # nothing was recorded: sample 0 is still expected
    law.step(0, *_sample_state(CASE1))


def test_non_finite_input_raises_in_batch():
    s = settings_from_arrays(CASE1, kb1=[0.0048, 0.0038])
    law = BlfIlcLaw(s, 2, batch_shape=(2,))
    law.start_iteration()
    with pytest.raises(ValueError, match="non-finite"):
        law.step(0, np.array([0.0, np.nan]), np.zeros(2), 0.0, 0.0, 0.0)


# -- alignment step -------------------------------------------------------------------

def test_alignment_step_is_the_law_from_zero_learned_terms_and_stores_nothing():
    """alignment_step: (4)-(6) with u_ilc_{i-1} = 0, theta_hat_{i-1} = 0 (as iteration 1).

    The learning buffers stay untouched.
    """
    buffers = LearningBuffers(np.full(3, 2.0), np.full((3, 2), 0.5), 4)
    law = BlfIlcLaw(CASE1, 3, initial_buffers=buffers)
    st = _sample_state(CASE1, e1=0.001, gamma=0.002)
    out = law.alignment_step(*st)
    exp = hand_law(CASE1, *st, 0.0, (0.0, 0.0))
    for key in ("u", "u_ilc", "u_r", "theta_hat_1", "theta_hat_2", "sigma", "gamma2"):
        assert getattr(out, key) == pytest.approx(exp[key], rel=1e-12, abs=1e-15), key
    assert out.u_ilc < 0  # -p gamma2 / cos^2: the barrier term is active during the lead-in
    assert law.finished is buffers
    np.testing.assert_array_equal(law.finished.u_ilc, 2.0)
    law.start_iteration()
    law.alignment_step(*st)
    law.step(0, *st)  # alignment steps do not advance the sample counter


# -- batch form -------------------------------------------------------------------------

@pytest.mark.parametrize("switching", ["sign", "boundary_layer"])
def test_batch_law_equals_scalar_laws_over_a_closed_loop(switching):
    arrays = dict(kb1=[0.0048, 0.0038, 0.0045, 0.005], kb2=[0.006, 0.0045, 0.005, 0.0055],
                  p=[100.0, 100.0, 50.0, 150.0], q=[100.0, 80.0, 100.0, 120.0],
                  k2=[50.0, 50.0, 40.0, 60.0], beta=[0.0, 0.1, 0.0, 0.2],
                  boundary_layer_width=[0.0006, 0.0003, 0.001, 0.0006])
    base = replace(CASE1, switching=switching)
    batch_settings = settings_from_arrays(base, **arrays)
    n_sets = 4
    ref = sinusoid(0.015, 1.0, 1000.0)
    plant = BenchmarkPlant()
    batch_law = BlfIlcLaw(batch_settings, ref.samples, batch_shape=(n_sets,))
    laws = [BlfIlcLaw(replace(base, **{k: v[j] for k, v in arrays.items()}), ref.samples)
            for j in range(n_sets)]
    x10, x20 = float(ref.x1[0]), float(ref.x2[0])
    batch_sim = PlantSimulator(plant, ref.dt, np.full(n_sets, x10), np.full(n_sets, x20))
    sims = [PlantSimulator(plant, ref.dt, x10, x20) for _ in range(n_sets)]
    worst = 0.0
    for _ in range(2):
        batch_law.start_iteration()
        for law in laws:
            law.start_iteration()
        for k in range(ref.samples):
            rk = (float(ref.x1[k]), float(ref.x2[k]), float(ref.x2_dot[k]))
            bo = copy_sample(batch_law.step(k, batch_sim.x1, batch_sim.x2, *rk))
            for j, (law, sim) in enumerate(zip(laws, sims)):
                so = law.step(k, sim.x1, sim.x2, *rk)
                for key, value in so.as_dict().items():
                    b = bo[key][j]
                    if key == "barrier_reached":
                        assert bool(b) == bool(value)
                    else:
                        worst = max(worst, abs(float(b) - float(value)) / (1 + abs(float(value))))
                sim.step(so.u)
            batch_sim.step(bo["u"])
        bb = batch_law.finish_iteration()
        for j, law in enumerate(laws):
            sb = law.finish_iteration()
            np.testing.assert_allclose(bb.u_ilc[j], sb.u_ilc, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(bb.theta_hat[j], sb.theta_hat, rtol=1e-12, atol=1e-12)
    assert worst < 1e-12
    assert batch_law.completed_iterations == 2


def test_batch_law_rejects_mismatched_buffers():
    s = settings_from_arrays(CASE1, kb1=[0.0048, 0.0038])
    with pytest.raises(ValueError, match="batch"):
        BlfIlcLaw(s, 5, batch_shape=(2,), initial_buffers=LearningBuffers.zeros(5))
    with pytest.raises(ValueError, match="samples"):
        BlfIlcLaw(CASE1, 5, initial_buffers=LearningBuffers.zeros(6))


# -- iteration bookkeeping -------------------------------------------------------------

def test_step_out_of_order_raises():
    law = BlfIlcLaw(CASE1, 4)
    law.start_iteration()
    st = _sample_state(CASE1)
    with pytest.raises(IndexError, match="out of order"):
        law.step(1, *st)
    law.step(0, *st)
    with pytest.raises(IndexError, match="out of order"):
        law.step(0, *st)
    with pytest.raises(IndexError, match="out of order"):
        law.step(2, *st)
    law.step(1, *st)


def test_finish_iteration_with_missing_samples_raises():
    law = BlfIlcLaw(CASE1, 4)
    with pytest.raises(RuntimeError, match="without start_iteration"):
        law.finish_iteration()
    law.start_iteration()
    st = _sample_state(CASE1)
    law.step(0, *st)
    law.step(1, *st)
    with pytest.raises(RuntimeError, match="2 of 4"):
        law.finish_iteration()
    assert law.completed_iterations == 0


def test_unfinished_iteration_is_discarded():
    s = CASE1
    n = 3
    law = BlfIlcLaw(s, n)
    st = [_sample_state(s, e1=0.001 * k, gamma=0.001) for k in range(n)]
    law.start_iteration()
    for k in range(n):
        law.step(k, *st[k])
    first = law.finish_iteration()
    assert first.iteration == 1
    # Start iteration 2, step two samples with very different states, abandon it.
    law.start_iteration()
    law.step(0, *_sample_state(s, e1=-0.003, gamma=-0.005))
    law.step(1, *_sample_state(s, e1=-0.003, gamma=-0.005))
    # Start again: it learns from the last *finished* buffers.
    law.start_iteration()
    assert law.completed_iterations == 1
    for k in range(n):
        out = law.step(k, *st[k])
        exp = hand_law(s, *st[k], float(first.u_ilc[k]), tuple(first.theta_hat[k]))
        assert out.u_ilc == pytest.approx(exp["u_ilc"], rel=1e-13)
        assert out.theta_hat_1 == pytest.approx(exp["theta_hat_1"], rel=1e-13)
    second = law.finish_iteration()
    assert second.iteration == 2


def test_update_settings_refused_mid_iteration():
    law = BlfIlcLaw(CASE1, 2)
    law.start_iteration()
    st = _sample_state(CASE1)
    law.step(0, *st)
    with pytest.raises(RuntimeError, match="between iterations"):
        law.update_settings(replace(CASE1, p=50.0))
    assert law.settings.p == 100.0
    law.step(1, *st)
    law.finish_iteration()
    law.update_settings(replace(CASE1, p=50.0))
    law.start_iteration()
    out = law.step(0, *st)
    exp = hand_law(replace(CASE1, p=50.0), *st, float(law.finished.u_ilc[0]),
                   tuple(law.finished.theta_hat[0]))
    assert out.u_ilc == pytest.approx(exp["u_ilc"], rel=1e-13)


def test_update_settings_refuses_bad_settings():
    law = BlfIlcLaw(CASE1, 2)
    with pytest.raises(ScenarioError, match="gains.k2"):
        law.update_settings(replace(CASE1, k2=-1.0))
    assert law.settings == CASE1


def test_constructor_refusals():
    with pytest.raises(ValueError, match="samples_per_iteration"):
        BlfIlcLaw(CASE1, 1)
    with pytest.raises(ValueError, match="batch_shape"):
        BlfIlcLaw(CASE1, 4, batch_shape=(2, 2))
    with pytest.raises(ScenarioError, match="switching"):
        BlfIlcLaw(replace(CASE1, switching="sat"), 4)
    with pytest.raises(ScenarioError, match="clamp_ratio"):
        BlfIlcLaw(replace(CASE1, barrier_clamp_ratio=1.0), 4)
