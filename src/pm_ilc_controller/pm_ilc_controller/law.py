"""The robust BLF-ILC law of the paper, as a pure core (no rclpy).

Notation follows the paper; equation numbers are the paper's.

* errors ``e1 = x1 - x1r``, ``e2 = x2 - x2r``;
* stabilizing function ``sigma = x1r' - cos^2(pi e1^2 / (2 kb1^2)) k1 e1``
  (Section II-B; ``x1r' = x2r``) and fictitious error ``gamma2 = x2 - sigma``;
* ``sigma'`` derived here, **not** the paper's (7), which is not the derivative
  of that sigma (docs/paper_decisions.md, decision 1).  With ``phi1 = pi e1^2 / (2 kb1^2)``::

      sigma' = x2r' - k1 e2 [cos^2(phi1) - pi (e1^2 / kb1^2) sin(2 phi1)]

  (``d/dt cos^2(phi1) = -sin(2 phi1) phi1'``, ``phi1' = pi e1 e2 / kb1^2``);
  pinned by a finite-difference test;
* control (4) ``u = u_ilc + u_r`` with the robust part, read as the proof (13)
  uses it (docs/paper_decisions.md, decision 2)::

      u_r = -[ s (alpha |u_ilc| ||e|| + beta ||e|| + |theta_hat^T Delta f|
                  + |x2r' - sigma'| + |e1| cos^2(phi2) / cos^2(phi1))
               + k2 gamma2 cos^2(phi2) ] / g_min

  where ``phi2 = pi gamma2^2 / (2 kb2^2)``, ``Delta f = f - f_r = (e1, e2)``
  and ``s = sgn(gamma2)`` (the paper's exact signum) or, optionally,
  ``sat(gamma2 / delta)`` (a boundary layer, docs/paper_decisions.md, decision 9);
* learning laws (5), (6) with the element-wise projection
  ``proj(v) = clip(v, -v_bar, v_bar)`` (docs/paper_decisions.md, decision 3)::

      u_ilc_i(t)     = proj(u_ilc_{i-1}(t)) - p gamma2 / cos^2(phi2)
      theta_hat_i(t) = proj(theta_hat_{i-1}(t)) + q gamma2 Delta f / cos^2(phi2)

  ``theta = [-K, -B]`` (3), so ``theta_hat = [theta_hat_1, theta_hat_2]``
  estimates ``[-K, -B]``;
* tangent BLF (8) ``V = kb^2/pi tan(pi gamma^2 / (2 kb^2))``: :func:`tangent_blf`.

Sampled at 1 kHz a sample can land on or past a barrier, where ``cos^2`` is 0
and then grows again (docs/paper_decisions.md, decision 8).  Inside the barrier terms the
ratios ``|e1|/kb1`` and ``|gamma2|/kb2`` are clamped to
``barrier_clamp_ratio`` (0.97 by default): every ``1/cos^2`` stays finite and
every term keeps the sign it has inside the barrier.  The sample is reported
(``barrier_reached``, the margins go <= 0) and never yields NaN.  Acting on it
-- a safe pressure, a latched fault -- is the caller's business.

One implementation serves one system on Python floats (a node, the offline
run) and a batch of parameter sets on arrays of shape ``(S,)`` (a sweep): the
formulas are written once against :mod:`pm_description.numerics`.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace
from typing import Any, Sequence

import numpy as np

from pm_description.numerics import ARRAY, SCALAR, Ops
from pm_description.scenario import ControllerSettings, ScenarioError

from .buffers import LearningBuffers
from .estimator import SteadyStateKalman, check_estimator_settings
from .learning_filter import LearningFilter
from .settings_check import check_settings

__all__ = ["BlfIlcLaw", "IterativeLaw", "LawSample", "stabilizing_function",
           "stabilizing_function_derivative", "sigma_terms", "tangent_blf", "barrier_terms",
           "report_barriers", "require_finite", "settings_from_arrays"]

HALF_PI = 0.5 * math.pi
PI = math.pi


def tangent_blf(gamma: Any, kb: Any) -> Any:
    """Tangent barrier Lyapunov function (8): ``kb^2/pi tan(pi gamma^2 / (2 kb^2))``.

    Finite only for ``|gamma| < kb``; returns ``inf`` at or beyond the barrier.
    """
    gamma = np.asarray(gamma, dtype=float)
    kb = np.asarray(kb, dtype=float)
    ratio_sq = (gamma / kb) ** 2
    with np.errstate(invalid="ignore", over="ignore"):
        value = kb * kb / math.pi * np.tan(HALF_PI * ratio_sq)
    return np.where(ratio_sq < 1.0, value, np.inf)


def sigma_terms(ops: Ops, e1: Any, e2: Any, x2r: Any, x2r_dot: Any, k1: Any, r1_sq: Any,
                inside1: Any) -> tuple[Any, Any, Any]:
    """Return sigma, sigma' and ``cos^2(phi1)`` at the squared ratio ``r1_sq = (e1/kb1)^2``.

    The stabilizing function (Section II-B) ``sigma = x2r - cos^2(phi1) k1 e1``
    with ``phi1 = pi r1_sq / 2``, and its time derivative, derived (not the
    paper's (7); module docstring)::

        sigma' = x2r' - k1 e2 [cos^2(phi1) - pi r1_sq sin(2 phi1)]

    Where ``inside1`` is False the ratio was clamped (``r1_sq`` is the clamp):
    ``cos^2(phi1)`` is held constant there, so its derivative term is 0.
    The one place these formulas are written; :func:`barrier_terms` (the law)
    and :func:`stabilizing_function` (checks and tests) both use it.
    """
    phi1 = HALF_PI * r1_sq
    c1 = ops.cos(phi1)
    c1 = c1 * c1
    sigma = x2r - c1 * k1 * e1
    sigma_dot = x2r_dot - k1 * e2 * (
        c1 - ops.where(inside1, PI * r1_sq * ops.sin(2.0 * phi1), 0.0))
    return sigma, sigma_dot, c1


def stabilizing_function(e1: Any, x2r: Any, k1: Any, kb1: Any) -> Any:
    """Return sigma = x1r' - cos^2(pi e1^2 / (2 kb1^2)) k1 e1 (Section II-B), inside the barrier."""
    e1 = np.asarray(e1, dtype=float)
    return sigma_terms(ARRAY, e1, 0.0, x2r, 0.0, k1, (e1 / kb1) ** 2, True)[0]


def stabilizing_function_derivative(e1: Any, e2: Any, x2r_dot: Any, k1: Any, kb1: Any) -> Any:
    """Return d sigma / dt, derived (replaces the paper's (7), see the module docstring)."""
    e1 = np.asarray(e1, dtype=float)
    return sigma_terms(ARRAY, e1, e2, 0.0, x2r_dot, k1, (e1 / kb1) ** 2, True)[1]


class LawSample:
    """What the law computed for one sample (one object, updated in place).

    Every attribute is a float for one system, or an array of shape ``(S,)``
    for a batch.  The same object is returned by every :meth:`BlfIlcLaw.step`
    call: copy values out before the next call if they must be kept.
    """

    __slots__ = ("u", "u_ilc", "u_r", "e1", "e2", "sigma", "sigma_dot", "gamma2",
                 "theta_hat_1", "theta_hat_2", "margin_e1", "margin_gamma2",
                 "barrier_reached", "barrier_clamped")

    def __init__(self) -> None:
        self.u: Any = 0.0
        self.u_ilc: Any = 0.0
        self.u_r: Any = 0.0
        self.e1: Any = 0.0
        self.e2: Any = 0.0
        self.sigma: Any = 0.0
        self.sigma_dot: Any = 0.0
        self.gamma2: Any = 0.0
        self.theta_hat_1: Any = 0.0
        self.theta_hat_2: Any = 0.0
        #: ``1 - |e1|/kb1`` and ``1 - |gamma2|/kb2``: > 0 inside the barriers.
        self.margin_e1: Any = 1.0
        self.margin_gamma2: Any = 1.0
        #: True where the sample is at or past a barrier (a margin <= 0).
        self.barrier_reached: Any = False
        #: True where a ratio reached ``barrier_clamp_ratio``: the barrier terms
        #: were evaluated at the clamp, not at the sample's own value.
        self.barrier_clamped: Any = False

    def as_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.__slots__}


