"""The Q-filter and forgetting of the learned input (pm_ilc_controller.learning_filter).

The filter against a closed form (a bilinear-transform Butterworth biquad run
forward then backward over a periodic signal until steady state), the settings'
refusals, and the qualitative behaviour on a closed loop: at a high learning gain
the paper's law diverges after a few tens of iterations, with the Q-filter it
does not.
"""

from __future__ import annotations

import math
import re
from dataclasses import replace

import numpy as np
import pytest

from pm_description.scenario import (ControllerSettings, ScenarioError, load_scenario,
                                     paper_scenario_path)
from pm_ilc_controller.baselines import make_law
from pm_ilc_controller.buffers import LearningBuffers
from pm_ilc_controller.law import BlfIlcLaw
from pm_ilc_controller.learning_filter import LearningFilter, q_filter_gain
from pm_ilc_controller.preconditions import check_preconditions
from pm_ilc_controller.simulation import simulate

DT = 1e-3
N = 1000


def butterworth2(x: np.ndarray, cutoff: float, dt: float) -> np.ndarray:
    """Second-order digital Butterworth low-pass (bilinear transform, prewarped), direct form."""
    k = math.tan(math.pi * cutoff * dt)
    norm = 1.0 + math.sqrt(2.0) * k + k * k
    b = np.array([k * k, 2 * k * k, k * k]) / norm
    a1 = 2.0 * (k * k - 1.0) / norm
    a2 = (1.0 - math.sqrt(2.0) * k + k * k) / norm
    y = np.zeros_like(x)
    for n in range(len(x)):
        acc = b[0] * x[n]
        if n >= 1:
            acc += b[1] * x[n - 1] - a1 * y[n - 1]
        if n >= 2:
            acc += b[2] * x[n - 2] - a2 * y[n - 2]
        y[n] = acc
    return y


