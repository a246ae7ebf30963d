"""Offline closed loop of Section V: both bound cases, 20 iterations, alignment condition.

Theorem 1 as tested here: constraints |x1| < 0.02, |x2| < 0.15 and barriers
|e1| < kb1, |gamma2| < kb2 at every sample of every iteration, and learning
(RMS e1 of iteration 20 at most a tenth of iteration 1's).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pm_description.plant import PlantSimulator
from pm_description.scenario import ScenarioError, load_scenario
from pm_ilc_controller.simulation import simulate

CONFIG = Path(__file__).resolve().parents[2] / "src" / "pm_description" / "config"
CASES = {"paper_case1": (0.0048, 0.006), "paper_case2": (0.0038, 0.0045)}
ITERATIONS = 20


def scenario(case):
    return load_scenario(CONFIG / f"{case}.yaml")


@pytest.fixture(scope="module", params=sorted(CASES))
def run(request):
    return request.param, simulate(scenario(request.param), ITERATIONS)


@pytest.fixture(scope="module", params=sorted(CASES))
def rest_run(request):
    sc = scenario(request.param).with_values(initial_state__mode="rest")
    return request.param, sc, simulate(sc, ITERATIONS)


def rms(a, axis=-1):
    return np.sqrt(np.mean(np.asarray(a) ** 2, axis=axis))


def assert_inside(signals, kb1, kb2, label):
    x1, x2 = signals["x1"], signals["x2"]
    assert np.all(np.abs(x1) < 0.02), f"{label}: |x1| max {np.abs(x1).max()}"
    assert np.all(np.abs(x2) < 0.15), f"{label}: |x2| max {np.abs(x2).max()}"
    assert np.all(np.abs(signals["e1"]) < kb1), f"{label}: |e1| max {np.abs(signals['e1']).max()}"
    assert np.all(np.abs(signals["gamma2"]) < kb2), \
        f"{label}: |gamma2| max {np.abs(signals['gamma2']).max()}"
    assert not np.any(signals["barrier_reached"]), label
    assert np.all(signals["margin_e1"] > 0) and np.all(signals["margin_gamma2"] > 0), label
    for name, arr in signals.items():
        assert np.all(np.isfinite(np.asarray(arr, dtype=float))), (label, name)


# -- Theorem 1 on both paper cases -----------------------------------------------------

def test_constraints_and_barriers_hold_every_sample(run):
    case, rec = run
    kb1, kb2 = CASES[case]
    assert rec.iterations == ITERATIONS and rec.samples == 1000
    assert_inside(rec.signals, kb1, kb2, case)


def test_recorded_errors_are_consistent(run):
    """e1 = x1 - x1r, e2 = x2 - x2r, gamma2 = x2 - sigma, u = u_ilc + u_r (no noise)."""
    _case, rec = run
    s = rec.signals
    np.testing.assert_allclose(s["e1"], s["x1"] - s["x1r"], rtol=0, atol=1e-17)
    np.testing.assert_allclose(s["e2"], s["x2"] - s["x2r"], rtol=0, atol=1e-16)
    np.testing.assert_allclose(s["gamma2"], s["x2"] - s["sigma"], rtol=0, atol=1e-16)
    np.testing.assert_allclose(s["u"], s["u_ilc"] + s["u_r"], rtol=1e-15, atol=1e-13)
    np.testing.assert_array_equal(s["x1r"][0], rec.reference.x1)


def test_learning_reduces_rms_tracking_error_tenfold(run):
    case, rec = run
    e1 = rms(rec.signals["e1"])
    assert e1[-1] <= e1[0] / 10.0, (case, e1[0], e1[-1])
    g2 = rms(rec.signals["gamma2"])
    assert g2[-1] < g2[0] / 5.0
    # and gamma2 -> e2 as e1 -> 0 (Part III): their gap shrinks with e1
    gap = np.max(np.abs(rec.signals["gamma2"] - rec.signals["e2"]), axis=1)
    assert gap[-1] < gap[0] / 10.0


def test_learned_input_approaches_the_desired_input(run):
    """Fig. 6: at iteration 20 u_ilc dominates and the robust part is small."""
    _case, rec = run
    u_ilc = rec.signals["u_ilc"]
    u_r = rec.signals["u_r"]
    assert rms(u_r[-1]) < rms(u_r[0]) / 2
    assert rms(u_ilc[-1]) > 5 * rms(u_r[-1])


def test_alignment_no_reset_between_iterations(run):
    """Iteration i+1 starts where the plant went after iteration i's last sample.

    Re-step the plant from the recorded last state under the recorded last command.
    """
    case, rec = run
    s = rec.signals
    sc = scenario(case)
    plant = sc.plant()
    dt = rec.dt
    n = rec.samples
    # iteration 1 starts on the orbit (the paper's x(0) = x_r(0)), later ones do not
    assert s["x1"][0, 0] == rec.reference.x1[0] and s["x2"][0, 0] == rec.reference.x2[0]
    for i in range(ITERATIONS - 1):
        assert s["x1"][i + 1, 0] != rec.reference.x1[0]
        assert s["x2"][i + 1, 0] != rec.reference.x2[0]
        sim = PlantSimulator(plant, dt, s["x1"][i, -1], s["x2"][i, -1],
                             t0=(i * n + n - 1) * dt, substeps=sc.substeps)
        u_last, u_prev = s["u"][i, -1], s["u"][i, -2]
        assert u_last != u_prev  # so the inflation branch is decided by these two
        valve = sc.valve().command_through_valve  # what the plant receives for u
        sim.previous_command = valve(u_prev)
        sim.step(valve(u_last))
        assert sim.x1 == s["x1"][i + 1, 0], i
        assert sim.x2 == s["x2"][i + 1, 0], i


def test_within_iteration_continuity(run):
    """Each recorded state follows from the previous one and the recorded command.

    One re-step per sample, at the simulator's own time t_k = k dt.
    """
    case, rec = run
    s = rec.signals
    sc = scenario(case)
    plant = sc.plant()
    n = rec.samples
    i = 4
    held = 0
    for k in range(n - 1):
        u_prev = s["u"][i, k - 1] if k else s["u"][i - 1, -1]
        if s["u"][i, k] == u_prev:
            held += 1  # the branch would come from further back; skip
            continue
        sim = PlantSimulator(plant, rec.dt, s["x1"][i, k], s["x2"][i, k],
                             t0=(i * n + k) * rec.dt, substeps=sc.substeps)
        valve = sc.valve().command_through_valve
        sim.previous_command = valve(u_prev)
        sim.step(valve(s["u"][i, k]))
        assert sim.x1 == s["x1"][i, k + 1] and sim.x2 == s["x2"][i, k + 1], k
    assert held < 10


def test_final_buffers_are_the_last_iteration(run):
    case, rec = run
    assert rec.buffers.iteration == ITERATIONS
    np.testing.assert_array_equal(rec.buffers.u_ilc, rec.signals["u_ilc"][-1])
    np.testing.assert_array_equal(rec.buffers.theta_hat[:, 0], rec.signals["theta_hat_1"][-1])
    assert "ros__parameters" in rec.buffers.scenario_yaml


def test_smaller_bounds_give_smaller_first_iteration_error():
    """Section V: the reduced bounds kb1 and kb2 reduce the first iteration's largest error.

    The paper: 'with the reduced bound kb1 and kb2, the maximum tracking error in the
    first iteration has been reduced accordingly'.
    """
    first = {case: np.max(np.abs(simulate(scenario(case), 1).signals["e1"][0]))
             for case in CASES}
    assert first["paper_case2"] < first["paper_case1"]


# -- start at rest: the lead-in (docs/paper_decisions.md, decision 7) -----------------------------

def test_rest_start_with_lead_in_keeps_barriers(rest_run):
    case, sc, rec = rest_run
    kb1, kb2 = CASES[case]
    lead = rec.lead_in
    assert lead, "a rest start must produce a lead-in"
    assert lead["x1"][0] == 0.0 and lead["x2"][0] == 0.0  # starts at rest
    assert_inside(lead, kb1, kb2, f"{case} lead-in")
    assert_inside(rec.signals, kb1, kb2, f"{case} iterations")
    # the lead-in delivers the plant into the barrier's domain at iteration 1's first
    # sample (E_1(0) finite, (19)); it is near, not on, the orbit (about 0.1 kb1 and
    # 0.6-0.75 kb2 with the shipped gains: the orbit part of the lead-in is tracked
    # without learning, like iteration 1)
    assert abs(rec.signals["e1"][0, 0]) < 0.2 * kb1
    assert abs(rec.signals["gamma2"][0, 0]) < kb2
    e1 = rms(rec.signals["e1"])
    assert e1[-1] <= e1[0] / 10.0


def test_rest_start_lead_in_is_continuous_with_iteration_1(rest_run):
    case, sc, rec = rest_run
    lead = rec.lead_in
    m = lead["x1"].shape[0]
    sim = PlantSimulator(sc.plant(), rec.dt, lead["x1"][-1], lead["x2"][-1],
                         t0=(m - 1) * rec.dt, substeps=sc.substeps)
    valve = sc.valve().command_through_valve
    sim.previous_command = valve(lead["u"][-2])
    assert lead["u"][-1] != lead["u"][-2]
    sim.step(valve(lead["u"][-1]))
    assert sim.x1 == rec.signals["x1"][0, 0] and sim.x2 == rec.signals["x2"][0, 0]


@pytest.mark.parametrize("case", sorted(CASES))
def test_rest_start_without_lead_in_is_refused(case):
    sc = scenario(case).with_values(initial_state__mode="rest", alignment__lead_in_duration=0.0)
    with pytest.raises(ScenarioError) as exc:
        simulate(sc, 1)
    msg = str(exc.value)
    assert "off the reference orbit" in msg
    assert "lead_in_duration = 0.0" in msg
    assert "docs/paper_decisions.md, decision 7" in msg


# -- sampled-data behaviour near the gamma2 barrier (docs/paper_decisions.md, decision 8) ---------

@pytest.mark.parametrize("case", sorted(CASES))
def test_a_state_just_inside_the_gamma2_barrier_is_not_lost(case):
    sc = scenario(case)
    ref = sc.reference()
    kb1, kb2 = CASES[case]
    sc = sc.with_values(initial_state__mode="explicit",
                        initial_state__position=float(ref.x1[0]),
                        initial_state__velocity=float(ref.x2[0]) + 0.985 * kb2,
                        alignment__velocity_tolerance=0.01)  # start here, no lead-in
    rec = simulate(sc, 1)
    g = np.abs(rec.signals["gamma2"][0])
    assert g[0] == pytest.approx(0.985 * kb2, rel=1e-9)
    assert np.all(g < kb2)
    assert np.all(np.abs(rec.signals["e1"][0]) < kb1)


def test_a_state_well_inside_the_gamma2_barrier_recovers():
    """The same start at 0.95 kb2 is pulled back (the sampled law is fine there)."""
    case = "paper_case1"
    sc = scenario(case)
    ref = sc.reference()
    kb1, kb2 = CASES[case]
    sc = sc.with_values(initial_state__mode="explicit",
                        initial_state__position=float(ref.x1[0]),
                        initial_state__velocity=float(ref.x2[0]) + 0.95 * kb2,
                        alignment__velocity_tolerance=0.01)
    rec = simulate(sc, 2)
    assert_inside(rec.signals, kb1, kb2, "start at 0.95 kb2")
    assert abs(rec.signals["gamma2"][0, 5]) < 0.8 * kb2


def test_simulate_refuses_a_scenario_breaking_preconditions():
    sc = scenario("paper_case1").with_values(bounds__kb2=0.01)
    with pytest.raises(ScenarioError, match="Remark 2"):
        simulate(sc, 1)
    with pytest.raises(ValueError, match="iterations"):
        simulate(scenario("paper_case1"), 0)


def test_batch_simulation_equals_single_runs():
    from dataclasses import replace

    from pm_ilc_controller.law import settings_from_arrays
    sc = scenario("paper_case1")
    base = sc.controller()
    kb1, kb2 = [0.0048, 0.0038], [0.006, 0.0045]
    batch = simulate(sc, 2, settings=settings_from_arrays(base, kb1=kb1, kb2=kb2),
                     batch_shape=(2,))
    for j in range(2):
        single = simulate(sc, 2, settings=replace(base, kb1=kb1[j], kb2=kb2[j]))
        for name in ("x1", "x2", "u", "gamma2"):
            np.testing.assert_allclose(batch.signals[name][..., j], single.signals[name],
                                       rtol=1e-12, atol=1e-15)
    assert math.isclose(np.max(np.abs(batch.signals["e1"][..., 1])),
                        np.max(np.abs(simulate(scenario("paper_case2"), 2).signals["e1"])),
                        rel_tol=1e-12)
