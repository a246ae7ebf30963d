"""The baseline controllers (P-type ILC, PD feedback), the law factory and ``pm_ilc_compare``.

Expected values are written here by hand from the laws' definitions
(``pm_ilc_controller/baselines.py`` module docstring), independently of the
code: the PD output in closed form, the P-type update over iterations with
known errors, and the convergence rate / error level each baseline's frozen-
coefficient analysis predicts on the paper's benchmark.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pm_description.plant import BenchmarkPlant, PlantSimulator
from pm_description.scenario import (LAWS, SCHEMA, ControllerSettings, ScenarioError,
                                     load_scenario, paper_scenario_path, parse_scenario)
from pm_description.trajectory import sinusoid
from pm_ilc_tools import compare_cli
from pm_ilc_controller.baselines import (LAW_CLASSES, PdFeedbackLaw, PdIlcLaw, PTypeIlcLaw,
                                         describe_law, make_law)
from pm_ilc_controller.buffers import LearningBuffers
from pm_ilc_controller.law import BlfIlcLaw, IterativeLaw, settings_from_arrays
from pm_ilc_controller.preconditions import check_preconditions
from pm_ilc_controller.simulation import simulate
from support.scenarios import case

ROOT = Path(__file__).resolve().parents[2]
PI = math.pi
PD = replace(ControllerSettings(), law="pd")
PILC = replace(ControllerSettings(), law="p_ilc")
# Fig. 2 / Section V: K in 4.01 +- 0.4 (P > 330 kPa) and 5.27 +- 0.53, B in 0.69 +- 0.069
# (inflation) and 0.72 +- 0.072, g = a x2 + b x1 + c with c = 0.05 (+-0.2 % over the box).
K_RANGE = (4.01 - 0.4, 5.27 + 0.53)
B_RANGE = (0.69 - 0.069, 0.72 + 0.072)
C = 0.05


def sigma_hand(e1, x2r, k1, kb1):
    return x2r - math.cos(PI * e1 * e1 / (2 * kb1 * kb1)) ** 2 * k1 * e1


def fundamental(e1: np.ndarray) -> np.ndarray:
    """|1 Hz Fourier coefficient| of e1, per iteration (one period = one row)."""
    n = e1.shape[1]
    return np.abs(e1 @ np.exp(-2j * PI * np.arange(n) / n)) * 2 / n


def rms(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(a ** 2, axis=1))


# -- PD: closed form ---------------------------------------------------------------------

def test_pd_output_is_minus_kp_e1_minus_kd_e2_and_reports_sigma_gamma2_as_blf():
    s = replace(PD, pd_kp=8000.0, pd_kd=900.0)
    x1r, x2r, acc = 0.01, 0.05, -0.3
    e1, e2 = 0.0002, 0.001
    law = make_law(s, 3)
    assert isinstance(law, PdFeedbackLaw)
    law.start_iteration()
    out = law.step(0, x1r + e1, x2r + e2, x1r, x2r, acc)
    assert out.u == pytest.approx(-(8000.0 * 0.0002 + 900.0 * 0.001), rel=1e-14)  # -2.5 kPa
    assert out.u_r == out.u and out.u_ilc == 0.0
    assert out.theta_hat_1 == 0.0 and out.theta_hat_2 == 0.0
    sigma = sigma_hand(e1, x2r, s.k1, s.kb1)
    gamma2 = x2r + e2 - sigma
    assert out.sigma == pytest.approx(sigma, rel=1e-14)
    assert out.gamma2 == pytest.approx(gamma2, rel=1e-13)
    assert out.margin_e1 == pytest.approx(1 - e1 / s.kb1, rel=1e-14)
    assert out.margin_gamma2 == pytest.approx(1 - abs(gamma2) / s.kb2, rel=1e-13)
    assert not out.barrier_reached  # gamma2 = 0.003 m/s < kb2 = 0.006
    # the BLF law reports the same sigma, sigma' and gamma2 for the same sample
    blf = BlfIlcLaw(ControllerSettings(), 3)
    ref = blf.alignment_step(x1r + e1, x2r + e2, x1r, x2r, acc)
    law.start_iteration()
    out = law.step(0, x1r + e1, x2r + e2, x1r, x2r, acc)
    for key in ("e1", "e2", "sigma", "sigma_dot", "gamma2", "margin_e1", "margin_gamma2"):
        assert getattr(out, key) == getattr(ref, key), key
    # past the barrier: reported, not enforced (the feedback stays -(kp e1 + kd e2))
    out = law.step(1, x1r + e1, x2r + 0.02, x1r, x2r, acc)
    assert out.barrier_reached and out.barrier_clamped and out.margin_gamma2 < 0
    assert out.u == pytest.approx(-(8000.0 * 0.0002 + 900.0 * 0.02), rel=1e-14)


def test_pd_leaves_the_learning_buffers_unchanged_and_tracks_the_lead_in():
    n = 4
    buffers = LearningBuffers(np.array([1.0, -2.0, 3.0, 0.5]), np.full((n, 2), 0.25), 3)
    law = make_law(PD, n, initial_buffers=buffers)
    st = (0.001, 0.002, 0.0, 0.0, 0.0)
    out = law.alignment_step(*st)
    assert out.u == pytest.approx(-(PD.pd_kp * 0.001 + PD.pd_kd * 0.002), rel=1e-14)
    assert law.finished is buffers
    law.start_iteration()
    law.step(0, *st)
    law.hold_until(2)
    law.step(2, *st)
    law.step(3, *st)
    after = law.finish_iteration()
    assert after.iteration == 4 and law.completed_iterations == 4
    np.testing.assert_array_equal(after.u_ilc, buffers.u_ilc)
    np.testing.assert_array_equal(after.theta_hat, buffers.theta_hat)


# -- P-type ILC: the update equation by hand ------------------------------------------------

def run_iteration(law, e2, x1=0.0):
    """One iteration on states x1 (fixed), x2 = e2 (reference at rest): returns the u applied."""
    law.start_iteration()
    applied = [law.step(k, x1, float(v), 0.0, 0.0, 0.0).u for k, v in enumerate(e2)]
    return np.array(applied), law.finish_iteration()


def test_p_ilc_update_over_iterations_with_known_errors():
    """u_i(k) = proj(u_{i-1}(k)) - L e2_{i-1}(k+1), u_1 = 0, e2_{i-1}(N) = e2_i(0) (alignment)."""
    L, u_bar, n = 7.0, 0.025, 4
    s = replace(PILC, p_ilc_gain=L, u_ilc_bound=u_bar)
    law = make_law(s, n)
    assert isinstance(law, PTypeIlcLaw)
    e2 = {1: np.array([0.002, -0.001, 0.004, 0.003]),
          2: np.array([-0.003, 0.0005, 0.002, -0.006]),
          3: np.array([0.001, 0.001, -0.002, 0.0])}
    clip = lambda v: min(max(v, -u_bar), u_bar)  # noqa: E731

    def lead(i, k):  # e2_i(k+1), with sample N of iteration i = sample 0 of iteration i+1
        return e2[i][k + 1] if k + 1 < n else e2[i + 1][0]

    u1_hand = np.zeros(n)
    u2_hand = np.array([clip(u1_hand[k]) - L * lead(1, k) for k in range(n)])
    u3_hand = np.array([clip(u2_hand[k]) - L * lead(2, k) for k in range(n)])
    assert np.any(np.abs(u2_hand) > u_bar)  # the projection acts in iteration 3
    u1, _ = run_iteration(law, e2[1])
    u2, b2 = run_iteration(law, e2[2])
    u3, b3 = run_iteration(law, e2[3])
    np.testing.assert_allclose(u1, u1_hand, rtol=0, atol=1e-16)
    np.testing.assert_allclose(u2, u2_hand, rtol=1e-14, atol=1e-17)
    np.testing.assert_allclose(u3, u3_hand, rtol=1e-14, atol=1e-17)
    # what the buffers keep: the next iteration's input, its last sample still without
    # -L e2_i(N) (added once sample 0 of the next iteration is measured); theta_hat = 0
    np.testing.assert_allclose(b2.u_ilc[:-1], u3_hand[:-1], rtol=1e-14)
    assert b2.u_ilc[-1] == pytest.approx(clip(u2_hand[-1]), rel=1e-14)
    assert b3.iteration == 3 and not np.any(b3.theta_hat)
    # no feedback: u = u_ilc, u_r = 0
    law.start_iteration()
    out = law.step(0, 0.0, 0.01, 0.0, 0.0, 0.0)
    assert out.u_r == 0.0 and out.u == out.u_ilc


def test_p_ilc_resumes_from_saved_buffers_and_learns_nothing_where_unmeasured():
    L, n = 5.0, 5
    stored = np.array([1.0, 2.0, -3.0, 4.0, 0.5])
    law = make_law(replace(PILC, p_ilc_gain=L), n,
                   initial_buffers=LearningBuffers(stored, np.zeros((n, 2)), 6))
    law.start_iteration()
    e2 = [0.01, 0.02, 0.03, 0.04, 0.05]
    applied = [law.step(0, 0.0, e2[0], 0.0, 0.0, 0.0).u]
    assert law.hold_until(3) == 2          # samples 1 and 2 never measured
    applied += [law.step(k, 0.0, e2[k], 0.0, 0.0, 0.0).u for k in (3, 4)]
    # resumed after iteration 6: the last sample gets -L e2(0), the first error of this run
    assert applied == pytest.approx([1.0, 4.0, 0.5 - L * 0.01], rel=1e-14)
    buffers = law.finish_iteration()
    assert buffers.iteration == 7
    expected = [1.0, 2.0,                  # the lead errors e2(1), e2(2) were never seen
                -3.0 - L * 0.04,           # e2(3) -> sample 2
                4.0 - L * 0.05,            # e2(4) -> sample 3
                0.5 - L * 0.01]            # provisional last sample: proj(u(N-1))
    np.testing.assert_allclose(buffers.u_ilc, expected, rtol=1e-14)


def test_p_ilc_alignment_step_is_no_input_and_an_abandoned_iteration_is_discarded():
    n = 3
    law = make_law(PILC, n, initial_buffers=LearningBuffers(np.full(n, 2.0), np.zeros((n, 2)), 2))
    out = law.alignment_step(0.003, 0.01, 0.0, 0.0, 0.0)
    assert out.u == 0.0 and out.u_ilc == 0.0
    law.start_iteration()
    law.step(0, 0.0, 0.5, 0.0, 0.0, 0.0)   # a large first error, then abandoned
    law.start_iteration()
    applied = [law.step(k, 0.0, 0.001, 0.0, 0.0, 0.0).u for k in range(n)]
    assert applied == pytest.approx([2.0, 2.0, 2.0 - PILC.p_ilc_gain * 0.001], rel=1e-14)


@pytest.mark.parametrize("settings", [PILC, PD], ids=["p_ilc", "pd"])
def test_baselines_keep_the_bookkeeping_rules(settings):
    law = make_law(settings, 4)
    with pytest.raises(RuntimeError, match="outside an iteration"):
        law.step(0, 0.0, 0.0, 0.0, 0.0, 0.0)
    law.start_iteration()
    with pytest.raises(IndexError, match="out of order"):
        law.step(1, 0.0, 0.0, 0.0, 0.0, 0.0)
    law.step(0, 0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(RuntimeError, match="1 of 4"):
        law.finish_iteration()
    with pytest.raises(RuntimeError, match="between iterations"):
        law.update_settings(settings)
    with pytest.raises(ValueError, match="non-finite"):
        law.step(1, float("nan"), 0.0, 0.0, 0.0, 0.0)


def test_the_laws_share_one_bookkeeping():
    """Share, don't copy: iteration and buffer bookkeeping live in IterativeLaw only."""
    shared = ("start_iteration", "finish_iteration", "_set_finished", "update_settings",
              "completed_iterations", "visited")
    for cls in (BlfIlcLaw, PTypeIlcLaw, PdFeedbackLaw, PdIlcLaw):
        assert issubclass(cls, IterativeLaw)
        for name in shared:
            assert name not in vars(cls), f"{cls.__name__} redefines {name}"
    assert tuple(LAW_CLASSES) == LAWS == ("blf_ilc", "p_ilc", "pd", "pd_ilc")


