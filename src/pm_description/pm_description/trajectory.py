"""Periodic reference trajectories and the lead-in onto the reference orbit.

A :class:`PeriodicReference` is one period of ``(x1r, x2r, x2r_dot)`` sampled at
``t_k = k dt``, ``k = 0 .. N-1``, together with the value at ``t = T`` used to
check Property 1 (spatially closed: ``x_r(0) = x_r(T)``).

The lead-in (docs/paper_decisions.md, decision 7): the barrier of (8) needs
``|e1(0)| < kb1`` and ``|gamma2(0)| < kb2`` at the first learning sample, and a
muscle at rest at ``x = 0`` violates that against ``0.015 sin(2 pi t)``
(``x2r(0) = 0.03 pi``).  :func:`plan_lead_in` plans a path that starts at the
measured state (so ``e = 0`` and ``gamma2 = 0`` at its first sample and the
barrier holds from there on) and joins the orbit before learning iteration 1,
which then starts at phase 0 with whatever small error tracking the lead-in
left (about half the barrier in the paper's cases).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["PeriodicReference", "sinusoid", "from_file", "lead_in", "plan_lead_in",
           "TrajectoryError", "samples_per_period"]


class TrajectoryError(ValueError):
    """A trajectory that is malformed, not closed, or out of the constraints."""


def samples_per_period(period: float, sample_rate: float) -> int:
    """N = T * rate, refusing a period that is not a whole number of samples."""
    if not period > 0.0 or not math.isfinite(period):
        raise TrajectoryError(f"trajectory.period = {period!r} s must be a positive finite number")
    if not sample_rate > 0.0 or not math.isfinite(sample_rate):
        raise TrajectoryError(f"sample_rate = {sample_rate!r} Hz must be a positive finite number")
    n_float = period * sample_rate
    n = int(round(n_float))
    if n < 2 or abs(n - n_float) > 1e-9 * max(1.0, n_float):
        raise TrajectoryError(
            f"trajectory.period = {period} s at sample_rate = {sample_rate} Hz gives "
            f"{n_float} samples per period; it must be a whole number >= 2")
    return n


@dataclass(frozen=True)
class PeriodicReference:
    """One period of the reference, sampled; arrays are read-only, shape (N,)."""

    x1: np.ndarray
    x2: np.ndarray
    x2_dot: np.ndarray
    period: float
    end_state: tuple[float, float, float]  # (x1r, x2r, x2r_dot) at t = T
    description: str = ""

    def __post_init__(self) -> None:
        for name in ("x1", "x2", "x2_dot"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def samples(self) -> int:
        return int(self.x1.shape[0])

    @property
    def dt(self) -> float:
        return self.period / self.samples

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.samples) * self.dt

    @property
    def sup_position(self) -> float:
        return float(max(np.max(np.abs(self.x1)), abs(self.end_state[0])))

    @property
    def sup_velocity(self) -> float:
        return float(max(np.max(np.abs(self.x2)), abs(self.end_state[1])))

    def closure_gap(self) -> tuple[float, float]:
        """|x1r(T) - x1r(0)| and |x2r(T) - x2r(0)|."""
        return (abs(self.end_state[0] - float(self.x1[0])),
                abs(self.end_state[1] - float(self.x2[0])))

    def check(self, position_limit: float, velocity_limit: float,
              closure_tolerance: float = 1e-9, periodic: bool = True) -> None:
        """Refuse a reference that is not closed or that leaves the constraints.

        Property 1 asks ``x_r(0) = x_r(T)``; Section II-B asks the states to stay
        within ``|x1| < ks1`` and ``|x2| < ks2``, which the reference itself must
        satisfy strictly for complete tracking to be admissible.
        """
        problems: list[str] = []
        for name, arr in (("x1r", self.x1), ("x2r", self.x2), ("x2r_dot", self.x2_dot)):
            if not np.all(np.isfinite(arr)):
                k = int(np.flatnonzero(~np.isfinite(arr))[0])
                problems.append(f"{name}[{k}] = {arr[k]} is not finite")
        gap1, gap2 = self.closure_gap() if periodic else (0.0, 0.0)
        scale1 = max(1.0, float(np.max(np.abs(self.x1))))
        scale2 = max(1.0, float(np.max(np.abs(self.x2))))
        if gap1 > closure_tolerance * scale1:
            problems.append(
                f"not spatially closed (Property 1): x1r(0) = {self.x1[0]:.9g} m but "
                f"x1r(T) = {self.end_state[0]:.9g} m (gap {gap1:.3g} m)")
        if gap2 > closure_tolerance * scale2:
            problems.append(
                f"not spatially closed (Property 1): x2r(0) = {self.x2[0]:.9g} m/s but "
                f"x2r(T) = {self.end_state[1]:.9g} m/s (gap {gap2:.3g} m/s)")
        if self.sup_position >= position_limit:
            k = int(np.argmax(np.abs(self.x1)))
            problems.append(
                f"sup|x1r| = {self.sup_position:.6g} m (at t = {k * self.dt:.4g} s) breaks "
                f"the position constraint |x1| < ks1 = {position_limit:.6g} m")
        if self.sup_velocity >= velocity_limit:
            k = int(np.argmax(np.abs(self.x2)))
            problems.append(
                f"sup|x2r| = {self.sup_velocity:.6g} m/s (at t = {k * self.dt:.4g} s) breaks "
                f"the velocity constraint |x2| < ks2 = {velocity_limit:.6g} m/s")
        if problems:
            label = f" {self.description}" if self.description else ""
            raise TrajectoryError(f"reference{label} refused: " + "; ".join(problems))


def sinusoid(amplitude: float, period: float, sample_rate: float,
             offset: float = 0.0) -> PeriodicReference:
    """``x1r = offset + A sin(2 pi t / T)`` (Section V: A = 0.015 m, T = 1 s)."""
    if not math.isfinite(amplitude):
        raise TrajectoryError(f"trajectory.amplitude = {amplitude!r} m must be finite")
    n = samples_per_period(period, sample_rate)
    w = 2.0 * math.pi / period
    t = np.arange(n) * (period / n)
    x1 = offset + amplitude * np.sin(w * t)
    x2 = amplitude * w * np.cos(w * t)
    x2_dot = -amplitude * w * w * np.sin(w * t)
    end = (offset + amplitude * math.sin(w * period), amplitude * w * math.cos(w * period),
           -amplitude * w * w * math.sin(w * period))
    return PeriodicReference(x1, x2, x2_dot, period, end,
                             description=f"sinusoid A={amplitude:g} m T={period:g} s")


def from_file(path: str | Path, sample_rate: float) -> PeriodicReference:
    """Read a sampled period from CSV with header ``t,x1r,x2r,x2r_dot``.

    Rows must be at ``t_k = k / sample_rate`` for ``k = 0 .. N`` -- the last row
    is ``t = T``, so that closedness can be checked.  Units: s, m, m/s, m/s^2.
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"trajectory.file = '{path}' does not exist")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise TrajectoryError(f"trajectory.file = '{path}' is empty") from None
        expected = ["t", "x1r", "x2r", "x2r_dot"]
        if header != expected:
            raise TrajectoryError(
                f"trajectory.file = '{path}': header {header} must be {expected}")
        rows = []
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 4:
                raise TrajectoryError(f"{path}:{line_no}: expected 4 columns, got {len(row)}")
            try:
                rows.append([float(c) for c in row])
            except ValueError:
                raise TrajectoryError(f"{path}:{line_no}: not a number in {row}") from None
    data = np.array(rows, dtype=float)
    if data.shape[0] < 3:
        raise TrajectoryError(
            f"trajectory.file = '{path}' needs at least 3 rows, has {data.shape[0]}")
    dt = 1.0 / sample_rate
    t = data[:, 0]
    expected_t = t[0] + np.arange(len(t)) * dt
    bad = np.flatnonzero(np.abs(t - expected_t) > 1e-6 * dt + 1e-12)
    if t[0] != 0.0 or bad.size:
        k = int(bad[0]) if bad.size else 0
        raise TrajectoryError(
            f"trajectory.file = '{path}': row {k + 2} has t = {t[k]!r} s; rows must be at "
            f"t_k = k / sample_rate = k * {dt:g} s starting at 0")
    period = float(len(t) - 1) * dt
    end = (float(data[-1, 1]), float(data[-1, 2]), float(data[-1, 3]))
    return PeriodicReference(data[:-1, 1], data[:-1, 2], data[:-1, 3], period, end,
                             description=f"from {path.name}")