def require_finite(ops: Ops, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> None:
    """Refuse a non-finite state or reference sample: it never enters a law or its buffers."""
    if not ops.all_finite(x1, x2, x1r, x2r, x2r_dot):
        raise ValueError(f"non-finite input to the law: x1 = {x1!r}, x2 = {x2!r}, "
                         f"x1r = {x1r!r}, x2r = {x2r!r}, x2r_dot = {x2r_dot!r}")


def barrier_terms(ops: Ops, e1: Any, e2: Any, x2: Any, x2r: Any, x2r_dot: Any, k1: Any,
                  kb1: Any, kb2: Any, clamp_sq: Any) -> tuple[Any, Any, Any, Any, Any, Any, Any]:
    """sigma, sigma', gamma2 and the clamped barrier factors of one sample.

    Returns ``(sigma, sigma_dot, gamma2, cos^2(phi1), cos^2(phi2), inside1, inside2)``
    with ``phi1 = pi e1^2 / (2 kb1^2)`` and ``phi2 = pi gamma2^2 / (2 kb2^2)``,
    the ratios ``|e1|/kb1``, ``|gamma2|/kb2`` clamped to ``sqrt(clamp_sq)``
    (module docstring), and ``inside*`` False where a ratio was clamped.  The
    BLF law uses all of it; the baselines use it to *report* sigma and gamma2
    exactly as the BLF law computes them.
    """
    cos, where = ops.cos, ops.where
    # Barrier on e1: phi1 = pi e1^2 / (2 kb1^2), clamped (module docstring).
    ratio1 = e1 / kb1
    r1_sq = ratio1 * ratio1
    inside1 = r1_sq < clamp_sq
    r1c_sq = where(inside1, r1_sq, clamp_sq)
    sigma, sigma_dot, c1 = sigma_terms(ops, e1, e2, x2r, x2r_dot, k1, r1c_sq, inside1)
    gamma2 = x2 - sigma
    ratio2 = gamma2 / kb2
    r2_sq = ratio2 * ratio2
    inside2 = r2_sq < clamp_sq
    r2c_sq = where(inside2, r2_sq, clamp_sq)
    c2 = cos(HALF_PI * r2c_sq)
    c2 = c2 * c2
    return sigma, sigma_dot, gamma2, c1, c2, inside1, inside2


def report_barriers(out: LawSample, ops: Ops, e1: Any, gamma2: Any, kb1: Any, kb2: Any,
                    inside1: Any, inside2: Any) -> None:
    """Set the margins ``1 - |e1|/kb1``, ``1 - |gamma2|/kb2`` and the barrier flags of ``out``."""
    absolute = ops.abs
    margin1 = 1.0 - absolute(e1) / kb1
    margin2 = 1.0 - absolute(gamma2) / kb2
    out.margin_e1 = margin1
    out.margin_gamma2 = margin2
    out.barrier_reached = (margin1 <= 0.0) | (margin2 <= 0.0)
    out.barrier_clamped = ~(inside1 & inside2) if ops is ARRAY else not (inside1 and inside2)


class IterativeLaw:
    """Iteration and learning-buffer bookkeeping shared by every control law.

    A law runs over iterations of N samples under the alignment condition (no
    reset between iterations)::

        law.start_iteration()
        for k in range(N):
            out = law.step(k, x1, x2, x1r[k], x2r[k], x2r_dot[k])
            ...apply out.u...
        buffers = law.finish_iteration()   # the learning buffers, saved if wanted

    The learning buffers (:class:`LearningBuffers`: ``u_ilc[k]``,
    ``theta_hat[k]``) of the last *finished* iteration are what the next one
    learns from.  An iteration that is started but not finished is discarded:
    the next :meth:`start_iteration` learns again from the last finished one.
    Samples that were never measured are filled by :meth:`hold_until`.

    ``settings`` fields may be floats, or arrays of shape ``batch_shape`` for a
    sweep over parameter sets; then the states and references passed to
    :meth:`step` broadcast against ``batch_shape``.

    A law subclass supplies ``_check`` (refuse settings), ``_load_settings``,
    ``_step`` (compute sample k and write the current buffers),
    ``_hold`` (fill the buffers for an unmeasured sample) and
    :meth:`alignment_step`; optionally ``_begin``/``_complete`` (run at the
    start and the end of an iteration).  The bookkeeping -- order of samples,
    iteration count, buffer layout for one system or a batch -- lives here only.

    The state estimator (``estimator.kind``, :mod:`.estimator`) lives here too:
    with ``kalman``, :meth:`step` and :meth:`alignment_step` take the *measured*
    sample, hand the law the filter's estimate and feed the filter the input the
    law computed; held samples advance it under the held input.  A law writes
    ``_step`` and ``alignment_step`` in terms of the state it is given; the
    ``alignment_step`` a subclass defines is run behind the estimator
    (:meth:`__init_subclass__`).  With ``none`` the samples pass through untouched.

    With ``learning.q_filter_cutoff_hz`` or ``learning.forgetting`` set, the
    finished ``u_ilc`` is filtered at the iteration boundary before the next
    iteration learns from it (:class:`LearningFilter`; it needs
    ``sample_period``, the law's dt in s); off, the buffers are the law's own,
    bit for bit.
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Put the estimator in front of a subclass's own ``alignment_step``."""
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("alignment_step")
        if own is not None:
            cls._alignment_step = own  # type: ignore[method-assign]
            cls.alignment_step = IterativeLaw.alignment_step  # type: ignore[method-assign]

    def __init__(self, settings: ControllerSettings, samples_per_iteration: int,
                 batch_shape: tuple[int, ...] = (),
                 initial_buffers: LearningBuffers | None = None,
                 sample_period: float | None = None) -> None:
        if int(samples_per_iteration) != samples_per_iteration or samples_per_iteration < 2:
            raise ValueError(f"samples_per_iteration = {samples_per_iteration!r} must be a "
                             "whole number >= 2")
        if len(batch_shape) > 1:
            raise ValueError(f"batch_shape = {batch_shape} must be () or (S,)")
        self._check(settings)
        self.sample_period = sample_period
        self._estimator = self._make_estimator(settings, None)
        self._given_estimate: tuple[Any, Any] | None = None
        self._check_sample_period(settings)
        self.settings = settings
        self.samples = int(samples_per_iteration)
        self.batch_shape = tuple(batch_shape)
        self._ops: Ops = SCALAR if self.batch_shape == () else ARRAY
        self._learning_filter = LearningFilter(settings, self.samples, sample_period,
                                               self.batch_shape)
        self._load_settings(settings)
        if initial_buffers is None:
            initial_buffers = LearningBuffers.zeros(self.samples, self.batch_shape)
        self._set_finished(initial_buffers)
        self._current_u: Any = None
        self._current_th1: Any = None
        self._current_th2: Any = None
        self._visited = 0
        self.sample = LawSample()
        self.in_iteration = False

    # -- hooks of a law -----------------------------------------------------
    @staticmethod
    def _check(settings: ControllerSettings) -> None:
        raise NotImplementedError

    def _load_settings(self, s: ControllerSettings) -> None:
        raise NotImplementedError

    def _step(self, k: int, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        raise NotImplementedError

    def _hold(self, j: int) -> None:
        raise NotImplementedError

    def _begin(self) -> None:
        """Do a subclass's part of :meth:`start_iteration`.

        Called once the current buffers are zeroed.
        """

    def _complete(self) -> None:
        """Do a subclass's part of :meth:`finish_iteration`.

        Called before the current buffers are packed.
        """

    def _alignment_step(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        raise NotImplementedError

    # -- the state the law is given ---------------------------------------
    @staticmethod
    def _make_estimator(settings: ControllerSettings,
                        running: SteadyStateKalman | None) -> SteadyStateKalman | None:
        """Return the filter ``settings`` ask for, carrying on ``running``'s estimate."""
        problems = check_estimator_settings(settings)
        if problems:
            raise ScenarioError("estimator settings refused: " + "; ".join(problems))
        if settings.estimator != "kalman":
            return None
        estimator = SteadyStateKalman(settings)
        if running is not None:
            estimator.carry_on(running)
        return estimator

    def _check_sample_period(self, settings: ControllerSettings) -> None:
        """Refuse two sample periods: the law's (the Q-filter's) and the estimator's model step.

        ``sample_period`` (given to the law) and ``settings.sample_period`` (filled from
        the scenario's ``sample_rate``) come from two places; with the estimator on, both
        are used and must be the same period.
        """
        dt = self.sample_period
        if settings.estimator != "kalman" or dt is None:
            return
        if not math.isclose(float(dt), float(settings.sample_period), rel_tol=1e-9):
            raise ScenarioError(
                f"the law runs at sample_period = {float(dt)!r} s but the estimator's model "
                f"steps settings.sample_period = {float(settings.sample_period)!r} s: both must "
                "be the scenario's 1 / sample_rate")

    @property
    def estimator(self) -> SteadyStateKalman | None:
        """The state estimator in front of the law (None: the samples as measured)."""
        return self._estimator

    @property
    def given_estimate(self) -> tuple[Any, Any] | None:
        """Return the ``(x1_hat, x2_hat)`` the law was given at its last (alignment) step.

        The filter's corrected estimate of that sample, the state (4)-(6) ran on (the
        filter's own :attr:`~.estimator.SteadyStateKalman.estimate` is by then its
        prediction for the next sample).  None without an estimator (the law is given
        the samples as measured) or before the first step.  The tuple the filter
        returned, kept as it is: reading it allocates nothing.
        """
        return self._given_estimate

    def _estimate(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> tuple[Any, Any]:
        estimator = self._estimator
        assert estimator is not None
        if not self._ops.all_finite(x1, x2, x1r, x2r, x2r_dot):
            require_finite(self._ops, x1, x2, x1r, x2r, x2r_dot)  # never into the filter
        given = self._given_estimate = estimator.update(x1, x2, x2r)
        return given

    def alignment_step(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        """Run the law's lead-in step (its ``alignment_step``) on the state it is given."""
        estimator = self._estimator
        if estimator is None:
            return self._alignment_step(x1, x2, x1r, x2r, x2r_dot)
        x1, x2 = self._estimate(x1, x2, x1r, x2r, x2r_dot)
        out = self._alignment_step(x1, x2, x1r, x2r, x2r_dot)
        estimator.predict(out.u)
        return out

    # -- settings ---------------------------------------------------------
    def _conv(self, value: Any) -> Any:
        """Return a setting as a float (one system) or an array of ``batch_shape`` (a batch)."""
        if self.batch_shape == ():
            return float(value)
        return np.broadcast_to(np.asarray(value, dtype=float), self.batch_shape).copy()

    def update_settings(self, settings: ControllerSettings) -> None:
        """Take new gains or bounds; allowed only between iterations (never mid-period)."""
        if self.in_iteration:
            raise RuntimeError("settings can change only between iterations "
                               "(call finish_iteration() first)")
        self._check(settings)
        learning_filter = LearningFilter(settings, self.samples, self.sample_period,
                                         self.batch_shape)
        estimator = self._make_estimator(settings, self._estimator)
        self._check_sample_period(settings)
        self._estimator = estimator
        self.settings = settings
        self._learning_filter = learning_filter
        self._load_settings(settings)

    # -- learning buffers -------------------------------------------------
    def _set_finished(self, buffers: LearningBuffers) -> None:
        if buffers.samples != self.samples or buffers.batch_shape != self.batch_shape:
            raise ValueError(
                f"learning buffers hold batch {buffers.batch_shape} x {buffers.samples} "
                f"samples; this law runs batch {self.batch_shape} x {self.samples}")
        self.finished = buffers
        if self.batch_shape == ():
            self._prev_u: Any = buffers.u_ilc.tolist()
            self._prev_th1: Any = buffers.theta_hat[:, 0].tolist()
            self._prev_th2: Any = buffers.theta_hat[:, 1].tolist()
        else:  # time-major so that [k] selects one sample of every set
            self._prev_u = np.ascontiguousarray(buffers.u_ilc.T)
            self._prev_th1 = np.ascontiguousarray(buffers.theta_hat[..., 0].T)
            self._prev_th2 = np.ascontiguousarray(buffers.theta_hat[..., 1].T)

    @property
    def completed_iterations(self) -> int:
        return self.finished.iteration

    def start_iteration(self) -> None:
        """Begin iteration ``completed_iterations + 1`` from the last finished buffers."""
        if self.batch_shape == ():
            self._current_u = [0.0] * self.samples
            self._current_th1 = [0.0] * self.samples
            self._current_th2 = [0.0] * self.samples
        else:
            shape = (self.samples,) + self.batch_shape
            self._current_u = np.zeros(shape)
            self._current_th1 = np.zeros(shape)
            self._current_th2 = np.zeros(shape)
        self.in_iteration = True
        self._visited = 0
        self._begin()

    def finish_iteration(self) -> LearningBuffers:
        """Close the iteration: its buffers become the ones the next iteration learns from.

        With a Q-filter (or forgetting) set they are the filtered ones, and so is what is
        returned and saved: a trial resumed from them continues exactly.
        """
        if not self.in_iteration:
            raise RuntimeError("finish_iteration() without start_iteration()")
        if self._visited != self.samples:
            raise RuntimeError(f"iteration has {self._visited} of {self.samples} samples; "
                               "every sample k = 0..N-1 must be stepped exactly once, in order")
        self._complete()
        u = np.asarray(self._current_u, dtype=float)
        th = np.stack([np.asarray(self._current_th1, dtype=float),
                       np.asarray(self._current_th2, dtype=float)], axis=-1)
        if self.batch_shape != ():
            u = np.moveaxis(u, 0, -1)
            th = np.moveaxis(th, 0, -2)
        buffers = LearningBuffers(u_ilc=u, theta_hat=th,
                                  iteration=self.finished.iteration + 1,
                                  scenario_yaml=self.finished.scenario_yaml)
        buffers = self._learning_filter.apply(buffers)  # the Q-filter, when one is set
        self.in_iteration = False
        self._set_finished(buffers)
        return buffers

    # -- samples ------------------------------------------------------------
    def step(self, k: int, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        """Run the law for sample ``k`` of the current iteration (see the law's class)."""
        if not self.in_iteration:
            raise RuntimeError("step() outside an iteration: call start_iteration() first")
        if k != self._visited:
            raise IndexError(f"sample k = {k} stepped out of order: expected k = {self._visited} "
                             f"of {self.samples}")
        estimator = self._estimator
        if estimator is None:
            out = self._step(k, x1, x2, x1r, x2r, x2r_dot)
        else:
            x1, x2 = self._estimate(x1, x2, x1r, x2r, x2r_dot)
            out = self._step(k, x1, x2, x1r, x2r, x2r_dot)
            estimator.predict(out.u)
        self._visited = k + 1
        return out

    def hold_until(self, k: int) -> int:
        """Hold samples ``visited .. k-1`` of this iteration, which were never measured.

        Nothing is learned there (the law's ``_hold`` keeps the previous iteration's
        values).  Returns how many samples were held.
        """
        if not self.in_iteration:
            raise RuntimeError("hold_until() outside an iteration")
        if not self._visited <= k <= self.samples:
            raise IndexError(f"hold_until({k}) with {self._visited} samples visited of "
                             f"{self.samples}")
        held = k - self._visited
        for j in range(self._visited, k):
            self._hold(j)
            if self._estimator is not None:
                self._estimator.coast()  # the plant held the last command
        self._visited = k
        return held

    @property
    def visited(self) -> int:
        """Samples of the current iteration stepped or held so far."""
        return self._visited


class BlfIlcLaw(IterativeLaw):
    """Control law (4) with learning laws (5)-(6) over iterations of N samples.

    Usage, per iteration (alignment condition: no reset between iterations)::

        law.start_iteration()
        for k in range(N):
            out = law.step(k, x1, x2, x1r[k], x2r[k], x2r_dot[k])
            ...apply out.u...
        buffers = law.finish_iteration()   # u_ilc_i[k], theta_hat_i[k], saved if wanted

    An iteration that is started but not finished is discarded: the next
    :meth:`start_iteration` learns again from the last *finished* iteration.

    ``settings`` fields may be floats, or arrays of shape ``batch_shape`` for a
    sweep over parameter sets; then the states and references passed to
    :meth:`step` broadcast against ``batch_shape``.

    :meth:`step` computes control (4) and learning (5)-(6) for sample ``k`` of
    the current iteration; the bookkeeping is :class:`IterativeLaw`'s.
    """

    name = "blf_ilc"

    @staticmethod
    def _check(settings: ControllerSettings) -> None:
        check_settings(settings)

    # -- settings ---------------------------------------------------------
    def _load_settings(self, s: ControllerSettings) -> None:
        conv = self._conv
        self._p = conv(s.p)
        self._q = conv(s.q)
        self._k1 = conv(s.k1)
        self._k2 = conv(s.k2)
        self._kb1 = conv(s.kb1)
        self._kb2 = conv(s.kb2)
        self._g_min = conv(s.g_min)
        self._alpha = conv(s.alpha)
        self._beta = conv(s.beta)
        self._u_bar = conv(s.u_ilc_bound)
        self._th_bar_1 = conv(s.theta_bound[0])
        self._th_bar_2 = conv(s.theta_bound[1])
        self._clamp = conv(s.barrier_clamp_ratio)
        self._clamp_sq = self._clamp * self._clamp
        self._layer = s.switching == "boundary_layer"
        self._delta = conv(s.boundary_layer_width)
        # Everything _evaluate reads, in one tuple (unpacked once per sample).
        self._constants = (self._k1, self._kb1, self._kb2, self._clamp_sq, self._u_bar,
                           self._th_bar_1, self._th_bar_2, self._alpha, self._beta, self._k2,
                           self._g_min, self._layer, self._delta)

    # -- the law ----------------------------------------------------------
    def _step(self, k: int, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        out = self._evaluate(x1, x2, x1r, x2r, x2r_dot,
                             self._prev_u[k], self._prev_th1[k], self._prev_th2[k],
                             self._p, self._q)
        self._current_u[k] = out.u_ilc
        self._current_th1[k] = out.theta_hat_1
        self._current_th2[k] = out.theta_hat_2
        return out

    def hold_until(self, k: int) -> int:
        """Hold samples ``visited .. k-1`` of this iteration, which were never measured.

        Keep ``proj(u_ilc_{i-1})`` and ``proj(theta_hat_{i-1})`` for them (nothing is
        learned there).  Returns how many samples were held.
        """
        return super().hold_until(k)

    def _hold(self, j: int) -> None:
        clip = self._ops.clip
        self._current_u[j] = clip(self._prev_u[j], -self._u_bar, self._u_bar)
        self._current_th1[j] = clip(self._prev_th1[j], -self._th_bar_1, self._th_bar_1)
        self._current_th2[j] = clip(self._prev_th2[j], -self._th_bar_2, self._th_bar_2)

    def alignment_step(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        """Law (4)-(6) from zero learned terms, storing nothing.

        ``u_ilc_{i-1} = 0`` and ``theta_hat_{i-1} = 0``, exactly as iteration 1
        starts, so ``u = -p gamma2 / cos^2(phi2) + u_r``; the learning buffers
        are untouched.  Used to track the lead-in onto the orbit before
        learning starts (docs/paper_decisions.md, decision 7).  The robust part (4) alone is
        not enough: at the barrier its kappa_2 term is only
        ``k2 kb2 / g_min`` (about 6 kPa in the paper's case 1), while the
        current-iteration term of (5) grows without bound there.
        """
        return self._evaluate(x1, x2, x1r, x2r, x2r_dot, 0.0, 0.0, 0.0, self._p, self._q)

    def _evaluate(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any,
                  u_prev: Any, th1_prev: Any, th2_prev: Any, p: Any, q: Any) -> LawSample:
        ops = self._ops
        if not ops.all_finite(x1, x2, x1r, x2r, x2r_dot):
            require_finite(ops, x1, x2, x1r, x2r, x2r_dot)  # raises, naming the values
        (k1, kb1, kb2, clamp_sq, u_bar, th_bar_1, th_bar_2, alpha, beta, k2, g_min, layer,
         delta) = self._constants
        absolute = ops.abs
        clip = ops.clip
        e1 = x1 - x1r
        e2 = x2 - x2r
        sigma, sigma_dot, gamma2, c1, c2, inside1, inside2 = barrier_terms(
            ops, e1, e2, x2, x2r, x2r_dot, k1, kb1, kb2, clamp_sq)
        gain = gamma2 / c2  # gamma2 / cos^2(phi2), the learning direction of (5)-(6)

        # Learning laws (5) and (6), with projection.
        u_ilc = clip(u_prev, -u_bar, u_bar) - p * gain
        th1 = clip(th1_prev, -th_bar_1, th_bar_1) + q * gain * e1
        th2 = clip(th2_prev, -th_bar_2, th_bar_2) + q * gain * e2

        # Robust part (4).
        if layer:
            s = clip(gamma2 / delta, -1.0, 1.0)
        else:
            s = ops.sign(gamma2)
        norm_e = ops.sqrt(e1 * e1 + e2 * e2)
        magnitude = ((alpha * absolute(u_ilc) + beta) * norm_e
                     + absolute(th1 * e1 + th2 * e2)
                     + absolute(x2r_dot - sigma_dot)
                     + absolute(e1) * c2 / c1)
        u_r = -(s * magnitude + k2 * gamma2 * c2) / g_min

        out = self.sample
        out.u = u_ilc + u_r
        out.u_ilc = u_ilc
        out.u_r = u_r
        out.e1 = e1
        out.e2 = e2
        out.sigma = sigma
        out.sigma_dot = sigma_dot
        out.gamma2 = gamma2
        out.theta_hat_1 = th1
        out.theta_hat_2 = th2
        report_barriers(out, ops, e1, gamma2, kb1, kb2, inside1, inside2)
        return out


def settings_from_arrays(base: ControllerSettings, **arrays: Sequence[float]) -> ControllerSettings:
    """Return ``base`` with some numeric fields replaced by arrays, for a sweep."""
    names = {f.name for f in fields(ControllerSettings)}
    for key in arrays:
        if key not in names:
            raise ValueError(f"unknown controller setting {key!r}; settings are {sorted(names)}")
    return replace(base, **{k: np.asarray(v, dtype=float) for k, v in arrays.items()})