# -- batch form ---------------------------------------------------------------------------

@pytest.mark.parametrize("law_name,arrays", [
    ("p_ilc", dict(p_ilc_gain=[14.0, 8.0, 20.0], u_ilc_bound=[30.0, 5.0, 12.0],
                   kb2=[0.006, 0.0045, 0.005])),
    ("pd", dict(pd_kp=[1.0e4, 5.0e3, 2.0e4], pd_kd=[1.2e3, 600.0, 2.0e3],
                kb1=[0.0048, 0.0038, 0.004])),
])
def test_batch_baseline_equals_scalar_laws_over_a_closed_loop(law_name, arrays):
    base = replace(ControllerSettings(), law=law_name)
    n_sets = 3
    ref = sinusoid(0.015, 1.0, 1000.0)
    plant = BenchmarkPlant()
    batch = make_law(settings_from_arrays(base, **arrays), ref.samples, batch_shape=(n_sets,))
    laws = [make_law(replace(base, **{k: v[j] for k, v in arrays.items()}), ref.samples)
            for j in range(n_sets)]
    x10, x20 = float(ref.x1[0]), float(ref.x2[0])
    batch_sim = PlantSimulator(plant, ref.dt, np.full(n_sets, x10), np.full(n_sets, x20))
    sims = [PlantSimulator(plant, ref.dt, x10, x20) for _ in range(n_sets)]
    worst = 0.0
    for _ in range(3):
        batch.start_iteration()
        for law in laws:
            law.start_iteration()
        for k in range(ref.samples):
            rk = (float(ref.x1[k]), float(ref.x2[k]), float(ref.x2_dot[k]))
            bo = {key: np.array(v, copy=True) for key, v in
                  batch.step(k, batch_sim.x1, batch_sim.x2, *rk).as_dict().items()}
            for j, (law, sim) in enumerate(zip(laws, sims)):
                so = law.step(k, sim.x1, sim.x2, *rk)
                for key, value in so.as_dict().items():
                    b = np.broadcast_to(bo[key], (n_sets,))[j]
                    if key in ("barrier_reached", "barrier_clamped"):
                        assert bool(b) == bool(value), key
                    else:
                        worst = max(worst, abs(float(b) - float(value)) / (1 + abs(float(value))))
                sim.step(so.u)
            batch_sim.step(bo["u"])
        bb = batch.finish_iteration()
        for j, law in enumerate(laws):
            np.testing.assert_allclose(bb.u_ilc[j], law.finish_iteration().u_ilc, rtol=1e-12,
                                       atol=1e-12)
    assert worst < 1e-12
    if law_name == "p_ilc":
        assert np.any(bb.u_ilc != 0.0)  # it learned something