def lead_in(start_position: float, start_velocity: float, target: tuple[float, float, float],
            duration: float, sample_rate: float) -> PeriodicReference:
    """Return a quintic lead-in from ``(start_position, start_velocity)`` to ``target``.

    The quintic starts from that state with zero acceleration and reaches
    ``target = (x1r(0), x2r(0), x2r_dot(0))`` in ``duration`` seconds.

    Returned as a (non-periodic) :class:`PeriodicReference` whose ``end_state``
    is the target; its samples are ``t_k = k dt`` for ``k = 0 .. M-1``.
    """
    m = samples_per_period(duration, sample_rate)
    p0, v0, a0 = float(start_position), float(start_velocity), 0.0
    p1, v1, a1 = (float(v) for v in target)
    tf = float(duration)
    # Coefficients of p(t) = sum c_j t^j with p, p', p'' fixed at both ends.
    mat = np.array([
        [1, 0, 0, 0, 0, 0],
        [0, 1, 0, 0, 0, 0],
        [0, 0, 2, 0, 0, 0],
        [1, tf, tf**2, tf**3, tf**4, tf**5],
        [0, 1, 2 * tf, 3 * tf**2, 4 * tf**3, 5 * tf**4],
        [0, 0, 2, 6 * tf, 12 * tf**2, 20 * tf**3],
    ], dtype=float)
    coeffs = np.linalg.solve(mat, np.array([p0, v0, a0, p1, v1, a1]))
    t = np.arange(m) * (tf / m)
    pos = np.polynomial.polynomial.polyval(t, coeffs)
    vel_c = np.polynomial.polynomial.polyder(coeffs)
    acc_c = np.polynomial.polynomial.polyder(vel_c)
    vel = np.polynomial.polynomial.polyval(t, vel_c)
    acc = np.polynomial.polynomial.polyval(t, acc_c)
    return PeriodicReference(pos, vel, acc, tf, (p1, v1, a1),
                             description=f"lead-in {tf:g} s")