def test_q_filter_is_forward_backward_butterworth_over_the_periodic_buffer():
    rng = np.random.default_rng(3)
    t = np.arange(N) * DT
    u = 10.0 * np.sin(2 * np.pi * t) + rng.normal(0.0, 1.0, N)
    cutoff = 20.0
    filt = LearningFilter(replace(ControllerSettings(), q_filter_cutoff_hz=cutoff,
                                  q_filter_order=2), N, DT)
    got = filt.filter_input(u)
    # Forward over many periods (steady state), then backward over many periods.
    periods = 8
    forward = butterworth2(np.tile(u, periods), cutoff, DT)
    backward = butterworth2(forward[::-1], cutoff, DT)[::-1]
    expected = backward[3 * N:4 * N]  # settled on both sides
    assert np.max(np.abs(got - expected)) < 1e-9
    # Zero phase: the 1 Hz reference harmonic comes out in phase, scaled by |H|^2 ~ 1.
    gain = q_filter_gain(cutoff, 2, N, DT)
    assert gain[0] == 1.0 and gain[-1] == 0.0
    assert gain[20] == pytest.approx(0.5)
    assert np.allclose(gain, 1.0 / (1.0 + (np.tan(np.pi * np.arange(N // 2 + 1) / N)
                                           / np.tan(np.pi * cutoff * DT)) ** 4))


def test_forgetting_scales_and_the_filter_keeps_a_constant():
    settings = replace(ControllerSettings(), q_filter_cutoff_hz=5.0, forgetting=0.1)
    filt = LearningFilter(settings, N, DT)
    assert np.allclose(filt.filter_input(np.full(N, 12.0)), 10.8)
    only_forget = LearningFilter(replace(ControllerSettings(), forgetting=0.25), N, None)
    u = np.linspace(-1.0, 1.0, N)
    assert np.array_equal(only_forget.filter_input(u), u * 0.75)


def test_off_by_default_leaves_the_buffers_untouched():
    off = LearningFilter(ControllerSettings(), N, DT)
    assert not off.active
    buffers = LearningBuffers(np.arange(N, dtype=float), np.ones((N, 2)), 3, "x")
    assert off.apply(buffers) is buffers


@pytest.mark.parametrize("changes, message", [
    ({"q_filter_cutoff_hz": -1.0}, "learning.q_filter_cutoff_hz = -1 must be 0 (off) or in "
                                   "(0, 500) Hz, below Nyquist at dt = 0.001 s"),
    ({"q_filter_cutoff_hz": 500.0}, "learning.q_filter_cutoff_hz = 500 must be 0 (off) or in "
                                    "(0, 500) Hz"),
    ({"forgetting": 1.0}, "learning.forgetting = 1 must be in [0, 1)"),
    ({"forgetting": -0.1}, "learning.forgetting = -0.1 must be in [0, 1)"),
    ({"q_filter_order": 0}, "learning.q_filter_order = 0 must be a whole number in 1..8"),
])
def test_bad_learning_settings_are_refused_naming_value_and_rule(changes, message):
    settings = replace(ControllerSettings(), **changes)
    with pytest.raises(ScenarioError, match=re.escape(message)):
        LearningFilter(settings, N, DT)
    case = load_scenario(paper_scenario_path("paper_case1"))
    with pytest.raises(ScenarioError, match=re.escape(message)):
        check_preconditions(settings, case.reference(), 0.02, 0.15, sample_period=DT)


def test_a_filter_needs_the_sample_period():
    with pytest.raises(ScenarioError, match="without a sample period"):
        BlfIlcLaw(replace(ControllerSettings(), q_filter_cutoff_hz=20.0), N)


def test_scenario_parameters_reach_the_settings():
    case = load_scenario(paper_scenario_path("paper_case1")).with_values(
        learning__q_filter_cutoff_hz=20.0, learning__forgetting=0.01, learning__q_filter_order=3)
    s = case.controller()
    assert (s.q_filter_cutoff_hz, s.forgetting, s.q_filter_order) == (20.0, 0.01, 3)
    with pytest.raises(ScenarioError, match="learning.q_filter_order = 2.0 must be an integer"):
        case.with_values(learning__q_filter_order=2.0)


def test_batch_filters_each_set_as_its_own_law():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(3, 200))
    settings = replace(ControllerSettings(), q_filter_cutoff_hz=np.array([0.0, 20.0, 50.0]),
                       forgetting=np.array([0.0, 0.0, 0.2]))
    batch = LearningFilter(settings, 200, DT, (3,)).filter_input(u)
    for j in range(3):
        one = LearningFilter(replace(ControllerSettings(),
                                     q_filter_cutoff_hz=float(settings.q_filter_cutoff_hz[j]),
                                     forgetting=float(settings.forgetting[j])), 200, DT)
        assert np.allclose(batch[j], one.filter_input(u[j]))
    assert np.array_equal(batch[0], u[0])


def test_the_next_iteration_learns_from_the_filtered_buffers():
    settings = replace(ControllerSettings(), q_filter_cutoff_hz=20.0)
    law = make_law(settings, 4 * 50, sample_period=DT)
    law.start_iteration()
    for k in range(law.samples):
        law.step(k, 0.001 * (-1) ** k, 0.0, 0.0, 0.0, 0.0)
    raw = np.array(law._current_u)  # noqa: SLF001 - the unfiltered learned input, to compare
    finished = law.finish_iteration()
    assert np.allclose(finished.u_ilc, LearningFilter(settings, 200, DT).filter_input(raw))
    assert np.std(np.diff(finished.u_ilc)) < 0.1 * np.std(np.diff(raw))
    assert law.finished is finished


def _history(settings: ControllerSettings, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    case = load_scenario(paper_scenario_path("paper_case1"))
    rms, peak = [], []

    def keep(_i: int, signals: dict[str, np.ndarray]) -> None:
        rms.append(float(np.sqrt(np.mean(signals["e1"] ** 2))))
        peak.append(float(np.max(np.abs(signals["u"]))))

    simulate(case, iterations, settings=settings, progress=keep, keep_signals=False)
    return np.array(rms), np.array(peak)


def test_high_gain_learning_diverges_without_the_q_filter_and_not_with_it():
    # p = q = 5000 (the clamp lowered as the precondition asks): the paper's law
    # converges to ~2e-8 m within 10 iterations and then diverges; the Q-filter holds it.
    base = replace(load_scenario(paper_scenario_path("paper_case1")).controller(),
                   p=5000.0, q=5000.0, barrier_clamp_ratio=0.8)
    iterations = 50
    rms, peak = _history(base, iterations)
    assert np.max(rms / np.minimum.accumulate(rms)) > 10.0
    assert np.max(peak[19:]) > 2.0 * peak[19]
    rms_q, peak_q = _history(replace(base, q_filter_cutoff_hz=20.0), iterations)
    assert rms_q[-1] < 1e-7 and rms_q[9] < 1e-7
    assert np.max(rms_q / np.minimum.accumulate(rms_q)) < 1.1
    assert np.max(np.abs(peak_q[19:] / peak_q[19] - 1.0)) < 0.1