# -- on the benchmark: what the analysis predicts ------------------------------------------

def contraction(L, omega, K, B, g):
    """|1 - L G(j w)| with G(s) = g s / (s^2 + B s + K), the frozen map du -> e2."""
    s = 1j * omega
    return abs(1.0 - L * g * s / (s * s + B * s + K))


def frozen_range(fn):
    values = [fn(K, B, g) for K in np.linspace(*K_RANGE, 12) for B in np.linspace(*B_RANGE, 8)
              for g in (0.9975 * C, 1.0025 * C)]
    return min(values), max(values)


@pytest.fixture(scope="module")
def p_ilc_40():
    return simulate(case(controller__law="p_ilc"), 40)


def test_p_ilc_converges_at_the_rate_its_analysis_predicts(p_ilc_40):
    """The fundamental of e1 shrinks by rho(2 pi) = |1 - L G(j 2 pi)| per iteration.

    That holds once iteration 1's open-loop swing has died out (exp(-B t/2): ~1e-3 by
    iteration 20).
    """
    L = PILC.p_ilc_gain
    lo, hi = frozen_range(lambda K, B, g: contraction(L, 2 * PI, K, B, g))
    assert 0.985 < lo < hi < 0.995  # the plant allows no fast P-type learning here
    c = fundamental(p_ilc_40.signals["e1"])
    measured = (c[39] / c[19]) ** (1 / 20)
    assert lo - 0.001 <= measured <= hi + 0.001
    r = rms(p_ilc_40.signals["e1"])
    assert r[39] < r[19] < r[0]
    # ... and L = B/c is where the frozen rate is best (the gain the scenario ships)
    best = [contraction(x, 2 * PI, 4.5, 0.7, C) for x in (0.5 * L, L, 1.5 * L)]
    assert best[1] < min(best[0], best[2])


