"""Baseline controllers to compare the BLF-ILC law against, and the law factory.

Three classic controllers on the same plant, the same topics and the same
interface as :class:`pm_ilc_controller.law.BlfIlcLaw` (both are
:class:`~pm_ilc_controller.law.IterativeLaw`, so iteration and buffer
bookkeeping are shared, and both are written once against
:mod:`pm_description.numerics`, so they also run a batch of parameter sets).
The scenario parameter ``controller.law`` chooses (:func:`make_law`):
``blf_ilc`` (the paper's law, the default), ``p_ilc``, ``pd`` or ``pd_ilc``.

Errors as everywhere in the stack: ``e1 = x1 - x1r``, ``e2 = x2 - x2r``; ``u``
in kPa (``u = P - P0``).

**Reported, not enforced.**  The baselines fill every :class:`LawSample`
field: ``sigma``, ``sigma'`` and ``gamma2 = x2 - sigma`` are computed exactly
as the BLF law computes them (:func:`pm_ilc_controller.law.barrier_terms`,
with the scenario's ``k1``, ``kb1``, ``kb2`` and clamp ratio), and so are the
margins ``1 - |e1|/kb1``, ``1 - |gamma2|/kb2`` and ``barrier_reached``, so that
``max |gamma2|/kb2`` and barrier counts compare across controllers.  Neither
baseline uses them: nothing keeps a baseline inside the barriers or the
constraints.  ``theta_hat`` is 0.

P-type ILC (``p_ilc``)
======================

Arimoto's learning control (S. Arimoto, S. Kawamura, F. Miyazaki, "Bettering
operation of robots by learning", J. Robotic Systems 1(2), 1984 -- the paper's
ref. [20]; P-type on a pneumatic muscle: the paper's ref. [22]), pure
feed-forward, with the velocity as the learned output: u to x2 has relative
degree one, so the error is taken one sample ahead::

    u_i(k) = proj(u_{i-1}(k)) - L e2_{i-1}(k+1),      k = 0 .. N-1,   u_0 = 0

(``-`` because ``e2 = x2 - x2r``: too fast a muscle lowers the pressure), with
the projection ``proj`` of decision 3 (element-wise clip to ``+-u_bar``,
``projection.u_ilc_bound``) applied to the stored value when it is read.
There is no feedback within an iteration: ``u = u_ilc``, ``u_r = 0``.  Under
the alignment condition sample ``N`` of iteration ``i-1`` *is* sample 0 of
iteration ``i``, so ``e2_{i-1}(N)`` is the first error measured in iteration
``i`` -- before ``u_i(N-1)`` is applied, so the law stays causal.

*Buffers.*  The law computes ``u_{i+1}(k-1)`` as soon as ``e2_i(k)`` is
measured and stores it in the learning buffers (``theta_hat`` stays 0): the
buffers after iteration ``i`` hold the input iteration ``i+1`` applies, except
that its last sample ``N-1`` still lacks the term ``-L e2_i(N)``, which is
added when sample 0 of iteration ``i+1`` is measured.  A resumed trial
therefore continues exactly.  A sample never measured (:meth:`hold_until`)
keeps ``proj(u_i)`` for the sample before it: nothing is learned from an error
nobody saw.

*The gain.*  The classic condition for the lifted, relative-degree-one map
from u to x2 is ``|1 - L g dt| < 1``, i.e. ``0 < L < 2/(g dt)`` (40 000 kPa s/m
at 1 kHz, ``g ~ c = 0.05 m/(s^2 kPa)``).  It guarantees convergence under an
identical initial condition (a reset every iteration); under the alignment
condition it is necessary but far from sufficient (``L = 1/(c dt)``, which
meets it with ``1 - L g dt ~ 0``, overflows the plant within four
iterations).  Without a reset the loop is a repetitive controller,
``u(n) = u(n - N) - L e2(n - N + 1)``, which converges if
``|1 - L G(jw)| < 1`` at every frequency (small gain), where, near the orbit
with K and B frozen, ``G(s) = g s / (s^2 + B s + K)`` takes the input error
``du = u - u_d`` to e2 (the one-sample lead and the zero-order hold together
advance its phase by ``w dt / 2``, 0.18 degrees at the fundamental, which only
helps).  With ``D = K - w^2 + j B w``, ``Re G = g B w^2 / |D|^2`` and
``|G|^2 = g^2 w^2 / |D|^2``, so the factor by which one iteration multiplies
the component of ``du`` at ``w`` is::

    rho(w)^2 = |1 - L G(jw)|^2 = 1 - (g^2 w^2 / |D|^2) L (2 B / g - L)

It is below 1 at every ``w > 0``, for every frozen (K, B, g), iff
``0 < L < 2 B / g`` (:func:`p_ilc_gain_limit`: ``2 B_min / g_sup =
2 x 0.621 / 0.0501 = 24.8`` kPa s/m on the benchmark); above it every
frequency grows, fastest near the resonance.  The fastest convergence is at
``L = B / g``, where ``rho(w) = |K - w^2| / |D|``.  The shipped
``L = 14 kPa s/m`` is ``B / c`` for B = 0.7 1/s, the middle of Fig. 2's
damping.  The rate is set by the plant, not the tuning: the velocity lags
the input by nearly 90 degrees above the muscle's resonance
(``sqrt(K) ~ 2.2 rad/s``; the reference runs at 6.3 rad/s), so even the best
L removes only ``1 - rho`` of the fundamental per iteration,
``rho(2 pi) = 0.989 .. 0.994`` over Fig. 2's K and B at L = 14 (about 15 %
in 20 iterations; higher harmonics are slower still, and a constant input
offset, ``w = 0``, is not seen by the velocity error at all).  Besides,
iteration 1 runs open loop (``u_1 = 0``) from the paper's initial state: the
muscle swings at its natural frequency (about 3 s per cycle, so the RMS error
beats over about three iterations) and that part, not periodic, decays only
with the plant's own damping, ``exp(-B t / 2)``.  The precondition check
refuses ``L >= 2 B_min / g_sup`` when the plant is known.

PD feedback (``pd``)
====================

A fixed-gain feedback, no learning (``u_ilc = 0``; the learning buffers are
carried over unchanged)::

    u = u_r = -(kp e1 + kd e2)

Near the orbit the tracking error obeys
``e1'' + (B + g kd) e1' + (K + g kp) e1 = -g u_d`` (frozen K, B, g).  The
shipped gains follow a stated rule, the usual one for a digital loop: a double
closed-loop pole at ``-wc`` with the bandwidth a twentieth of the sample rate,
``wc = 2 pi fs / 20 = 314 rad/s`` (the zero-order hold costs ``wc dt / 2``,
9 degrees), i.e. ``s^2 + 2 wc s + wc^2``:
``kp = (wc^2 - K) / c = (98696 - 4.6) / 0.05 ~ 1.97e6 kPa/m`` and
``kd = (2 wc - B) / c = (628.3 - 0.7) / 0.05 ~ 1.26e4 kPa s/m``.  The
periodic error it leaves is ``E1 = -X1r D(jw) / (K + g kp - w^2 + j (B + g kd) w)``
at each harmonic: ``|e1| ~ 0.015 x 35 / 98700 = 5.3 um`` at the fundamental
(3.8 um RMS), the same in every iteration.  Any positive gains are stable for the
frozen continuous-time model; sampled at 1 kHz, ``wc = 1000 rad/s`` already
crosses the barrier.  (Until issue 12 the gains gave the BLF law's own linear
poles, -10 and -50: 0.9 mm, a comparison that flattered the BLF law.)

PD plus P-type learning (``pd_ilc``)
====================================

The same PD within the iteration, and a P-type update of a feed-forward that
takes over a share ``gamma`` (``pd_ilc.gain``) of the feedback effort, one
sample ahead and with the P-type law's buffers and projection::

    u = u_ilc + u_fb,   u_fb = -(kp e1 + kd e2),
    u_ilc_i(k) = proj(u_ilc_{i-1}(k)) + gamma u_fb_{i-1}(k+1)

With the loop's complementary sensitivity ``T(s) = g (kp + kd s) / (s^2 + (B +
g kd) s + K + g kp)``, the input error at ``w`` is multiplied per iteration by
``|1 - gamma T(jw)|``: about ``|1 - gamma|`` up to ``wc`` (``T ~ 1``), so
``0 < gamma < 2`` converges there and ``gamma = 1`` would move the whole
feedback into ``u_ilc`` in one iteration; the shipped 0.5 halves the error per
iteration.  Above ``wc``, ``T -> 0`` and learning stops (``|1 - gamma T| -> 1``)
rather than diverging.  Iteration 1 is the PD's, not open loop.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pm_description.scenario import LAWS, ControllerSettings, ScenarioError

from .buffers import LearningBuffers
from .law import BlfIlcLaw, IterativeLaw, LawSample, barrier_terms, report_barriers, require_finite
from .settings_check import pd_ilc_settings_problems, pd_settings_problems, refuse, \
    p_ilc_settings_problems

__all__ = ["PTypeIlcLaw", "PdFeedbackLaw", "PdIlcLaw", "LAW_CLASSES", "make_law", "describe_law",
           "unknown_law"]


class _BaselineLaw(IterativeLaw):
    """What both baselines share: reporting sigma, gamma2 and the margins as the BLF law."""

    def _load_report_settings(self, s: ControllerSettings) -> None:
        conv = self._conv
        self._k1 = conv(s.k1)
        self._kb1 = conv(s.kb1)
        self._kb2 = conv(s.kb2)
        clamp = conv(s.barrier_clamp_ratio)
        self._clamp_sq = clamp * clamp
        self._zero: Any = 0.0 if self.batch_shape == () else np.zeros(self.batch_shape)

    def _report(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        """Fill errors, sigma, gamma2, margins and ``theta_hat = 0``; the caller sets u."""
        ops = self._ops
        require_finite(ops, x1, x2, x1r, x2r, x2r_dot)
        e1 = x1 - x1r
        e2 = x2 - x2r
        sigma, sigma_dot, gamma2, _c1, _c2, inside1, inside2 = barrier_terms(
            ops, e1, e2, x2, x2r, x2r_dot, self._k1, self._kb1, self._kb2, self._clamp_sq)
        out = self.sample
        out.e1 = e1
        out.e2 = e2
        out.sigma = sigma
        out.sigma_dot = sigma_dot
        out.gamma2 = gamma2
        out.theta_hat_1 = self._zero
        out.theta_hat_2 = self._zero
        report_barriers(out, ops, e1, gamma2, self._kb1, self._kb2, inside1, inside2)
        return out


class PTypeIlcLaw(_BaselineLaw):
    """P-type (Arimoto) ILC ``u_i(k) = proj(u_{i-1}(k)) - L e2_{i-1}(k+1)``, no feedback.

    See the module docstring for the form, the buffers (after iteration i they
    hold the input of iteration i+1) and the choice of ``L`` (``p_ilc.gain``).
    Same interface as :class:`BlfIlcLaw`.
    """

    name = "p_ilc"

    @staticmethod
    def _check(settings: ControllerSettings) -> None:
        refuse(p_ilc_settings_problems(settings))

    def _load_settings(self, s: ControllerSettings) -> None:
        self._load_report_settings(s)
        self._gain = self._conv(s.p_ilc_gain)
        self._u_bar = self._conv(s.u_ilc_bound)
        self._tail: Any = self._zero

    def _begin(self) -> None:
        # -L e2_{i-1}(N), the last sample's term, known once sample 0 is measured.
        self._tail = self._zero

    def _step(self, k: int, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        out = self._report(x1, x2, x1r, x2r, x2r_dot)
        learned = -self._gain * out.e2  # -L e2_i(k): the lead error of sample k-1
        if k == 0:
            if self.finished.iteration > 0:
                self._tail = learned  # e2_i(0) = e2_{i-1}(N) under alignment
        else:
            # u_{i+1}(k-1) = proj(u_i(k-1)) - L e2_i(k); u_i(k-1) = prev[k-1] as k-1 < N-1
            self._current_u[k - 1] = self._ops.clip(self._prev_u[k - 1], -self._u_bar,
                                                    self._u_bar) + learned
        u_ilc = self._prev_u[k] if k < self.samples - 1 else self._prev_u[k] + self._tail
        out.u_ilc = u_ilc
        out.u_r = self._zero
        out.u = u_ilc
        return out

    def _hold(self, j: int) -> None:
        # Sample j unmeasured: the sample before it keeps proj(u_i) (nothing learned); an
        # unmeasured sample 0 leaves the last sample's term at 0.
        if j > 0:
            self._current_u[j - 1] = self._ops.clip(self._prev_u[j - 1], -self._u_bar,
                                                    self._u_bar)

    def _complete(self) -> None:
        # Provisional u_{i+1}(N-1) = proj(u_i(N-1)); -L e2_i(N) is added at sample 0 of i+1.
        last = self.samples - 1
        self._current_u[last] = self._ops.clip(self._prev_u[last] + self._tail, -self._u_bar,
                                               self._u_bar)

    def alignment_step(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        """Return the law from zero learned terms, storing nothing: ``u = 0``.

        Pure P-type ILC has no feedback, so during a lead-in the plant gets P0
        and stays where it is; learning iteration 1 starts from there.
        """
        out = self._report(x1, x2, x1r, x2r, x2r_dot)
        out.u_ilc = self._zero
        out.u_r = self._zero
        out.u = self._zero
        return out


class PdFeedbackLaw(_BaselineLaw):
    """Fixed-gain PD feedback ``u = u_r = -(kp e1 + kd e2)``, no learning.

    ``u_ilc = 0``; the learning buffers pass through every iteration unchanged
    (only the iteration count advances).  See the module docstring for the
    gains (``pd.kp``, ``pd.kd``).  Same interface as :class:`BlfIlcLaw`.
    """

    name = "pd"

    @staticmethod
    def _check(settings: ControllerSettings) -> None:
        refuse(pd_settings_problems(settings))

    def _load_settings(self, s: ControllerSettings) -> None:
        self._load_report_settings(s)
        self._kp = self._conv(s.pd_kp)
        self._kd = self._conv(s.pd_kd)

    def _feedback(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        out = self._report(x1, x2, x1r, x2r, x2r_dot)
        u_r = -(self._kp * out.e1 + self._kd * out.e2)
        out.u_ilc = self._zero
        out.u_r = u_r
        out.u = u_r
        return out

    def _step(self, k: int, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        self._hold(k)
        return self._feedback(x1, x2, x1r, x2r, x2r_dot)

    def _hold(self, j: int) -> None:
        self._current_u[j] = self._prev_u[j]
        self._current_th1[j] = self._prev_th1[j]
        self._current_th2[j] = self._prev_th2[j]

    def alignment_step(self, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        """Return the same feedback, storing nothing (a PD tracks the lead-in as any reference)."""
        return self._feedback(x1, x2, x1r, x2r, x2r_dot)


class PdIlcLaw(PTypeIlcLaw):
    """PD feedback plus P-type learning of its effort: ``u = u_ilc + u_fb``.

    ``u_fb = -(kp e1 + kd e2)`` (``pd.kp``, ``pd.kd``, as :class:`PdFeedbackLaw`) within
    the iteration, and between iterations the learned input takes over a share
    ``gamma`` (``pd_ilc.gain``) of the feedback it needed, one sample ahead as the
    P-type law (same buffers, same projection ``projection.u_ilc_bound``)::

        u_ilc_i(k) = proj(u_ilc_{i-1}(k)) + gamma u_fb_{i-1}(k+1)

    See the module docstring ("PD plus learning") for the convergence condition.
    """

    name = "pd_ilc"

    @staticmethod
    def _check(settings: ControllerSettings) -> None:
        refuse(pd_ilc_settings_problems(settings))

    def _load_settings(self, s: ControllerSettings) -> None:
        super()._load_settings(s)
        self._gain = self._conv(s.pd_ilc_gain)
        self._kp = self._conv(s.pd_kp)
        self._kd = self._conv(s.pd_kd)

    def _step(self, k: int, x1: Any, x2: Any, x1r: Any, x2r: Any, x2r_dot: Any) -> LawSample:
        out = self._report(x1, x2, x1r, x2r, x2r_dot)
        u_fb = -(self._kp * out.e1 + self._kd * out.e2)
        learned = self._gain * u_fb  # gamma u_fb_i(k): the lead error of sample k-1
        if k == 0:
            if self.finished.iteration > 0:
                self._tail = learned
        else:
            self._current_u[k - 1] = self._ops.clip(self._prev_u[k - 1], -self._u_bar,
                                                    self._u_bar) + learned
        u_ilc = self._prev_u[k] if k < self.samples - 1 else self._prev_u[k] + self._tail
        out.u_ilc = u_ilc
        out.u_r = u_fb
        out.u = u_ilc + u_fb
        return out

    # The lead-in is tracked by the PD feedback alone, storing nothing (not learned): the
    # PD law's own step, on the same attributes (_report, _kp, _kd, _zero).
    alignment_step = PdFeedbackLaw._feedback


#: ``controller.law`` value -> law class.
LAW_CLASSES: dict[str, type[IterativeLaw]] = {
    BlfIlcLaw.name: BlfIlcLaw, PTypeIlcLaw.name: PTypeIlcLaw, PdFeedbackLaw.name: PdFeedbackLaw,
    PdIlcLaw.name: PdIlcLaw}
assert tuple(LAW_CLASSES) == LAWS, "scenario.LAWS and LAW_CLASSES must list the same laws"


def unknown_law(law: Any) -> ScenarioError:
    """Return the refusal of a ``controller.law`` that names no law."""
    return ScenarioError(f"controller.law = {law!r} must be one of {', '.join(LAWS)}")


def make_law(settings: ControllerSettings, samples: int, batch_shape: tuple[int, ...] = (),
             initial_buffers: LearningBuffers | None = None,
             sample_period: float | None = None) -> IterativeLaw:
    """Build the law ``settings.law`` names (``blf_ilc``, ``p_ilc`` or ``pd``), ready to run.

    ``sample_period`` (s) is needed when ``learning.q_filter_cutoff_hz`` is set.
    """
    cls = LAW_CLASSES.get(settings.law)
    if cls is None:
        raise unknown_law(settings.law)
    return cls(settings, samples, batch_shape, initial_buffers=initial_buffers,
               sample_period=sample_period)


def describe_law(settings: ControllerSettings) -> str:
    """One line naming the law and its gains (the controller node logs it at start).

    It also says what is in front of the law and after it when they are on: the state
    estimator (``estimator.kind``) and the Q-filter or forgetting (``learning.*``).
    """
    extras = []
    if settings.estimator == "kalman":
        sensing = ("length only" if settings.estimator_sensing == "length"
                   else "length and velocity")
        extras.append(f"state from a steady-state Kalman filter ({sensing})")
    if float(settings.q_filter_cutoff_hz) > 0.0:
        extras.append(f"Q-filter {float(settings.q_filter_cutoff_hz):g} Hz, order "
                      f"{settings.q_filter_order}")
    if float(settings.forgetting) > 0.0:
        extras.append(f"forgetting {float(settings.forgetting):g}")
    return _describe_law(settings) + "".join(f"; {extra}" for extra in extras)


def _describe_law(settings: ControllerSettings) -> str:
    s = settings
    report = f"sigma/gamma2 reported with k1={s.k1:g} kb1={s.kb1:g} m kb2={s.kb2:g} m/s"
    if s.law == BlfIlcLaw.name:
        return (f"BLF-ILC law: p={s.p:g} q={s.q:g} k1={s.k1:g} k2={s.k2:g} kb1={s.kb1:g} m "
                f"kb2={s.kb2:g} m/s, switching={s.switching}")
    if s.law == PTypeIlcLaw.name:
        return (f"P-type ILC law (baseline, no feedback): u_i(k) = proj(u_(i-1)(k)) - L "
                f"e2_(i-1)(k+1), L={s.p_ilc_gain:g} kPa s/m, u_bar={s.u_ilc_bound:g} kPa; "
                f"{report}")
    if s.law == PdFeedbackLaw.name:
        return (f"PD feedback law (baseline, no learning): u = -(kp e1 + kd e2), "
                f"kp={s.pd_kp:g} kPa/m, kd={s.pd_kd:g} kPa s/m; {report}")
    if s.law == PdIlcLaw.name:
        return (f"PD + P-type learning (baseline): u = u_ilc + u_fb, u_fb = -(kp e1 + kd e2), "
                f"u_ilc_i(k) = proj(u_ilc_(i-1)(k)) + gamma u_fb_(i-1)(k+1), kp={s.pd_kp:g} "
                f"kPa/m, kd={s.pd_kd:g} kPa s/m, gamma={s.pd_ilc_gain:g}, "
                f"u_bar={s.u_ilc_bound:g} kPa; {report}")
    raise unknown_law(s.law)
