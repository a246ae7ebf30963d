"""Pneumatic-muscle plant models of the paper, pure Python (no rclpy).

Two plants, both selectable in a scenario:

* :class:`BenchmarkPlant` -- "the paper's benchmark": the normalized model (2)
  ``x'' + B x' + K x = (a x' + b x + c) u`` with the time-varying, piecewise
  ``B(t)``, ``K(t)`` of Fig. 2 and the constants ``a, b, c`` of Section V.
* :class:`PhysicalPlant` -- the three-element model (1)
  ``M x_s'' + B(P) x_s' + K(P) x_s = F(P) - M g`` with the Section V
  coefficients (pressures in Pa), reported in the normalized coordinates
  ``x = x_s - x0``, ``u = P - P0`` so that the same controller drives it.

Units (the one place that states them; see also docs/running.md "Units"): SI
throughout -- metres, seconds, newtons, pascals -- except the control input
``u = P - P0`` of the benchmark, which the paper fixes in **kPa** (Section V:
P0 = 338.536 kPa, the K branch switches at P = 330 kPa).  The ROS interface
carries absolute pressure in Pa; only the pure core speaks kPa.

Decisions on what the paper leaves open (docs/paper_decisions.md, decisions 5 and 6):

* Inflation versus deflation is decided by the sign of dP/dt.  Under a
  zero-order-hold command dP/dt is an impulse at each sample, so the branch
  for the interval ``[t_k, t_k+1)`` is *inflation* when ``u_k > u_{k-1}``,
  *deflation* when ``u_k < u_{k-1}``, and unchanged when they are equal.  A
  simulation starts in the inflation branch with ``u_{-1} = 0``.
* The K branch is chosen by the absolute pressure of the held command:
  ``P = P0 + u <= 330 kPa``.
* The coefficients quoted for (1) do not reproduce the quoted (2) values;
  both plants are kept, and :meth:`PhysicalPlant.normalized` gives the exact
  reduction of (1) to (2).  Note that the reduction gives
  ``c = (F1 - K1 x0) / M``; the paper prints ``+ K1 x0`` (a sign typo: expand
  ``K(P) x_s = (K1 P0 + K0 + K1 u)(x + x0)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from .numerics import ARRAY, SCALAR, Ops

__all__ = [
    "STANDARD_GRAVITY",
    "BenchmarkParameters",
    "PhysicalParameters",
    "NormalizedCoefficients",
    "Friction",
    "SensorNoise",
    "Dynamics",
    "Plant",
    "BenchmarkPlant",
    "PhysicalPlant",
    "PlantSimulator",
    "Valve",
]

STANDARD_GRAVITY = 9.80665  # m/s^2
PA_PER_KPA = 1000.0


@dataclass(frozen=True)
class BenchmarkParameters:
    """Normalized model (2) with Fig. 2's time-varying B(t), K(t).

    ``B_in(t) = 0.69 + 0.069 sin(4 pi t)``, ``B_de(t) = 0.72 + 0.072 sin(4 pi t)``,
    ``K_{P<=330kPa}(t) = 5.27 + 0.53 sin(4 pi t)``,
    ``K_{P>330kPa}(t) = 4.01 + 0.4 sin(4 pi t)``;
    ``a = 0.5e-4``, ``b = 0.6e-2``, ``c = 0.05`` (Section V).  Units: B in 1/s,
    K in 1/s^2, a in m/(s kPa) per (m/s), b in 1/(s^2 kPa), c in m/(s^2 kPa).
    """

    damping_inflation_mean: float = 0.69
    damping_inflation_amplitude: float = 0.069
    damping_deflation_mean: float = 0.72
    damping_deflation_amplitude: float = 0.072
    stiffness_low_pressure_mean: float = 5.27
    stiffness_low_pressure_amplitude: float = 0.53
    stiffness_high_pressure_mean: float = 4.01
    stiffness_high_pressure_amplitude: float = 0.4
    variation_frequency: float = 2.0  # Hz: sin(4 pi t)
    a: float = 0.5e-4
    b: float = 0.6e-2
    c: float = 0.05
    nominal_pressure_kpa: float = 338.536
    stiffness_switch_pressure_kpa: float = 330.0

    @property
    def stiffness_switch_u(self) -> float:
        """The K branch boundary in the control coordinate u = P - P0 (kPa)."""
        return self.stiffness_switch_pressure_kpa - self.nominal_pressure_kpa

    def sup_stiffness(self) -> float:
        return max(abs(self.stiffness_low_pressure_mean)
                   + abs(self.stiffness_low_pressure_amplitude),
                   abs(self.stiffness_high_pressure_mean)
                   + abs(self.stiffness_high_pressure_amplitude))

    def sup_damping(self) -> float:
        return max(abs(self.damping_inflation_mean) + abs(self.damping_inflation_amplitude),
                   abs(self.damping_deflation_mean) + abs(self.damping_deflation_amplitude))


@dataclass(frozen=True)
class NormalizedCoefficients:
    """Constant coefficients of the form (2) (B, K in SI; a, b, c per kPa)."""

    B: float
    K: float
    a: float
    b: float
    c: float
    x0: float


@dataclass(frozen=True)
class PhysicalParameters:
    """Three-element model (1) with the Section V coefficients (pressure in Pa).

    ``B(P) = 2.27e-4 P + 2435`` (inflation), ``3.2e-3 P + 2522`` (deflation);
    ``K(P) = -0.21 P + 9e4`` (P <= 3.3e5 Pa), ``0.011 P + 1.8e4`` (P > 3.3e5 Pa);
    ``F(P) = 0.0022 P - 202.32``; a 35 N load; ``P0 = 338.536 kPa``.
    """

    damping_inflation_slope: float = 2.27e-4
    damping_inflation_offset: float = 2435.0
    damping_deflation_slope: float = 3.2e-3
    damping_deflation_offset: float = 2522.0
    stiffness_low_slope: float = -0.21
    stiffness_low_offset: float = 9.0e4
    stiffness_high_slope: float = 0.011
    stiffness_high_offset: float = 1.8e4
    stiffness_switch_pressure: float = 3.3e5  # Pa
    force_slope: float = 0.0022
    force_offset: float = -202.32
    load_weight: float = 35.0  # N
    gravity: float = STANDARD_GRAVITY
    nominal_pressure: float = 338536.0  # Pa

    @property
    def mass(self) -> float:
        return self.load_weight / self.gravity

    def _stiffness_branch(self, pressure: float) -> tuple[float, float]:
        if pressure <= self.stiffness_switch_pressure:
            return self.stiffness_low_slope, self.stiffness_low_offset
        return self.stiffness_high_slope, self.stiffness_high_offset

    def equilibrium_contraction(self) -> float:
        """x0 solving K(P0) x0 = F(P0) - M g (paper, after (1))."""
        k1, k0 = self._stiffness_branch(self.nominal_pressure)
        p0 = self.nominal_pressure
        return (self.force_slope * p0 + self.force_offset - self.load_weight) / (k1 * p0 + k0)

    def normalized(self, inflating: bool = True) -> NormalizedCoefficients:
        """Exact reduction of (1) to (2) around (P0, x0), in P0's K branch.

        With ``x = x_s - x0`` and ``u = P - P0``::

            B = (B1 P0 + B0)/M, K = (K1 P0 + K0)/M,
            a = -B1/M, b = -K1/M, c = (F1 - K1 x0)/M.

        a, b, c are returned per kPa (u in kPa), B and K in SI.
        """
        m = self.mass
        p0 = self.nominal_pressure
        if inflating:
            b1, b0 = self.damping_inflation_slope, self.damping_inflation_offset
        else:
            b1, b0 = self.damping_deflation_slope, self.damping_deflation_offset
        k1, k0 = self._stiffness_branch(p0)
        x0 = self.equilibrium_contraction()
        return NormalizedCoefficients(
            B=(b1 * p0 + b0) / m,
            K=(k1 * p0 + k0) / m,
            a=-b1 / m * PA_PER_KPA,
            b=-k1 / m * PA_PER_KPA,
            c=(self.force_slope - k1 * x0) / m * PA_PER_KPA,
            x0=x0,
        )


@dataclass(frozen=True)
class Friction:
    """Optional friction d(x, t) of (3), as an acceleration (m/s^2).

    ``d = -(coulomb * tanh(x2 / velocity_scale) + viscous * x2)``: smooth, so
    locally Lipschitz (Assumption 1) with
    ``|d(x) - d(x_r)| <= (coulomb / velocity_scale + viscous) |e2|``,
    which :meth:`lipschitz_bound` returns as the beta of (4).  Off by default.
    """

    coulomb: float = 0.0
    viscous: float = 0.0
    velocity_scale: float = 0.01

    @property
    def enabled(self) -> bool:
        return self.coulomb != 0.0 or self.viscous != 0.0

    def lipschitz_bound(self) -> float:
        return abs(self.coulomb) / self.velocity_scale + abs(self.viscous)


@dataclass(frozen=True)
class SensorNoise:
    """Optional zero-mean Gaussian noise on the measured x1 (m) and x2 (m/s)."""

    position_std: float = 0.0
    velocity_std: float = 0.0
    seed: int = 0

    @property
    def enabled(self) -> bool:
        return self.position_std > 0.0 or self.velocity_std > 0.0

    def source(self, batch_shape: tuple[int, ...] = ()) -> Callable[[], tuple[Any, Any]]:
        """Return a function drawing one sample's (position, velocity) noise.

        The offline run and the simulator node both draw through this, from a
        generator seeded with ``seed`` and in the same order, so the same
        scenario gives the same noise in both.  Disabled noise draws nothing.
        """
        if not self.enabled:
            return lambda: (0.0, 0.0)
        rng = np.random.default_rng(self.seed)
        position_std, velocity_std = self.position_std, self.velocity_std
        if batch_shape == ():
            def draw() -> tuple[float, float]:
                n = rng.standard_normal(2)
                return float(n[0]) * position_std, float(n[1]) * velocity_std
            return draw
        shape = (2,) + tuple(batch_shape)

        def draw_batch() -> tuple[Any, Any]:
            n = rng.standard_normal(shape)
            return n[0] * position_std, n[1] * velocity_std
        return draw_batch

    def source_per_set(self, seeds: Sequence[int],
                       block: int = 1000) -> Callable[[], tuple[Any, Any]]:
        """Return a function drawing one sample's noise for a batch, one generator per set.

        Set ``s`` draws from a generator seeded with ``seeds[s]``, in the order
        :meth:`source` draws for a single system (one ``standard_normal(2)``,
        position then velocity, per sample): each set gets bit for bit the noise of
        a run of it alone with ``seed = seeds[s]``, whatever the batch it runs in
        (a study's chunks).  ``source(batch_shape)`` instead draws one array for
        the whole batch from ``seed``, so there a set's noise depends on the batch.
        The draws are made ``block`` samples at a time (the generators' streams do
        not depend on how many values a call takes).  Disabled noise draws nothing.
        """
        if not self.enabled:
            return lambda: (0.0, 0.0)
        if block < 1:
            raise ValueError(f"block = {block!r} must be >= 1")
        generators = [np.random.default_rng(int(seed)) for seed in seeds]
        if not generators:
            raise ValueError("source_per_set needs at least one seed")
        position_std, velocity_std = self.position_std, self.velocity_std
        pending: list[tuple[Any, Any]] = []

        def refill() -> None:
            normals = np.stack([rng.standard_normal((block, 2)) for rng in generators], axis=-1)
            positions = normals[:, 0, :] * position_std  # (block, sets)
            velocities = normals[:, 1, :] * velocity_std
            pending.extend(zip(positions[::-1], velocities[::-1]))

        def draw_per_set() -> tuple[Any, Any]:
            if not pending:
                refill()
            return pending.pop()
        return draw_per_set


#: dx2/dt as a function of (t, x1, x2, u) on fixed branches (:meth:`Plant.dynamics`).
Dynamics = Callable[[Any, Any, Any, Any], Any]


class Plant(Protocol):
    """A plant in the normalized coordinates of (2)/(3): x1 (m), x2 (m/s), u (kPa)."""

    name: str
    friction: Friction

    def accelerations(self, t: Any, x1: Any, x2: Any, u: Any, inflating: Any,
                      high_pressure: Any, ops: Ops) -> Any:
        """dx2/dt of (3) under command u held on the given branches."""

    def dynamics(self, inflating: Any, high_pressure: Any, ops: Ops) -> Dynamics:
        """Return ``f(t, x1, x2, u)`` = dx2/dt of (3) on the given branches.

        Everything that depends on the branches is selected only once (on floats, once
        per plant).  ``accelerations`` is
        ``dynamics(inflating, high_pressure, ops)(t, x1, x2, u)``.
        """

    def is_high_pressure(self, u: Any, ops: Ops) -> Any:
        """Return True where the held command puts P above the K switch pressure."""

    def gain(self, x1: Any, x2: Any, inflating: bool = True) -> Any:
        """Return the input gain g(x) of (3) on an inflation branch.

        For bounds and checks; not used to simulate.
        """


def _friction_acceleration(friction: Friction, x2: Any, ops: Ops) -> Any:
    return -(friction.coulomb * ops.tanh(x2 / friction.velocity_scale) + friction.viscous * x2)


class _BranchedPlant:
    """What both plant models share: a sample's dynamics come from one of four branches.

    The branches are inflating or not, above or below the pressure threshold; they are
    built once per plant for floats (:func:`_cached_branches`) and per call for arrays;
    each model writes its ``_branch_dynamics``.
    """

    def accelerations(self, t: Any, x1: Any, x2: Any, u: Any, inflating: Any,
                      high_pressure: Any, ops: Ops) -> Any:
        return self.dynamics(inflating, high_pressure, ops)(t, x1, x2, u)

    def dynamics(self, inflating: Any, high_pressure: Any, ops: Ops) -> Dynamics:
        """See :meth:`Plant.dynamics`."""
        if ops is SCALAR:
            return _cached_branches(self, ops)[inflating, high_pressure]
        return self._branch_dynamics(inflating, high_pressure, ops)

    def _branch_dynamics(self, inflating: Any, high_pressure: Any, ops: Ops) -> Dynamics:
        raise NotImplementedError


@dataclass(frozen=True)
class BenchmarkPlant(_BranchedPlant):
    """The paper's benchmark: (2)/(3) with Fig. 2 parameters."""

    params: BenchmarkParameters = field(default_factory=BenchmarkParameters)
    friction: Friction = field(default_factory=Friction)
    name: str = "benchmark"

    def _branch_coefficients(self, inflating: Any, high_pressure: Any,
                             ops: Ops) -> tuple[Any, Any, Any, Any]:
        """(mean, amplitude) of B and of K on the given inflation and pressure branches."""
        p = self.params
        where = ops.where
        return (where(inflating, p.damping_inflation_mean, p.damping_deflation_mean),
                where(inflating, p.damping_inflation_amplitude, p.damping_deflation_amplitude),
                where(high_pressure, p.stiffness_high_pressure_mean,
                      p.stiffness_low_pressure_mean),
                where(high_pressure, p.stiffness_high_pressure_amplitude,
                      p.stiffness_low_pressure_amplitude))

    def coefficients(self, t: Any, inflating: Any, high_pressure: Any, ops: Ops) -> tuple[Any, Any]:
        """(B(t), K(t)) of Fig. 2 on the given inflation and pressure branches."""
        b_mean, b_amp, k_mean, k_amp = self._branch_coefficients(inflating, high_pressure, ops)
        s = ops.sin(2.0 * math.pi * self.params.variation_frequency * t)
        return b_mean + b_amp * s, k_mean + k_amp * s

    def is_high_pressure(self, u: Any, ops: Ops) -> Any:
        # Compared in absolute pressure: 338.536 + (-8.536) is exactly 330.0, while
        # u > 330 - 338.536 (= -8.536000000000001) would misplace P = 330 kPa.
        p = self.params
        return p.nominal_pressure_kpa + u > p.stiffness_switch_pressure_kpa

    def gain(self, x1: Any, x2: Any, inflating: bool = True) -> Any:
        p = self.params
        return p.a * x2 + p.b * x1 + p.c

    def _branch_dynamics(self, inflating: Any, high_pressure: Any, ops: Ops) -> Dynamics:
        """``-K(t) x1 - B(t) x2 + (a x2 + b x1 + c) u [+ d]`` for one branch."""
        p = self.params
        b_mean, b_amp, k_mean, k_amp = self._branch_coefficients(inflating, high_pressure, ops)
        omega = 2.0 * math.pi * p.variation_frequency
        a, b, c = p.a, p.b, p.c
        sin = ops.sin
        friction = self.friction if self.friction.enabled else None

        def f(t: Any, x1: Any, x2: Any, u: Any) -> Any:
            s = sin(omega * t)
            accel = (-(k_mean + k_amp * s) * x1 - (b_mean + b_amp * s) * x2
                     + (a * x2 + b * x1 + c) * u)
            if friction is not None:
                accel = accel + _friction_acceleration(friction, x2, ops)
            return accel
        return f


def _cached_branches(plant: Any, ops: Ops) -> dict[tuple[bool, bool], Dynamics]:
    """Return the plant's four float-backend branch functions, built once.

    They are a cache on the frozen instance, not a field: ``replace`` and ``==`` ignore it.
    """
    try:
        return plant.__dict__["_scalar_dynamics"]
    except KeyError:
        table = {(i, h): plant._branch_dynamics(i, h, ops)
                 for i in (True, False) for h in (True, False)}
        object.__setattr__(plant, "_scalar_dynamics", table)
        return table


@dataclass(frozen=True)
class PhysicalPlant(_BranchedPlant):
    """Model (1) integrated in (x_s, P), reported as x = x_s - x0, u = (P - P0) in kPa."""

    params: PhysicalParameters = field(default_factory=PhysicalParameters)
    friction: Friction = field(default_factory=Friction)
    name: str = "physical"

    @property
    def x0(self) -> float:
        return self.params.equilibrium_contraction()

    def is_high_pressure(self, u: Any, ops: Ops) -> Any:
        p = self.params
        return p.nominal_pressure + u * PA_PER_KPA > p.stiffness_switch_pressure

    def gain(self, x1: Any, x2: Any, inflating: bool = True) -> Any:
        n = self.params.normalized(inflating)
        return n.a * x2 + n.b * x1 + n.c

    def _branch_dynamics(self, inflating: Any, high_pressure: Any, ops: Ops) -> Dynamics:
        """(1) with B, K, F at the held pressure, in x = x_s - x0, for one branch."""
        p = self.params
        where = ops.where
        b1 = where(inflating, p.damping_inflation_slope, p.damping_deflation_slope)
        b0 = where(inflating, p.damping_inflation_offset, p.damping_deflation_offset)
        k1 = where(high_pressure, p.stiffness_high_slope, p.stiffness_low_slope)
        k0 = where(high_pressure, p.stiffness_high_offset, p.stiffness_low_offset)
        p0, f1, f0 = p.nominal_pressure, p.force_slope, p.force_offset
        x0 = self.x0
        load, mass = p.load_weight, p.mass
        friction = self.friction if self.friction.enabled else None

        def f(t: Any, x1: Any, x2: Any, u: Any) -> Any:
            pressure = p0 + u * PA_PER_KPA
            damping = b1 * pressure + b0
            stiffness = k1 * pressure + k0
            force = f1 * pressure + f0
            accel = (force - load - damping * x2 - stiffness * (x1 + x0)) / mass
            if friction is not None:
                accel = accel + _friction_acceleration(friction, x2, ops)
            return accel
        return f


class PlantSimulator:
    """Integrates a plant under a zero-order-hold command, one sample at a time.

    Classical RK4 with ``substeps`` steps per sample period ``dt``.  The
    inflation/deflation and K branches are fixed over a sample interval (they
    depend on the held command only, see the module docstring), so the
    right-hand side is smooth within each RK4 step.

    ``x1``, ``x2`` may be floats (one system) or arrays of shape ``(S,)``
    (a batch of systems integrated together); the backend follows.
    """

    def __init__(self, plant: Plant, dt: float, x1: Any = 0.0, x2: Any = 0.0,
                 t0: float = 0.0, substeps: int = 1) -> None:
        if not dt > 0.0 or not math.isfinite(dt):
            raise ValueError(f"sample period dt = {dt!r} must be a positive finite number")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps = {substeps!r} must be a whole number >= 1")
        self.plant = plant
        self.dt = float(dt)
        self.substeps = int(substeps)
        batch = np.ndim(x1) > 0 or np.ndim(x2) > 0
        self._ops = ARRAY if batch else SCALAR
        if batch:
            shape = np.broadcast_shapes(np.shape(x1), np.shape(x2))
            self.x1: Any = np.broadcast_to(np.asarray(x1, dtype=float), shape).copy()
            self.x2: Any = np.broadcast_to(np.asarray(x2, dtype=float), shape).copy()
            self.inflating: Any = np.ones(shape, dtype=bool)
            self.previous_command: Any = np.zeros(shape)
        else:
            self.x1 = float(x1)
            self.x2 = float(x2)
            self.inflating = True
            self.previous_command = 0.0
        self.t = float(t0)
        self.steps_taken = 0
        self._t0 = float(t0)
        self._batch = batch
        self._h = self.dt / self.substeps
        self._half = 0.5 * self._h
        self._sixth = self._h / 6.0
        self._dynamics = plant.dynamics
        self._is_high = plant.is_high_pressure

    def step(self, u: Any) -> None:
        """Advance one sample period holding command ``u`` (kPa)."""
        ops = self._ops
        if self._batch:
            self.inflating = ops.where(u > self.previous_command, True,
                                       ops.where(u < self.previous_command, False,
                                                 self.inflating))
        elif u > self.previous_command:
            self.inflating = True
        elif u < self.previous_command:
            self.inflating = False
        self.previous_command = u
        # The branches are fixed over the sample: the plant selects what depends on them
        # once (dynamics), the RK4 stages evaluate only what varies with t, x and u.
        f = self._dynamics(self.inflating, self._is_high(u, ops), ops)
        h = self._h
        half = self._half
        sixth = self._sixth
        x1, x2 = self.x1, self.x2
        t = self.t
        for _ in range(self.substeps):
            a1 = f(t, x1, x2, u)
            y2 = x2 + half * a1
            mid = t + half
            a2 = f(mid, x1 + half * x2, y2, u)
            z2 = x2 + half * a2
            a3 = f(mid, x1 + half * y2, z2, u)
            w2 = x2 + h * a3
            a4 = f(t + h, x1 + h * z2, w2, u)
            x1 = x1 + sixth * (x2 + 2.0 * y2 + 2.0 * z2 + w2)
            x2 = x2 + sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            t = t + h
        self.x1, self.x2 = x1, x2
        steps = self.steps_taken + 1
        self.steps_taken = steps
        # Time from the step count, not by accumulation, so that sample k is
        # always at t0 + k dt exactly as the controller and reference see it.
        self.t = self._t0 + steps * self.dt

    def hold(self) -> None:
        """Advance one sample period with the state held where it is.

        For a plant that waits, clamped, for the controller to take over (a
        realtime simulator before the first command): time runs on, so sample k
        stays at ``t0 + k dt``, but nothing moves.
        """
        self.steps_taken += 1
        self.t = self._t0 + self.steps_taken * self.dt


@dataclass(frozen=True)
class Valve:
    """The proportional pressure valve between a command and the muscle.

    Commands cross the interface as absolute pressure in Pa (``(P0 + u) * 1000``);
    the valve applies it within its range ``[min_pressure, max_pressure]``
    (a regulator can neither exceed its supply nor go below vacuum) and the
    plant sees ``u = P / 1000 - P0`` in kPa.  The simulator node applies every
    received command through :meth:`applied_command`, and the offline run
    passes its ``u`` through :meth:`command_through_valve`, so both apply
    bit-for-bit the same input (the paper's case 2 amplifies a last-bit
    difference to kPa within an iteration).
    """

    nominal_pressure: float  # P0, Pa
    min_pressure: float = 0.0  # Pa (absolute)
    max_pressure: float = 800000.0  # Pa (absolute)

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_pressure < self.nominal_pressure < self.max_pressure:
            raise ValueError(
                f"valve range [{self.min_pressure}, {self.max_pressure}] Pa must hold "
                f"P0 = {self.nominal_pressure} Pa strictly inside, with min >= 0")

    def applied_command(self, pressure_pa: float) -> float:
        """Return the u (kPa) that the plant receives for a commanded absolute pressure in Pa."""
        if pressure_pa < self.min_pressure:
            pressure_pa = self.min_pressure
        elif pressure_pa > self.max_pressure:
            pressure_pa = self.max_pressure
        return pressure_pa / PA_PER_KPA - self.nominal_pressure / PA_PER_KPA

    def command_through_valve(self, u_kpa: Any, ops: Ops = SCALAR) -> Any:
        """Return what the plant receives for a law output ``u`` sent over the interface.

        The same arithmetic as the controller's ``(P0 + u) * 1000`` followed by
        :meth:`applied_command`; ``ops`` is the backend (floats or arrays).
        """
        p0_kpa = self.nominal_pressure / PA_PER_KPA
        pressure = ops.clip((p0_kpa + u_kpa) * PA_PER_KPA, self.min_pressure, self.max_pressure)
        return pressure / PA_PER_KPA - self.nominal_pressure / PA_PER_KPA


def with_friction(plant: Any, friction: Friction) -> Any:
    """Return a copy of ``plant`` with the given friction model."""
    return replace(plant, friction=friction)