def test_p_ilc_diverges_above_2B_over_g_and_the_check_refuses_it():
    sc = case(controller__law="p_ilc")
    limit = 2 * B_RANGE[0] / (C + 0.5e-4 * 0.15 + 0.6e-2 * 0.02)   # 2 B_min / g_sup
    assert limit == pytest.approx(24.78, abs=0.01)
    assert frozen_range(lambda K, B, g: contraction(2 * limit, 2 * PI, K, B, g))[0] > 1.0
    record = simulate(sc.with_values(p_ilc__gain=2 * limit), 20, check=False)
    r = rms(record.signals["e1"])
    assert r[19] > 5 * r[0]
    with pytest.raises(ScenarioError) as exc:
        simulate(sc.with_values(p_ilc__gain=30.0), 1)
    assert (f"p_ilc.gain = 30 must be < 2 B_min / g_sup = 2 x 0.621 / 0.0501275 = "
            f"{limit:.6g} kPa s/m") in str(exc.value)


def test_the_classic_lifted_condition_is_not_enough_under_alignment():
    """L = 1/(c dt): |1 - L g dt| ~ 0 < 1, yet without a reset the learning diverges.

    The error grows every iteration and the law's command leaves the valve's range (the
    valve clips it, so the plant stays finite, far outside the constraints).
    """
    L = 1.0 / (C * 1e-3)
    assert abs(1 - L * C * 1e-3) < 1
    sc = case(controller__law="p_ilc", p_ilc__gain=L)
    record = simulate(sc, 4, check=False)
    r = rms(record.signals["e1"])
    assert np.all(np.diff(r) > 0) and r[3] > 100 * r[0]
    valve = sc.valve()
    assert np.max(np.abs(record.signals["u"][1:])) > valve.max_pressure / 1000.0
    assert np.max(np.abs(record.signals["x1"][3])) > 10 * sc.position_limit