def plan_lead_in(reference: PeriodicReference, position: float, velocity: float,
                 duration: float, sample_rate: float, position_tolerance: float,
                 velocity_tolerance: float, dwell: float = 0.0,
                 shortest: bool = False) -> PeriodicReference | None:
    """Return the lead-in from a measured state onto the orbit, or None if the state is on it.

    "On the orbit" means within the tolerances of ``(x1r(0), x2r(0))``.
    Otherwise the lead-in is a quintic of at least ``duration`` seconds to the
    orbit's slowest sample ``k*`` (smallest ``|x2r|``, nearest in position on a
    tie; for the sinusoid, its peak), followed by the orbit itself from ``k*``
    to the end of the period: learning iteration 1 then starts at phase 0 on
    the orbit.  The quintic is lengthened so that the whole lead-in is a whole
    number of periods (1.25 s + 0.75 s for the paper's sinusoid and 1 s).
    ``shortest=True`` enters at the slowest sample that gives the shortest
    whole lead-in instead (the re-entry after a reset, docs/faults.md: from rest
    with a 0.5 s quintic, the sinusoid's trough, one period in all).
    A plant at rest (``|velocity| <= velocity_tolerance``) first dwells
    ``dwell`` seconds where it is: a controller that takes over a little after
    the state the lead-in was planned from (a realtime start) meets a reference
    that has not moved yet (with the scenario default 0.75 s and the paper's
    sinusoid: 0.75 s dwell + 1.5 s quintic + 0.75 s of orbit, 3 periods).
    Entering at the slowest point keeps the quintic from overshooting
    (a quintic from rest straight to ``x2r(0) = 0.03 pi`` must swing 37 mm
    the other way first).  The offline run and the reference node both plan
    with this function, so they run the same lead-in.
    """
    start = (float(reference.x1[0]), float(reference.x2[0]), float(reference.x2_dot[0]))
    if (abs(position - start[0]) <= position_tolerance
            and abs(velocity - start[1]) <= velocity_tolerance):
        return None
    if not duration > 0.0:
        raise TrajectoryError(
            f"the state ({position:g} m, {velocity:g} m/s) is off the reference orbit "
            f"({start[0]:g} m, {start[1]:g} m/s) and alignment.lead_in_duration = {duration!r} s: "
            "a lead-in longer than 0 s is needed (docs/paper_decisions.md, decision 7)")
    speed = np.abs(reference.x2)
    slowest = np.flatnonzero(speed <= speed.min() + 1e-12 * max(1.0, float(speed.max())))
    entry = int(slowest[np.argmin(np.abs(reference.x1[slowest] - position))])
    if not (dwell >= 0.0 and math.isfinite(dwell)):
        raise TrajectoryError(f"alignment.dwell = {dwell!r} s must be a finite time >= 0")
    n = reference.samples
    hold = samples_per_period(dwell, sample_rate) if dwell > 0.0 and \
        abs(velocity) <= velocity_tolerance else 0
    approach_samples = samples_per_period(duration, sample_rate)
    if shortest:
        whole = [-(-(hold + approach_samples + n - int(k)) // n) for k in slowest]
        best = min(whole)
        ties = slowest[[w == best for w in whole]]
        entry = int(ties[np.argmin(np.abs(reference.x1[ties] - position))])
    target = (float(reference.x1[entry]), float(reference.x2[entry]),
              float(reference.x2_dot[entry]))
    # Stretch the quintic so the whole lead-in spans whole periods: learning then
    # starts at a time that is a multiple of T, and a plant whose parameters vary
    # with the period (Fig. 2's B(t), K(t)) is in the paper's phase at t = 0 of
    # every iteration.
    tail = n - entry
    approach_samples += (-(hold + approach_samples + tail)) % n
    approach = lead_in(position, velocity, target, approach_samples / sample_rate, sample_rate)
    x1 = np.concatenate([np.full(hold, position), approach.x1, reference.x1[entry:]])
    x2 = np.concatenate([np.zeros(hold), approach.x2, reference.x2[entry:]])
    acc = np.concatenate([np.zeros(hold), approach.x2_dot, reference.x2_dot[entry:]])
    return PeriodicReference(x1, x2, acc, len(x1) / sample_rate, start,
                             description=(f"{hold / sample_rate:g} s dwell + " if hold else "")
                             + f"{approach_samples / sample_rate:g} s quintic"
                             f" + orbit from k = {entry}")
