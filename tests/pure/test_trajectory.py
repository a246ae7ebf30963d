"""Periodic references (Property 1, Section V) and the lead-in quintic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pm_description.trajectory import (PeriodicReference, TrajectoryError, from_file, lead_in,
                                       samples_per_period, sinusoid)


# -- sinusoid -------------------------------------------------------------------

def test_sinusoid_values_match_section_v():
    """x1r = 0.015 sin(2 pi t), x2r = 0.03 pi cos(2 pi t) (Section V)."""
    ref = sinusoid(0.015, 1.0, 1000.0)
    assert ref.samples == 1000
    assert ref.dt == pytest.approx(1e-3, rel=1e-15)
    t = np.arange(1000) / 1000.0
    np.testing.assert_allclose(ref.x1, 0.015 * np.sin(2 * np.pi * t), rtol=0, atol=1e-16)
    np.testing.assert_allclose(ref.x2, 0.03 * np.pi * np.cos(2 * np.pi * t), rtol=0, atol=1e-15)
    np.testing.assert_allclose(ref.x2_dot, -0.06 * np.pi ** 2 * np.sin(2 * np.pi * t),
                               rtol=0, atol=1e-14)
    assert ref.sup_position == pytest.approx(0.015, rel=1e-12)
    assert ref.sup_velocity == pytest.approx(0.03 * math.pi, rel=1e-12)
    gap1, gap2 = ref.closure_gap()
    assert gap1 < 1e-15 and gap2 < 1e-15
    ref.check(0.02, 0.15)  # the paper's reference is admissible


@pytest.mark.parametrize("amplitude,period,rate,offset",
                         [(0.015, 1.0, 1000.0, 0.0), (0.01, 0.5, 2000.0, 0.002),
                          (0.004, 2.0, 500.0, -0.001)])
def test_sinusoid_derivatives_by_finite_difference(amplitude, period, rate, offset):
    """x2r is d x1r/dt and x2r_dot is d x2r/dt (central differences, periodic wrap).

    The central-difference error of A sin(w t) is at most A w^3 dt^2 / 6
    (resp. A w^4 dt^2 / 6), which bounds the tolerance.
    """
    ref = sinusoid(amplitude, period, rate, offset)
    dt = 1.0 / rate
    w = 2 * math.pi / period
    fd_x1 = (np.roll(ref.x1, -1) - np.roll(ref.x1, 1)) / (2 * dt)
    fd_x2 = (np.roll(ref.x2, -1) - np.roll(ref.x2, 1)) / (2 * dt)
    tol1 = abs(amplitude) * w ** 3 * dt * dt / 6 * 1.01 + 1e-12
    tol2 = abs(amplitude) * w ** 4 * dt * dt / 6 * 1.01 + 1e-10
    assert np.max(np.abs(fd_x1 - ref.x2)) <= tol1
    assert np.max(np.abs(fd_x2 - ref.x2_dot)) <= tol2
    # and the tolerance is meaningful: a 1 % error in the velocity would exceed it
    assert 0.01 * amplitude * w > 10 * tol1


def test_reference_arrays_are_read_only():
    ref = sinusoid(0.015, 1.0, 1000.0)
    with pytest.raises(ValueError):
        ref.x1[0] = 1.0


# -- samples per period -----------------------------------------------------------

def test_samples_per_period_whole_numbers():
    assert samples_per_period(1.0, 1000.0) == 1000
    assert samples_per_period(0.5, 1000.0) == 500
    assert samples_per_period(0.1, 1000.0) == 100  # 0.1 * 1000 is 100.00000000000001
    assert samples_per_period(2.5, 400.0) == 1000


@pytest.mark.parametrize("period,rate,shown", [(1.0005, 1000.0, "1000.5"), (0.0333, 100.0, "3.33"),
                                               (1.0, 2.5, "2.5")])
def test_samples_per_period_refuses_fractional_counts(period, rate, shown):
    with pytest.raises(TrajectoryError, match="whole number") as exc:
        samples_per_period(period, rate)
    assert shown in str(exc.value)
    assert "trajectory.period" in str(exc.value)


@pytest.mark.parametrize("period,rate", [(0.0, 1000.0), (-1.0, 1000.0), (float("inf"), 1000.0),
                                         (1.0, 0.0), (1.0, float("nan")), (0.001, 1000.0)])
def test_samples_per_period_refuses_degenerate(period, rate):
    with pytest.raises(TrajectoryError):
        samples_per_period(period, rate)


# -- closedness and constraints ------------------------------------------------------

def _write_csv(path, t, x1, x2, acc):
    with open(path, "w") as fh:
        fh.write("t,x1r,x2r,x2r_dot\n")
        for row in zip(t, x1, x2, acc):
            fh.write(",".join(repr(float(v)) for v in row) + "\n")


def test_from_file_round_trip(tmp_path):
    rate, n = 1000.0, 1000
    t = np.arange(n + 1) / rate
    x1 = 0.012 * np.sin(2 * np.pi * t) + 0.001 * np.sin(4 * np.pi * t)
    x2 = 0.012 * 2 * np.pi * np.cos(2 * np.pi * t) + 0.001 * 4 * np.pi * np.cos(4 * np.pi * t)
    acc = -0.012 * (2 * np.pi) ** 2 * np.sin(2 * np.pi * t) \
        - 0.001 * (4 * np.pi) ** 2 * np.sin(4 * np.pi * t)
    path = tmp_path / "ref.csv"
    _write_csv(path, t, x1, x2, acc)
    ref = from_file(path, rate)
    assert ref.samples == n
    assert ref.period == pytest.approx(1.0, rel=1e-15)
    # repr() round-trips floats exactly
    np.testing.assert_array_equal(ref.x1, x1[:-1])
    np.testing.assert_array_equal(ref.x2, x2[:-1])
    np.testing.assert_array_equal(ref.x2_dot, acc[:-1])
    assert ref.end_state == (float(x1[-1]), float(x2[-1]), float(acc[-1]))
    ref.check(0.02, 0.15)


def test_check_refuses_non_closed_file_trajectory_naming_the_gap(tmp_path):
    rate = 100.0
    t = np.arange(101) / rate
    x1 = 0.01 * np.sin(2 * np.pi * t)
    x1[-1] += 0.003  # x1r(T) != x1r(0)
    x2 = 0.02 * np.pi * np.cos(2 * np.pi * t)
    acc = np.zeros_like(t)
    path = tmp_path / "open.csv"
    _write_csv(path, t, x1, x2, acc)
    ref = from_file(path, rate)
    with pytest.raises(TrajectoryError) as exc:
        ref.check(0.02, 0.15)
    msg = str(exc.value)
    assert "not spatially closed" in msg and "Property 1" in msg
    assert "x1r(T)" in msg and "0.003" in msg  # the gap, in metres
    assert "x2r(T)" not in msg  # the velocity is closed


def test_check_refuses_velocity_gap(tmp_path):
    rate = 100.0
    t = np.arange(101) / rate
    x1 = np.zeros_like(t)
    x2 = np.zeros_like(t)
    x2[-1] = 0.05
    path = tmp_path / "open_v.csv"
    _write_csv(path, t, x1, x2, np.zeros_like(t))
    with pytest.raises(TrajectoryError, match=r"x2r\(T\) = 0.05 m/s \(gap 0.05 m/s\)"):
        from_file(path, rate).check(0.02, 0.15)


def test_check_refuses_position_beyond_constraint():
    ref = sinusoid(0.025, 1.0, 1000.0)
    with pytest.raises(TrajectoryError) as exc:
        ref.check(0.02, 1.0)
    msg = str(exc.value)
    assert "sup|x1r| = 0.025 m" in msg
    assert "ks1 = 0.02 m" in msg
    assert "t = 0.25 s" in msg  # where the peak is


def test_check_refuses_velocity_beyond_constraint():
    ref = sinusoid(0.015, 0.5, 1000.0)  # x2r peak 0.015 * 4 pi = 0.188 m/s
    with pytest.raises(TrajectoryError) as exc:
        ref.check(0.02, 0.15)
    msg = str(exc.value)
    assert f"sup|x2r| = {0.015 * 4 * math.pi:.6g} m/s" in msg
    assert "ks2 = 0.15 m/s" in msg


def test_check_boundary_is_strict():
    ref = sinusoid(0.02, 1.0, 1000.0)  # sup|x1r| = 0.02 exactly at t = 0.25
    with pytest.raises(TrajectoryError, match="position constraint"):
        ref.check(0.02, 1.0)
    sinusoid(0.0199, 1.0, 1000.0).check(0.02, 1.0)


@pytest.mark.parametrize("content,match", [
    ("", "empty"),
    ("t,x1,x2,x2_dot\n0,0,0,0\n", "header"),
    ("t,x1r,x2r,x2r_dot\n0,0,0\n", "4 columns"),
    ("t,x1r,x2r,x2r_dot\n0,0,0,zero\n", "not a number"),
    ("t,x1r,x2r,x2r_dot\n0,0,0,0\n0.01,0,0,0\n", "at least 3 rows"),
    ("t,x1r,x2r,x2r_dot\n0,0,0,0\n0.01,0,0,0\n0.025,0,0,0\n", "row 4"),
    ("t,x1r,x2r,x2r_dot\n0.01,0,0,0\n0.02,0,0,0\n0.03,0,0,0\n", "starting at 0"),
])
def test_from_file_refusals(tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(TrajectoryError, match=match):
        from_file(path, 100.0)


def test_from_file_missing(tmp_path):
    with pytest.raises(TrajectoryError, match="does not exist"):
        from_file(tmp_path / "nope.csv", 100.0)


# -- lead-in quintic ------------------------------------------------------------

def _fit_quintic(ref: PeriodicReference):
    t = ref.times
    poly = np.polynomial.Polynomial.fit(t, ref.x1, 5, domain=[0.0, ref.period])
    return poly


@pytest.mark.parametrize("start,duration", [((0.0, 0.0), 1.0), ((0.004, -0.01), 0.5),
                                            ((-0.002, 0.02), 2.0)])
def test_lead_in_hits_its_boundary_conditions(start, duration):
    target = (0.0, 0.03 * math.pi, 0.0)  # (x1r(0), x2r(0), x2r_dot(0)) of Section V
    rate = 1000.0
    path = lead_in(start[0], start[1], target, duration, rate)
    m = round(duration * rate)
    assert path.samples == m
    assert path.period == duration
    # start: position, velocity given, acceleration 0
    assert path.x1[0] == pytest.approx(start[0], abs=1e-15)
    assert path.x2[0] == pytest.approx(start[1], abs=1e-15)
    assert path.x2_dot[0] == pytest.approx(0.0, abs=1e-12)
    assert path.end_state == target
    # The samples are one quintic: fit it and evaluate it (and its derivatives) at t_f.
    poly = _fit_quintic(path)
    assert np.max(np.abs(poly(path.times) - path.x1)) < 1e-13
    d1, d2 = poly.deriv(1), poly.deriv(2)
    np.testing.assert_allclose(d1(path.times), path.x2, atol=1e-11)
    np.testing.assert_allclose(d2(path.times), path.x2_dot, atol=1e-9)
    assert poly(duration) == pytest.approx(target[0], abs=1e-12)
    assert d1(duration) == pytest.approx(target[1], abs=1e-10)
    assert d2(duration) == pytest.approx(target[2], abs=1e-8)


def test_lead_in_velocity_is_derivative_of_position_by_finite_difference():
    path = lead_in(0.0, 0.0, (0.0, 0.03 * math.pi, 0.0), 1.0, 1000.0)
    dt = path.dt
    fd = (path.x1[2:] - path.x1[:-2]) / (2 * dt)
    fd_acc = (path.x2[2:] - path.x2[:-2]) / (2 * dt)
    # error bound: max|p'''| dt^2 / 6, with p''' estimated from the samples
    jerk = np.max(np.abs(np.diff(path.x2_dot))) / dt
    assert np.max(np.abs(fd - path.x2[1:-1])) <= jerk * dt * dt / 6 * 1.1 + 1e-14
    assert np.max(np.abs(fd_acc - path.x2_dot[1:-1])) < 1e-5
    assert np.max(np.abs(path.x2)) > 0.05  # non-trivial


def test_lead_in_refuses_fractional_duration():
    with pytest.raises(TrajectoryError, match="whole number"):
        lead_in(0.0, 0.0, (0.0, 0.1, 0.0), 0.0005, 1000.0)