def test_pd_does_not_learn_and_leaves_the_error_its_closed_loop_predicts():
    """e1 = -x1r D(jw) / (K + g kp - w^2 + j (B + g kd) w) at the fundamental, every iteration."""
    record = simulate(case(controller__law="pd"), 20)
    r = rms(record.signals["e1"])
    assert r[19] == pytest.approx(r[1], rel=1e-3)
    assert np.ptp(r[1:]) < 1e-3 * r[1]
    w = 2 * PI

    def predicted_rms(K, B, g):
        d = K - w * w + 1j * B * w
        dcl = K + g * PD.pd_kp - w * w + 1j * (B + g * PD.pd_kd) * w
        return 0.015 * abs(d / dcl) / math.sqrt(2)
    lo, hi = frozen_range(predicted_rms)
    assert 0.9 * lo <= r[19] <= 1.1 * hi
    assert not np.any(record.signals["u_ilc"])
    assert np.all(np.abs(record.signals["x1"]) < 0.02)  # it stays inside the constraints


# -- settings, scenario, preconditions -------------------------------------------------------

def test_make_law_picks_by_controller_law_and_refuses_an_unknown_one():
    assert type(make_law(ControllerSettings(), 3)) is BlfIlcLaw   # the paper's law by default
    assert type(make_law(PILC, 3)) is PTypeIlcLaw
    assert type(make_law(PD, 3)) is PdFeedbackLaw
    with pytest.raises(ScenarioError, match=r"controller.law = 'pid' must be one of "
                                            r"blf_ilc, p_ilc, pd"):
        make_law(replace(PD, law="pid"), 3)
    assert describe_law(PD).startswith("PD feedback law (baseline, no learning)")
    assert "L=14 kPa s/m" in describe_law(PILC)
    assert describe_law(ControllerSettings()).startswith("BLF-ILC law: p=100")
    # what runs in front of the law and after it is said when it is on, nothing when off
    assert ";" not in describe_law(ControllerSettings())
    filtered = ControllerSettings(estimator="kalman", estimator_sensing="length",
                                  q_filter_cutoff_hz=20.0, forgetting=0.01)
    assert describe_law(filtered).endswith(
        "; state from a steady-state Kalman filter (length only); Q-filter 20 Hz, order 2; "
        "forgetting 0.01")


