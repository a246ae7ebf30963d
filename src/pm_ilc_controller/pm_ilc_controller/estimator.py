"""State estimation for the law: a steady-state Kalman filter on the plant model (2).

The law (4)-(6) needs x1 and x2.  A real length sensor is noisy and a rig often
has no velocity sensor; fed the raw samples, the sign switching of (4) and the
learning law (5) amplify the noise (docs/estimation.md).  The filter here gives
the law ``x_hat = (x1_hat, x2_hat)`` from noisy length and velocity
(``estimator.sensing = length_velocity``) or from the length alone (``length``).

Model: the normalized plant (2) ``x'' = -K x1 - B x2 + (a x2 + b x1 + c) u``
with the controller's own nominal coefficients (``estimator.model.*``), held
over a sample period ``h`` (the command is zero-order held)::

    acc    = -K x1 - B x2 + (a x2 + b x1 + c) u
    x1(+)  = x1 + h x2 + h^2/2 acc
    x2(+)  = x2 + h acc

with the *applied* input u (the law's output of the sample before).  Model
error (the time-varying B(t), K(t) of Fig. 2, the pressure branches, friction)
enters as a white acceleration of std ``estimator.process_std`` held over the
sample.  The correction uses the *steady-state* gain of the filter on the model
at u = 0 (the discrete algebraic Riccati equation, solved once at start-up):

    x_hat = x_pred + L (z - H x_pred)

so a sample costs a handful of multiply-adds and its estimation-error
covariance is a fixed, known matrix (:attr:`SteadyStateKalman.covariance`):
:mod:`.preconditions` checks the barriers against it (4 sigma).  The input-
dependent terms ``a u``, ``b u`` of (2) are kept in the prediction but not in
the gain: at |u| <= 30 kPa they change the model's matrix by under 5 %.

Pure: no rclpy.  The law (:class:`pm_ilc_controller.law.IterativeLaw`) owns one,
so the controller node and the offline run estimate sample for sample alike.
``x`` may be floats or arrays of shape ``(S,)`` (a sweep); the gains are scalars.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pm_description.scenario import ControllerSettings, ScenarioError

__all__ = ["ESTIMATOR_KINDS", "SENSING", "SteadyStateKalman", "make_estimator",
           "estimation_error_std", "check_estimator_settings", "riccati_steady_state"]

#: ``estimator.kind``: ``none`` (the law gets the samples as measured, the paper's
#: assumption of exact states) or ``kalman`` (:class:`SteadyStateKalman`).
ESTIMATOR_KINDS = ("none", "kalman")
#: ``estimator.sensing``: which of the sample's values the filter reads.
SENSING = ("length_velocity", "length")


def check_estimator_settings(s: ControllerSettings) -> list[str]:
    """Return what is wrong with the estimator's settings (empty if nothing)."""
    problems: list[str] = []
    if s.estimator not in ESTIMATOR_KINDS:
        problems.append(f"estimator.kind = {s.estimator!r} must be one of "
                        f"{', '.join(ESTIMATOR_KINDS)}")
    if s.estimator_sensing not in SENSING:
        problems.append(f"estimator.sensing = {s.estimator_sensing!r} must be one of "
                        f"{', '.join(SENSING)}")
    named = (("estimator.position_std", s.estimator_position_std),
             ("estimator.velocity_std", s.estimator_velocity_std),
             ("estimator.process_std", s.estimator_process_std),
             ("estimator.model.stiffness", s.estimator_stiffness),
             ("estimator.model.damping", s.estimator_damping),
             ("sample period", s.sample_period))
    named += tuple((f"estimator.model.input_gain[{i}]", v)
                   for i, v in enumerate(s.estimator_input_gain))
    for name, value in named:
        if np.ndim(value) != 0:
            problems.append(f"{name} = {value!r} must be one number (the estimator is not swept)")
        elif not math.isfinite(float(value)):
            problems.append(f"{name} = {float(value)!r} must be finite")
    if problems:
        return problems
    for name, value in named[:3]:
        if float(value) < 0.0:
            problems.append(f"{name} = {float(value):.6g} must be >= 0")
    if not float(s.sample_period) > 0.0:
        problems.append(f"sample period = {float(s.sample_period)!r} s must be > 0")
    if s.estimator == "kalman" and not problems:
        if not float(s.estimator_position_std) > 0.0:
            problems.append(f"estimator.position_std = {float(s.estimator_position_std):.6g} "
                            "must be > 0 with estimator.kind = kalman (the filter weighs the "
                            "length samples by it)")
        if s.estimator_sensing == "length_velocity" and not float(s.estimator_velocity_std) > 0:
            problems.append(f"estimator.velocity_std = {float(s.estimator_velocity_std):.6g} "
                            "must be > 0 with estimator.sensing = length_velocity")
        if not float(s.estimator_process_std) > 0.0:
            problems.append(f"estimator.process_std = {float(s.estimator_process_std):.6g} "
                            "must be > 0 with estimator.kind = kalman (the model is never exact)")
    return problems


