"""The safe hold after a latched fault: a ramped PD regulator to rest (pure, no rclpy).

Stepping the valve to the safe pressure ``P_s`` (P0 by default) after a fault
leaves the muscle to swing freely about its equilibrium under ``P_s``: the
benchmark plant (2) is lightly damped (B ~ 0.7 1/s, K ~ 5 1/s^2, a damping
ratio of ~0.15), so a fault latched at speed swings it past its limits (x1 at
0.031 m against k_s1 = 0.02 m), and after ``reset_fault`` the swing is still
going at the iteration boundary and latches the next fault.

The hold instead regulates the muscle to rest at ``x_rest`` (``hold.rest_position``,
0 by default: the equilibrium under P0, the origin of (2)), along a ramp, inside the
valve's range, feeding forward the input that holds the model in equilibrium::

    r(t)     : quintic from the latched position x1(t_f) to x_rest in hold.ramp_duration
    u        = u_eq(r) + kp (r - x1) + kd (r' - x2),   P = clip(P0 + u, valve range)
    u_eq(r)  : a(r, 0, u_eq) = 0, linearised: -(a(0,0,0) + da/dx r) / (da/du)
    kp = wn^2 / g,  kd = 2 zeta wn / g,  g = da/du     (hold.bandwidth wn, hold.damping_ratio)

``a(x1, x2, u)`` is the scenario's plant model (3) linearised at rest,
averaged over one period (the benchmark's B(t), K(t) vary).  With the plant's own
stiffness and damping added, the regulated loop is ``x'' + (B + 2 zeta wn) x' +
(K + wn^2) x``: faster and better damped than the design.  At rest the command is
``P0 + u_eq(x_rest)`` (P0 itself at the default rest).  The watchdog (no
samples to regulate on) still commands ``watchdog.safe_pressure``.  The reference
velocity starts at 0, so the first command
already brakes the muscle.  Per sample: a dozen float operations, no allocation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pm_description.numerics import SCALAR
from pm_description.plant import BenchmarkPlant, PhysicalPlant
from pm_description.scenario import ScenarioError

__all__ = ["HoldSettings", "SafeHold", "HOLD_MODES", "hold_parameters"]

#: ``hold.mode``: ``regulate`` (the ramped PD hold, default) or ``safe_pressure``
#: (step to the safe pressure and let go, as before).
HOLD_MODES = ("regulate", "safe_pressure")


def hold_parameters() -> tuple[tuple[str, object, str], ...]:
    """Return the hold's node parameters as (name, default, description)."""
    return (
        ("hold.mode", "regulate",
         "after a latched fault: regulate (a ramped PD hold to rest at hold.rest_position, "
         "feeding forward the plant's equilibrium input, inside the valve range) or "
         "safe_pressure (step to watchdog.safe_pressure and let the muscle swing)"),
        ("hold.rest_position", 0.0,
         "where the hold brings the muscle to rest (x = 0: the equilibrium under P0 of (2)) [m]"),
        ("hold.bandwidth", 15.0, "natural frequency wn of the hold's PD regulator [rad/s]"),
        ("hold.damping_ratio", 1.0, "damping ratio zeta of the hold's PD regulator"),
        ("hold.ramp_duration", 1.0,
         "the hold's reference goes from the latched position to rest in this time [s]"),
        ("hold.reentry_duration", 0.5,
         "after reset_fault, the quintic of the lead-in back onto the orbit lasts at least "
         "this long (no dwell: the hold has the muscle at rest) [s]"),
    )