def test_scenario_refuses_an_unknown_law_naming_the_choices():
    text = "pm_ilc_controller:\n  ros__parameters:\n    controller: {law: pid}\n"
    with pytest.raises(ScenarioError, match=re.escape(
            "controller.law = 'pid' must be one of blf_ilc, p_ilc, pd")):
        parse_scenario(text)
    with pytest.raises(ScenarioError, match="must be one of blf_ilc, p_ilc, pd"):
        case(controller__law="ilc")
    assert case(controller__law="pd").controller().law == "pd"


def test_new_parameters_are_in_the_schema_and_the_shipped_files_keep_the_paper_law():
    specs = {s.name: s for s in SCHEMA}
    assert specs["controller.law"].choices == LAWS and specs["controller.law"].default == "blf_ilc"
    assert (specs["p_ilc.gain"].unit, specs["pd.kp"].unit, specs["pd.kd"].unit) == (
        "kPa s/m", "kPa/m", "kPa s/m")
    for name in ("controller.law", "p_ilc.gain", "pd.kp", "pd.kd"):
        assert specs[name].section == "pm_ilc_controller" and specs[name].description
    for name in ("paper_case1", "paper_case2"):
        text = paper_scenario_path(name).read_text()
        assert re.search(r"^ +law: blf_ilc +#", text, re.M)
        s = load_scenario(paper_scenario_path(name)).controller()
        assert (s.law, s.p_ilc_gain, s.pd_kp, s.pd_kd, s.pd_ilc_gain) == (
            "blf_ilc", 14.0, 1.97e6, 1.26e4, 0.5)
        assert s == replace(ControllerSettings(), kb1=s.kb1, kb2=s.kb2)