def _model(s: ControllerSettings) -> tuple[np.ndarray, np.ndarray]:
    """Return the transition F (u = 0) and the process-noise input G of the sampled model."""
    h = float(s.sample_period)
    k, b = float(s.estimator_stiffness), float(s.estimator_damping)
    half = 0.5 * h * h
    transition = np.array([[1.0 - half * k, h - half * b], [-h * k, 1.0 - h * b]])
    noise_input = np.array([[half], [h]])
    return transition, noise_input


def _measurement(s: ControllerSettings) -> tuple[np.ndarray, np.ndarray]:
    """Return H and R of the sensing mode."""
    r1 = float(s.estimator_position_std) ** 2
    if s.estimator_sensing == "length":
        return np.array([[1.0, 0.0]]), np.array([[r1]])
    return np.eye(2), np.diag([r1, float(s.estimator_velocity_std) ** 2])


def riccati_steady_state(transition: np.ndarray, process: np.ndarray, sensing: np.ndarray,
                         noise: np.ndarray, tolerance: float = 1e-13,
                         max_steps: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """Return the steady-state gain L and a-posteriori covariance P of a Kalman filter.

    Iterates the Riccati recursion (predict ``M = F P F^T + Q``, correct
    ``L = M H^T (H M H^T + R)^-1``, ``P = (I - L H) M (I - L H)^T + L R L^T``)
    from ``P = Q`` until P changes by less than ``tolerance`` relative.
    """
    covariance = process.copy()
    identity = np.eye(transition.shape[0])
    for _ in range(max_steps):
        predicted = transition @ covariance @ transition.T + process
        innovation = sensing @ predicted @ sensing.T + noise
        gain = predicted @ sensing.T @ np.linalg.inv(innovation)
        keep = identity - gain @ sensing
        updated = keep @ predicted @ keep.T + gain @ noise @ gain.T
        if np.max(np.abs(updated - covariance)) <= tolerance * np.max(np.abs(updated)):
            return gain, updated
        covariance = updated
    raise ScenarioError("the estimator's Riccati recursion did not converge: check "
                        "estimator.model.* (a stable plant model) and the noise levels")


@dataclass(frozen=True)
class ErrorStd:
    """Standard deviations of the error of the state the law uses (m, m/s, m/s)."""

    e1: float
    x2: float
    gamma2: float


def estimation_error_std(s: ControllerSettings) -> ErrorStd:
    """Return the std of ``x1``, ``x2`` and ``gamma2`` errors of the state the law is given.

    Without an estimator the law gets the samples: the errors are the sensor noise
    (``estimator.position_std`` and ``velocity_std`` are the controller's statement
    of it).  With the Kalman filter they are its steady-state covariance P.  The
    error of ``gamma2 = x2 - x2r + cos^2(phi1) k1 e1`` is ``dx2 + k1 dx1`` near
    e1 = 0 (where cos^2 = 1, its largest): variance ``P22 + 2 k1 P12 + k1^2 P11``.
    """
    k1 = float(np.max(np.asarray(s.k1, dtype=float)))
    if s.estimator == "kalman":
        p = make_estimator(s).covariance
        p11, p12, p22 = float(p[0, 0]), float(p[0, 1]), float(p[1, 1])
    else:
        p11 = float(s.estimator_position_std) ** 2
        p22 = float(s.estimator_velocity_std) ** 2
        p12 = 0.0
    var_gamma = max(p22 + 2.0 * k1 * p12 + k1 * k1 * p11, 0.0)
    return ErrorStd(math.sqrt(p11), math.sqrt(p22), math.sqrt(var_gamma))


class SteadyStateKalman:
    """Steady-state Kalman filter on the sampled model (2) (module docstring).

    Per sample: :meth:`update` with the measured sample (returns ``x_hat``, what
    the law uses), then :meth:`predict` with the input the law computed for it.
    The first sample initialises the estimate: the length as measured, the
    velocity as measured or, length only, the reference velocity of that sample
    (the trial starts on the orbit or at rest on a lead-in whose velocity is 0).
    """

    def __init__(self, settings: ControllerSettings) -> None:
        problems = check_estimator_settings(settings)
        if problems:
            raise ScenarioError("estimator settings refused: " + "; ".join(problems))
        transition, noise_input = _model(settings)
        process = (float(settings.estimator_process_std) ** 2) * (noise_input @ noise_input.T)
        sensing, noise = _measurement(settings)
        gain, covariance = riccati_steady_state(transition, process, sensing, noise)
        self.gain = gain
        self.covariance = covariance
        self.length_only = settings.estimator_sensing == "length"
        h = float(settings.sample_period)
        a, b, c = (float(v) for v in settings.estimator_input_gain)
        self._constants = (h, 0.5 * h * h, float(settings.estimator_stiffness),
                           float(settings.estimator_damping), a, b, c)
        if self.length_only:
            self._l1, self._l2 = float(gain[0, 0]), float(gain[1, 0])
        else:
            (self._l11, self._l12), (self._l21, self._l22) = gain.tolist()
        self._x1: Any = 0.0
        self._x2: Any = 0.0
        self._u: Any = 0.0
        self.started = False

    def restart(self) -> None:
        """Forget the estimate: the next :meth:`update` initialises it from its sample."""
        self.started = False

    def carry_on(self, other: SteadyStateKalman) -> None:
        """Take ``other``'s estimate and held input (new settings between iterations)."""
        self._x1, self._x2, self._u, self.started = other._x1, other._x2, other._u, other.started

    def update(self, z1: Any, z2: Any, x2_prior: Any) -> tuple[Any, Any]:
        """Correct the prediction with sample ``(z1, z2)``; return ``(x1_hat, x2_hat)``.

        ``z2`` is ignored with length-only sensing; ``x2_prior`` (the reference
        velocity of the sample) is used only by the first sample.
        """
        if not self.started:
            self.started = True
            # (the "+ 0.0 * other" terms broadcast a batch's estimate to its shape)
            x1 = z1 + 0.0 * x2_prior
            x2 = x2_prior + 0.0 * z1 if self.length_only else z2 + 0.0 * z1
        elif self.length_only:
            innovation = z1 - self._x1
            x1 = self._x1 + self._l1 * innovation
            x2 = self._x2 + self._l2 * innovation
        else:
            i1 = z1 - self._x1
            i2 = z2 - self._x2
            x1 = self._x1 + self._l11 * i1 + self._l12 * i2
            x2 = self._x2 + self._l21 * i1 + self._l22 * i2
        self._x1 = x1
        self._x2 = x2
        return x1, x2

    def predict(self, u: Any) -> None:
        """Advance the estimate one sample period under the held input ``u`` (kPa)."""
        h, half, k, b, ga, gb, gc = self._constants
        self._u = u
        x1, x2 = self._x1, self._x2
        acc = -k * x1 - b * x2 + (ga * x2 + gb * x1 + gc) * u
        self._x1 = x1 + h * x2 + half * acc
        self._x2 = x2 + h * acc

    def coast(self) -> None:
        """Advance one sample that was never measured, under the input held from the last."""
        self.predict(self._u)

    @property
    def estimate(self) -> tuple[Any, Any]:
        """Return x_hat: corrected after :meth:`update`, predicted after :meth:`predict`."""
        return self._x1, self._x2


def make_estimator(settings: ControllerSettings) -> SteadyStateKalman:
    """Build the estimator ``settings.estimator`` names (only ``kalman`` builds one)."""
    if settings.estimator != "kalman":
        raise ScenarioError(f"estimator.kind = {settings.estimator!r} builds no filter")
    return SteadyStateKalman(settings)