@dataclass(frozen=True)
class HoldSettings:
    """The hold's parameters (:func:`hold_parameters`), checked."""

    mode: str = "regulate"
    rest_position: float = 0.0
    bandwidth: float = 15.0
    damping_ratio: float = 1.0
    ramp_duration: float = 1.0
    reentry_duration: float = 0.5

    def __post_init__(self) -> None:
        if self.mode not in HOLD_MODES:
            raise ScenarioError(f"hold.mode = {self.mode!r} must be one of "
                                f"{', '.join(HOLD_MODES)}")
        for name in ("bandwidth", "damping_ratio", "ramp_duration", "reentry_duration"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ScenarioError(f"hold.{name} = {value!r} must be a finite value > 0")
        if not (isinstance(self.rest_position, float) and math.isfinite(self.rest_position)):
            raise ScenarioError(f"hold.rest_position = {self.rest_position!r} m must be finite")

    @property
    def regulates(self) -> bool:
        return self.mode == "regulate"


class SafeHold:
    """The ramped PD hold of one trial (module docstring); built once, at the reference."""

    def __init__(self, settings: HoldSettings, plant: BenchmarkPlant | PhysicalPlant,
                 nominal_pressure_pa: float, valve_range: tuple[float, float],
                 sample_period: float, period: float, position_limit: float) -> None:
        self.settings = settings
        self._p0_kpa = nominal_pressure_pa / 1000.0
        self._low, self._high = valve_range
        rest = settings.rest_position
        if not abs(rest) < 0.5 * position_limit:
            raise ScenarioError(f"hold.rest_position = {rest!r} m must be within half the "
                                f"position limit (|x| < {0.5 * position_limit:g} m)")
        high = bool(plant.is_high_pressure(0.0, SCALAR))
        accel = plant.dynamics(True, high, SCALAR)
        times = np.linspace(0.0, period, 16, endpoint=False)
        dx, du = 1e-4, 1e-2
        a0 = float(np.mean([accel(t, 0.0, 0.0, 0.0) for t in times]))
        a_x = float(np.mean([(accel(t, dx, 0.0, 0.0) - accel(t, -dx, 0.0, 0.0)) / (2 * dx)
                             for t in times]))
        a_u = float(np.mean([(accel(t, 0.0, 0.0, du) - accel(t, 0.0, 0.0, -du)) / (2 * du)
                             for t in times]))
        if not (a_x < 0.0 and a_u > 0.0):
            raise ScenarioError(f"the plant at P0 has da/dx = {a_x:.4g} 1/s^2 and da/du = "
                                f"{a_u:.4g} m/(s^2 kPa): the hold needs a restoring spring "
                                "(< 0) and a positive input gain (> 0)")
        #: u_eq(x) = u_rest + ff_slope (x - rest): the equilibrium input (kPa) near rest.
        self.rest_position = rest
        self.u_rest = -(a0 + a_x * rest) / a_u
        self._ff_slope = -a_x / a_u
        wn, zeta = settings.bandwidth, settings.damping_ratio
        self.kp = wn * wn / a_u                      # kPa/m
        self.kd = 2.0 * zeta * wn / a_u              # kPa s/m
        self.rest_pressure = min(max((self._p0_kpa + self.u_rest) * 1000.0, self._low),
                                 self._high)
        self._ramp_samples = max(1, int(round(settings.ramp_duration / sample_period)))
        self._ramp_time = self._ramp_samples * sample_period
        self._start = 0.0
        self._j = 0

    def start(self, x1: float) -> None:
        """Begin holding from the latched position ``x1``: the ramp starts there."""
        self._start = float(x1)
        self._j = 0

    def command(self, x1: float, x2: float) -> float:
        """Return the absolute pressure [Pa] answering the next sample of the hold."""
        j = self._j
        rest = self.rest_position
        if j < self._ramp_samples:
            s = j / self._ramp_samples
            span = rest - self._start
            r = self._start + span * s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
            v = span * s * s * (30.0 + s * (-60.0 + 30.0 * s)) / self._ramp_time
            self._j = j + 1
        else:
            r, v = rest, 0.0
        u = (self.u_rest + self._ff_slope * (r - rest)
             + self.kp * (r - x1) + self.kd * (v - x2))
        pressure = (self._p0_kpa + u) * 1000.0
        if pressure < self._low:
            return self._low
        if pressure > self._high:
            return self._high
        return pressure