def test_baseline_preconditions_check_what_applies_only():
    ref = sinusoid(0.015, 1.0, 1000.0)
    plant = BenchmarkPlant()
    # BLF-only rules do not apply: Remark 2 (kb1 too wide), a negative p, a rest start
    for law in ("p_ilc", "pd"):
        s = replace(ControllerSettings(), law=law, kb1=0.0055, kb2=0.001, p=-1.0, g_min=0.2)
        check_preconditions(s, ref, 0.02, 0.15, plant, initial_state=(0.0, 0.0),
                            sample_period=1e-3)
    with pytest.raises(ScenarioError, match="Remark 2"):
        check_preconditions(replace(ControllerSettings(), kb1=0.0055, kb2=0.001), ref, 0.02, 0.15)
    # their own gains must be positive, and they need kb1, kb2, k1 to report gamma2
    for settings, message in ((replace(PD, pd_kp=-1.0), "pd.kp = -1 must be > 0"),
                              (replace(PD, pd_kd=0.0), "pd.kd = 0 must be > 0"),
                              (replace(PILC, p_ilc_gain=0.0), "p_ilc.gain = 0 must be > 0"),
                              (replace(PILC, kb2=-0.001), "bounds.kb2 = -0.001 must be > 0")):
        with pytest.raises(ScenarioError, match=re.escape(message)):
            check_preconditions(settings, ref, 0.02, 0.15)
        with pytest.raises(ScenarioError, match="controller settings refused: "
                                                + re.escape(message)):
            make_law(settings, 3)
    # the P-type projection must leave the desired input (sup|u_r| = 10.8 kPa) reachable
    with pytest.raises(ScenarioError, match=r"projection.u_ilc_bound = 5 must be >= 10\.7"):
        check_preconditions(replace(PILC, u_ilc_bound=5.0), ref, 0.02, 0.15, plant)


# -- pm_ilc_compare ------------------------------------------------------------------------

#: case, law, the numeric columns before "held", held (yes/no), barrier samples
TABLE_ROW = re.compile(r"^(paper_case[12])\s+(BLF-ILC|P-type ILC|PD \+ P-type ILC|PD)\s+"
                       r"((?:\S+\s+)+?)(yes|no)"
                       r"\s+(\d+)\s+\S+$", re.M)


def test_compare_cli_prints_one_table_of_eight_rows_and_writes_csv_and_figure(tmp_path, capsys):
    assert compare_cli.main(["--iterations", "5", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    rows = TABLE_ROW.findall(out)
    assert [(r[0], r[1]) for r in rows] == [(c, law) for c in ("paper_case1", "paper_case2")
                                            for law in ("BLF-ILC", "P-type ILC", "PD",
                                                        "PD + P-type ILC")]
    assert "rms e1 it 1" in out and "rms e1 it 5" in out and "max|e1| it 5" in out
    assert all(len(r[2].split()) == 4 for r in rows)  # rms it 1, it 5, max|e1|, g2/kb2
    held = {(r[0], r[1]): r[3] for r in rows}
    assert held[("paper_case1", "BLF-ILC")] == "yes" and held[("paper_case1", "P-type ILC")] == "no"
    barrier = {(r[0], r[1]): int(r[4]) for r in rows}
    assert barrier[("paper_case1", "BLF-ILC")] == 0 and barrier[("paper_case1", "P-type ILC")] > 0
    figure = tmp_path / "fig_comparison.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = list(csv.DictReader((tmp_path / "comparison.csv").open()))
    assert len(table) == 8 and table[0]["law"] == "blf_ilc"
    # the table's numbers are the offline run's
    record = simulate(case(), 5)
    assert float(table[0]["rms_e1_it5_m"]) == pytest.approx(rms(record.signals["e1"])[4],
                                                            rel=1e-12)
    per_iteration = list(csv.DictReader((tmp_path / "iterations.csv").open()))
    assert len(per_iteration) == 8 * 5


def test_compare_cli_refuses_what_does_not_apply(tmp_path, capsys):
    assert compare_cli.main(["--set", "controller.law=pd", "--out", str(tmp_path)]) == 2
    assert "--set controller.law: choose the laws with --law" in capsys.readouterr().err
    assert compare_cli.main(["--bags", str(tmp_path), "--law", "pd"]) == 2
    assert "--bags takes the scenario and the law from each bag" in capsys.readouterr().err


def test_docs_comparison_is_what_pm_ilc_compare_computes_now():
    """docs/comparison/comparison.csv is `pm_ilc_compare --out docs/comparison`'s output."""
    stored = list(csv.DictReader((ROOT / "docs" / "comparison" / "comparison.csv").open()))
    scenarios = [load_scenario(paper_scenario_path(c)) for c in ("paper_case1", "paper_case2")]
    fresh = compare_cli.run_offline(scenarios, LAWS, 20, log=None)
    assert len(stored) == len(fresh) == 8
    for row, now in zip(stored, fresh):
        assert (row["case"], row["law"]) == (now.case, now.law)
        for i in (1, 5, 20):
            assert float(row[f"rms_e1_it{i}_m"]) == pytest.approx(now.row_at(i)["rms_e1"],
                                                                  rel=1e-12)
        assert float(row["max_gamma2_over_kb2"]) == pytest.approx(now.max_gamma2_ratio,
                                                                  rel=1e-12)
        assert row["constraints_held"] == ("yes" if now.constraints_held else "no")
        assert int(row["barrier_samples"]) == now.barrier_samples


# -- through ROS ---------------------------------------------------------------------------


# -- the tuned PD and PD + P-type learning (issue 12, item 8) --------------------------------

def test_the_shipped_pd_gains_follow_the_stated_tuning_rule():
    """A double closed-loop pole at -wc, wc = 2 pi fs / 20 (docs/baselines.md)."""
    wc = 2 * PI * 1000.0 / 20
    K, B, c = 4.6, 0.7, 0.05
    assert PD.pd_kp == pytest.approx((wc * wc - K) / c, rel=2e-3)
    assert PD.pd_kd == pytest.approx((2 * wc - B) / c, rel=5e-3)


def test_pd_ilc_adds_a_learned_share_of_the_feedback_one_sample_ahead():
    s = replace(ControllerSettings(), law="pd_ilc", pd_kp=100.0, pd_kd=10.0, pd_ilc_gain=0.5)
    law = make_law(s, 3)
    assert isinstance(law, PdIlcLaw)
    law.start_iteration()
    fb = [-(100.0 * e1 + 10.0 * e2) for e1, e2 in ((0.01, 0.0), (0.02, 0.1), (0.0, -0.1))]
    outs = [law.step(k, e1, e2, 0.0, 0.0, 0.0).u
            for k, (e1, e2) in enumerate(((0.01, 0.0), (0.02, 0.1), (0.0, -0.1)))]
    assert outs == pytest.approx(fb, rel=1e-14)          # iteration 1: the PD alone
    buffers = law.finish_iteration()
    # u_ilc_2(k) = gamma u_fb_1(k+1) for k < N-1; the last sample waits for e(N)
    assert buffers.u_ilc.tolist() == pytest.approx([0.5 * fb[1], 0.5 * fb[2], 0.0])
    law.start_iteration()
    out = law.step(0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert out.u == pytest.approx(0.5 * fb[1]) and out.u_r == 0.0


def test_pd_ilc_starts_as_the_pd_and_learns_the_rest():
    pd = simulate(case(controller__law="pd"), 20)
    both = simulate(case(controller__law="pd_ilc"), 20)
    r_pd, r_both = rms(pd.signals["e1"]), rms(both.signals["e1"])
    assert r_both[0] == r_pd[0]                     # iteration 1: nothing learned yet
    assert r_both[19] < 1e-2 * r_pd[19]             # then the learning takes the error over
    assert np.all(np.diff(r_both[:10]) < 0)
    assert not both.signals["barrier_reached"].any()


def test_pd_ilc_gain_is_refused_outside_its_range():
    for gain, rule in ((2.0, "pd_ilc.gain = 2 must be < 2"), (0.0, "pd_ilc.gain = 0 must be > 0")):
        with pytest.raises(ScenarioError, match=re.escape(rule)):
            make_law(replace(ControllerSettings(), law="pd_ilc", pd_ilc_gain=gain), 3)
