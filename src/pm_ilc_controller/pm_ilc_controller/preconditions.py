"""Preconditions of Theorem 1 and the bounds the paper leaves open, derived from the model.

The law itself is :mod:`.law` (and the baselines :mod:`.baselines`); this module
holds what is checked before a trial starts: Remark 2, the robust bounds of
Assumption 1 and Property 2 (:func:`suggest_bounds`), the desired input u_r of
(9) (:func:`desired_input`, :func:`desired_input_profile`), the barrier's domain
at the first sample, the sampled law's clamp limit
(:func:`max_stable_clamp_ratio`), and for the baselines what applies to them
(:func:`check_baseline_preconditions`).  ``settings`` may hold arrays (a sweep):
the first failing parameter set is named.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pm_description.numerics import ARRAY, SCALAR
from pm_description.plant import BenchmarkPlant, PhysicalPlant, SensorNoise
from pm_description.scenario import ControllerSettings, ScenarioError
from pm_description.trajectory import PeriodicReference

from .baselines import PdFeedbackLaw, PdIlcLaw, PTypeIlcLaw, unknown_law
from .estimator import estimation_error_std
from .law import HALF_PI, BlfIlcLaw, stabilizing_function
from .learning_filter import learning_filter_problems
from .settings_check import (check_settings, failing_set, format_values, pd_ilc_settings_problems,
                             pd_settings_problems, p_ilc_settings_problems, require)

__all__ = ["check_preconditions", "check_baseline_preconditions", "suggest_bounds",
           "noise_problems", "NOISE_SIGMAS",
           "desired_input", "desired_input_profile", "max_stable_clamp_ratio",
           "damping_lower_bound", "p_ilc_gain_limit", "linearised_coefficients",
           "nominal_desired_input", "initial_learned_input", "INITIAL_INPUTS"]

#: ``learning.initial_input``: where u_ilc_0 comes from (:func:`initial_learned_input`).
INITIAL_INPUTS = ("zero", "nominal_model", "plant_model")


def _desired_input_on_branch(plant: BenchmarkPlant | PhysicalPlant, reference: PeriodicReference,
                             inflating: bool, high_pressure: bool) -> np.ndarray:
    """u_r(t) of (9) on one branch: ``x2r' = theta^T f_r + g(x_r) u_r + d(x_r)`` solved for u_r."""
    t = reference.times
    zero = np.zeros_like(t)
    unforced = plant.accelerations(t, reference.x1, reference.x2, zero,
                                   np.full(t.shape, inflating), np.full(t.shape, high_pressure),
                                   ARRAY)
    return (reference.x2_dot - unforced) / plant.gain(reference.x1, reference.x2, inflating)


def desired_input(plant: BenchmarkPlant | PhysicalPlant,
                  reference: PeriodicReference) -> np.ndarray:
    """``max |u_r(t)|`` over the inflation/deflation and pressure branches, shape (N,), kPa.

    u_r is the input of (9) that holds the reference exactly; this worst case
    is what the projection bound must cover (Section III-A).
    """
    return np.max([np.abs(_desired_input_on_branch(plant, reference, inflating, high))
                   for inflating in (True, False) for high in (True, False)], axis=0)


def desired_input_profile(plant: BenchmarkPlant | PhysicalPlant,
                          reference: PeriodicReference) -> np.ndarray:
    """Signed u_r(t) (the paper's u_d of Fig. 6) on the branches it selects itself.

    The pressure branch is the one u_r puts P in; the inflation branch follows
    the sign of u_r's own change from the previous sample (the plant's rule).
    """
    by_inflation = []
    for inflating in (True, False):
        high = _desired_input_on_branch(plant, reference, inflating, True)
        low = _desired_input_on_branch(plant, reference, inflating, False)
        by_inflation.append(np.where(plant.is_high_pressure(high, ARRAY), high, low))
    rising = by_inflation[0] - np.roll(by_inflation[0], 1) > 0.0
    return np.where(rising, by_inflation[0], by_inflation[1])


def linearised_coefficients(plant: BenchmarkPlant | PhysicalPlant,
                            period: float) -> dict[str, float]:
    """Return the constant coefficients of (2) that fit the plant at rest at P0, inflating.

    ``x'' = -B x' - K x + (a x' + b x + c) u`` (2) with ``-K = da/dx``, ``-B = da/dx'``,
    ``c = da/du``, ``b = d2a/dx du``, ``a = d2a/dx' du`` of the plant's acceleration at
    ``x = x' = u = 0`` on its inflation branch and P0's pressure branch, averaged over one
    period (the benchmark's B(t), K(t) vary).  For the physical model (1) in one branch
    that is bilinear in (x, P): exactly its :meth:`~PhysicalParameters.normalized` values.
    """
    high = bool(plant.is_high_pressure(0.0, SCALAR))
    f = plant.dynamics(True, high, SCALAR)
    h, du = 1e-4, 1.0
    times = np.linspace(0.0, period, 16, endpoint=False)

    def mean(fn: Any) -> float:
        return float(np.mean([fn(t) for t in times]))

    def d_u(t: float, x: float, v: float) -> float:
        return (f(t, x, v, du) - f(t, x, v, -du)) / (2 * du)

    return {
        "K": -mean(lambda t: (f(t, h, 0.0, 0.0) - f(t, -h, 0.0, 0.0)) / (2 * h)),
        "B": -mean(lambda t: (f(t, 0.0, h, 0.0) - f(t, 0.0, -h, 0.0)) / (2 * h)),
        "c": mean(lambda t: d_u(t, 0.0, 0.0)),
        "b": mean(lambda t: (d_u(t, h, 0.0) - d_u(t, -h, 0.0)) / (2 * h)),
        "a": mean(lambda t: (d_u(t, 0.0, h) - d_u(t, 0.0, -h)) / (2 * h)),
    }


def nominal_desired_input(plant: BenchmarkPlant | PhysicalPlant,
                          reference: PeriodicReference) -> np.ndarray:
    """Return u_r(t) of the linearised model (2) (:func:`linearised_coefficients`), kPa.

    ``u = (x2r' + B x2r + K x1r) / (a x2r + b x1r + c)``: the desired input an identified
    model at the operating point gives, blind to the plant's inflation/deflation and
    pressure branches.
    """
    m = linearised_coefficients(plant, reference.period)
    return ((reference.x2_dot + m["B"] * reference.x2 + m["K"] * reference.x1)
            / (m["a"] * reference.x2 + m["b"] * reference.x1 + m["c"]))


def initial_learned_input(kind: str, plant: BenchmarkPlant | PhysicalPlant,
                          reference: PeriodicReference) -> np.ndarray:
    """Return u_ilc_0 (kPa, shape (N,)) for ``learning.initial_input = kind``.

    ``zero``: the paper's; ``nominal_model``: :func:`nominal_desired_input`;
    ``plant_model``: :func:`desired_input_profile` of the plant model itself.
    """
    if kind == "zero":
        return np.zeros(reference.samples)
    if kind == "nominal_model":
        return nominal_desired_input(plant, reference)
    if kind == "plant_model":
        return desired_input_profile(plant, reference)
    raise ScenarioError(f"learning.initial_input = {kind!r} must be one of "
                        f"{', '.join(INITIAL_INPUTS)}")


def suggest_bounds(plant: BenchmarkPlant | PhysicalPlant, reference: PeriodicReference,
                   position_limit: float, velocity_limit: float) -> dict[str, float]:
    """Return the model-derived limits on the bounds the paper leaves open.

    See docs/paper_decisions.md, decision 4.  For ``g = a x2 + b x1 + c`` over
    ``|x1| < ks1``, ``|x2| < ks2``:
    ``g >= c - |a| ks2 - |b| ks1`` (Property 2) and
    ``|g(x) - g(x_r)| = |a e2 + b e1| <= sqrt(a^2 + b^2) ||e||`` (Assumption 1);
    ``beta`` is the friction's Lipschitz bound; ``u_bar >= sup |u_r|`` and
    ``theta_bar_j >= sup |theta_j|`` (Section III-A).
    """
    if isinstance(plant, BenchmarkPlant):
        branches = [(plant.params.a, plant.params.b, plant.params.c)]
        sup_k, sup_b = plant.params.sup_stiffness(), plant.params.sup_damping()
    else:  # a = -B1/M differs between inflation and deflation: take the worse branch
        n_in, n_de = plant.params.normalized(True), plant.params.normalized(False)
        branches = [(n.a, n.b, n.c) for n in (n_in, n_de)]
        sup_k, sup_b = abs(n_in.K), max(abs(n_in.B), abs(n_de.B))
    g_inf = min(c - abs(a) * velocity_limit - abs(b) * position_limit for a, b, c in branches)
    g_sup = max(c + abs(a) * velocity_limit + abs(b) * position_limit for a, b, c in branches)
    alpha = max(math.hypot(a, b) for a, b, _ in branches)
    return {
        "g_min_at_most": g_inf,
        "g_sup": g_sup,
        "alpha_at_least": alpha,
        "beta_at_least": plant.friction.lipschitz_bound(),
        "u_ilc_bound_at_least": float(np.max(desired_input(plant, reference))),
        "theta_bound_stiffness_at_least": sup_k,
        "theta_bound_damping_at_least": sup_b,
    }


def max_stable_clamp_ratio(sample_period: float, gain: Any, p: Any) -> Any:
    """Largest ``barrier.clamp_ratio`` for which the clamped learning step does not overshoot.

    Where ``|gamma2|/kb2`` is clamped at ``rho``, the current-iteration term of (5)
    is linear in gamma2 with slope ``p / cos^2(pi rho^2 / 2)``; one sample of it
    changes gamma2 by about ``-dt g p / cos^2(...)`` times itself.  That stays
    below 1 (no overshoot, let alone the divergence past 2) for
    ``rho <= sqrt((2/pi) arccos(sqrt(dt g p)))``.
    """
    step = np.asarray(sample_period * gain * p, dtype=float)
    with np.errstate(invalid="ignore"):
        ratio = np.sqrt(np.arccos(np.sqrt(np.minimum(step, 1.0))) / HALF_PI)
    return ratio


#: The estimation error is bounded by this many of its standard deviations: the largest
#: of the 1e5 samples of a 100-iteration trial of a Gaussian error is about 4.9 sigma
#: (4 sigma is passed about 6 times in 1e5 samples).
NOISE_SIGMAS = 5.0


def noise_problems(settings: ControllerSettings, reference: PeriodicReference,
                   position_limit: float, velocity_limit: float,
                   sensor_noise: SensorNoise | None = None) -> list[str]:
    """Return why the barriers leave no room for the estimation error (empty if they do).

    The law keeps the errors of the state it is *given* inside its barriers; the
    plant's own errors are further out by the estimation error, bounded by
    ``NOISE_SIGMAS`` times its std (:func:`pm_ilc_controller.estimator.estimation_error_std`:
    the sensor noise itself without an estimator, the Kalman filter's steady-state
    covariance with one).  With ``d1``, ``dg`` those bounds on e1 and gamma2:

    * Remark 2 with the error: ``kb1 + d1 < ks1 - sup|x1r|`` and
      ``kb2 + dg < ks2 - sup|x2r| - k1 (kb1 + d1)``;
    * the error alone must not reach the barrier's clamp: ``d1 < rho kb1`` and
      ``dg < rho kb2`` (``rho = barrier.clamp_ratio``; past it every sample is a
      barrier sample even at perfect tracking).

    ``sensor_noise`` (the simulated sensor's, offline) must not exceed the noise the
    controller assumes (``estimator.position_std`` / ``velocity_std``): the bounds
    are computed from the latter.
    """
    problems: list[str] = []
    assumed = (float(settings.estimator_position_std), float(settings.estimator_velocity_std))
    if sensor_noise is not None:
        length_only = settings.estimator == "kalman" and settings.estimator_sensing == "length"
        for name, actual, belief in (("position_std", sensor_noise.position_std, assumed[0]),
                                     ("velocity_std", sensor_noise.velocity_std, assumed[1])):
            if name == "velocity_std" and length_only:
                continue  # the velocity samples are not read
            if actual > belief:
                problems.append(
                    f"the sensor noise plant.noise.{name} = {actual:.6g} exceeds what the "
                    f"controller assumes, estimator.{name} = {belief:.6g}: the noise "
                    f"precondition would be checked against too little noise")
    if assumed == (0.0, 0.0) and settings.estimator != "kalman":
        return problems  # exact states: nothing to make room for
    std = estimation_error_std(settings)
    d1, dg = NOISE_SIGMAS * std.e1, NOISE_SIGMAS * std.gamma2
    what = (f"the {NOISE_SIGMAS:g}-sigma error of the state the law is given "
            + ("(steady-state Kalman filter, estimator.sensing = "
               f"{settings.estimator_sensing})" if settings.estimator == "kalman"
               else "(estimator.kind = none: the sensor noise itself)")
            + f" is {d1:.3g} m on e1 and {dg:.3g} m/s on gamma2")
    kb1 = np.asarray(settings.kb1, dtype=float)
    kb2 = np.asarray(settings.kb2, dtype=float)
    k1 = np.asarray(settings.k1, dtype=float)
    rho = np.asarray(settings.barrier_clamp_ratio, dtype=float)
    sup1, sup2 = reference.sup_position, reference.sup_velocity
    room1 = position_limit - sup1
    room2 = velocity_limit - sup2 - k1 * (kb1 + d1)

    def first(bad: Any, *values: Any) -> tuple[float, ...]:
        """Return the values of the first failing parameter set (floats)."""
        i = int(np.flatnonzero(np.atleast_1d(bad))[0])
        return tuple(float(np.atleast_1d(np.broadcast_to(v, np.shape(bad)))[i])
                     if np.ndim(bad) else float(v) for v in values)

    bad = kb1 + d1 >= room1
    if np.any(bad):
        (k,) = first(bad, kb1)
        problems.append(f"{what}; Remark 2 with it requires kb1 + {d1:.3g} < ks1 - sup|x1r| "
                        f"= {room1:.6g} m, but kb1 = {k:.6g} m{failing_set(bad)} leaves "
                        f"{room1 - k:.3g} m")
    bad = kb2 + dg >= room2
    if np.any(bad):
        k, g, kk, r = first(bad, kb2, k1, kb1, room2)
        problems.append(f"{what}; Remark 2 with it requires kb2 + {dg:.3g} < ks2 - sup|x2r| - "
                        f"k1 (kb1 + {d1:.3g}) = {velocity_limit:.6g} - {sup2:.6g} - {g:.6g} x "
                        f"{kk + d1:.6g} = {r:.6g} m/s, but kb2 = {k:.6g} m/s{failing_set(bad)} "
                        f"leaves {r - k:.3g} m/s")
    for name, bound, kb, unit in (("e1", d1, kb1, "m"), ("gamma2", dg, kb2, "m/s")):
        bad = bound >= rho * kb
        if np.any(bad):
            k, r = first(bad, kb, rho)
            problems.append(f"{what}; it must stay below the barrier's clamp, but on {name} it "
                            f"reaches {bound / k:.3g} of the barrier (kb = {k:.6g} {unit}) and "
                            f"barrier.clamp_ratio = {r:.6g}{failing_set(bad)}: a lower noise, "
                            "an estimator (estimator.kind = kalman) or a wider barrier")
    return problems


def check_preconditions(settings: ControllerSettings, reference: PeriodicReference,
                        position_limit: float, velocity_limit: float,
                        plant: BenchmarkPlant | PhysicalPlant | None = None,
                        initial_state: tuple[float, float] | None = None,
                        sample_period: float | None = None,
                        sensor_noise: SensorNoise | None = None) -> None:
    """Refuse a scenario that breaks Remark 2 or another precondition of Theorem 1.

    Checks, each reported with its numbers:

    * every gain and bound positive (:func:`check_settings`);
    * Remark 2: ``kb1 < ks1 - sup|x1r|`` and ``kb2 < ks2 - sup|x2r| - k1 kb1``;
    * with the plant known: ``g_min <= inf g``, ``alpha``, ``beta`` at least
      the Lipschitz bounds, ``u_bar >= sup|u_r|``, ``theta_bar >= sup|theta|``;
    * with the initial state known: ``|e1(0)| < kb1`` and ``|gamma2(0)| < kb2``
      (the barrier's domain, (8) and (19));
    * with the sample period known: ``barrier.clamp_ratio`` at most
      :func:`max_stable_clamp_ratio` (the sampled law near the barrier,
      docs/paper_decisions.md, decision 8), using ``sup g`` of the plant if known, else g_min;
    * the barriers leave room for the estimation error (:func:`noise_problems`, with
      the simulated ``sensor_noise`` if known; docs/estimation.md).

    ``settings`` may hold arrays (a sweep); the first failing set is named.

    All of this is about the BLF law.  For a baseline (``settings.law`` other
    than ``blf_ilc``) only what applies to it is checked, by
    :func:`check_baseline_preconditions`.  Every law: ``learning.*`` (the
    Q-filter's cutoff below Nyquist, the forgetting in [0, 1)).
    """
    learning = learning_filter_problems(settings, sample_period)
    if learning:
        raise ScenarioError("scenario refused: " + "; ".join(learning))
    if settings.law != BlfIlcLaw.name:
        check_baseline_preconditions(settings, reference, position_limit, velocity_limit, plant)
        return
    check_settings(settings)
    problems: list[str] = []
    kb1 = np.asarray(settings.kb1, dtype=float)
    kb2 = np.asarray(settings.kb2, dtype=float)
    k1 = np.asarray(settings.k1, dtype=float)
    sup1, sup2 = reference.sup_position, reference.sup_velocity
    limit1 = position_limit - sup1
    bad = kb1 >= limit1
    if np.any(bad):
        problems.append(
            f"Remark 2 requires kb1 < ks1 - sup|x1r|: "
            f"kb1 = {format_values(kb1[bad] if kb1.ndim else kb1)}"
            f"{failing_set(bad)} but ks1 - sup|x1r| = {position_limit:.6g} - {sup1:.6g} = "
            f"{limit1:.6g} m")
    limit2 = velocity_limit - sup2 - k1 * kb1
    bad = kb2 >= limit2
    if np.any(bad):
        i = int(np.flatnonzero(np.atleast_1d(bad))[0])
        pick = (lambda v: np.atleast_1d(v)[i] if np.size(v) > 1 else float(v))
        problems.append(
            f"Remark 2 requires kb2 < ks2 - sup|x2r| - k1 kb1: kb2 = {pick(kb2):.6g}"
            f"{failing_set(bad)} but {velocity_limit:.6g} - {sup2:.6g} - {pick(k1):.6g} x "
            f"{pick(kb1):.6g} = {pick(limit2):.6g} m/s")
    if plant is not None:
        lim = suggest_bounds(plant, reference, position_limit, velocity_limit)
        checks = (
            ("robust.g_min", settings.g_min, lambda v: v <= lim["g_min_at_most"], "<=",
             lim["g_min_at_most"], "inf g(x) = c - |a| ks2 - |b| ks1 (Property 2)"),
            ("robust.alpha", settings.alpha, lambda v: v >= lim["alpha_at_least"], ">=",
             lim["alpha_at_least"], "sqrt(a^2 + b^2), the Lipschitz bound of g (Assumption 1)"),
            ("robust.beta", settings.beta, lambda v: v >= lim["beta_at_least"] * (1 - 1e-12), ">=",
             lim["beta_at_least"], "the friction's Lipschitz bound (Assumption 1)"),
            ("projection.u_ilc_bound", settings.u_ilc_bound,
             lambda v: v >= lim["u_ilc_bound_at_least"], ">=", lim["u_ilc_bound_at_least"],
             "sup|u_r(t)|, the desired input along the reference (Section III-A)"),
            ("projection.theta_bound[0]", settings.theta_bound[0],
             lambda v: v >= lim["theta_bound_stiffness_at_least"], ">=",
             lim["theta_bound_stiffness_at_least"], "sup|K(t)|"),
            ("projection.theta_bound[1]", settings.theta_bound[1],
             lambda v: v >= lim["theta_bound_damping_at_least"], ">=",
             lim["theta_bound_damping_at_least"], "sup|B(t)|"),
        )
        for name, value, ok, op, limit, why in checks:
            arr = np.asarray(value, dtype=float)
            good = ok(arr)
            if not np.all(good):
                i = int(np.flatnonzero(~np.atleast_1d(good))[0])
                shown = np.atleast_1d(arr)[i] if arr.size > 1 else float(arr)
                problems.append(f"{name} = {shown:.6g}{failing_set(~np.atleast_1d(good))} must "
                                f"be {op} {limit:.6g}, {why}")
    if sample_period is not None:
        gain = (suggest_bounds(plant, reference, position_limit, velocity_limit)["g_sup"]
                if plant is not None else settings.g_min)
        limit = max_stable_clamp_ratio(sample_period, gain, settings.p)
        clamp = np.asarray(settings.barrier_clamp_ratio, dtype=float)
        bad = ~(clamp <= limit)
        if np.any(bad):
            i = int(np.flatnonzero(np.atleast_1d(bad))[0])
            pick = (lambda v: np.atleast_1d(v)[i] if np.size(v) > 1 else float(v))
            step = sample_period * pick(gain) * pick(settings.p) / np.cos(
                HALF_PI * pick(clamp) ** 2) ** 2
            problems.append(
                f"barrier.clamp_ratio = {pick(clamp):.6g}{failing_set(bad)} makes the clamped "
                f"learning step dt g p / cos^2(pi rho^2 / 2) = {step:.3g}, which must be < 1 "
                f"at dt = {sample_period:g} s (else the sampled law overshoots near the barrier, "
                f"docs/paper_decisions.md, decision 8); use clamp_ratio <= {pick(limit):.4f} "
                "for these gains")
    if initial_state is not None:
        x1, x2 = initial_state
        e1 = x1 - float(reference.x1[0])
        sigma = stabilizing_function(e1, float(reference.x2[0]), k1, kb1)
        gamma2 = x2 - sigma
        bad1 = np.abs(e1) >= kb1
        bad2 = np.abs(gamma2) >= kb2
        if np.any(bad1) or np.any(bad2):
            problems.append(
                f"the barrier needs |e1(0)| < kb1 and |gamma2(0)| < kb2 at the first sample, but "
                f"x(0) = ({x1:.6g} m, {x2:.6g} m/s) gives |e1(0)| = {format_values(np.abs(e1))} m "
                f"(kb1 = {format_values(kb1)}) and "
                f"|gamma2(0)| = {format_values(np.abs(gamma2))} m/s "
                f"(kb2 = {format_values(kb2)}); "
                f"start on the orbit or use a lead-in (docs/paper_decisions.md, decision 7)")
    problems += noise_problems(settings, reference, position_limit, velocity_limit, sensor_noise)
    if problems:
        raise ScenarioError("scenario refused: " + "; ".join(problems))


def damping_lower_bound(plant: BenchmarkPlant | PhysicalPlant) -> float:
    """Smallest damping B (1/s) of the plant over its inflation/deflation branches."""
    if isinstance(plant, BenchmarkPlant):
        p = plant.params
        return min(p.damping_inflation_mean - abs(p.damping_inflation_amplitude),
                   p.damping_deflation_mean - abs(p.damping_deflation_amplitude))
    return min(plant.params.normalized(True).B, plant.params.normalized(False).B)


def p_ilc_gain_limit(plant: BenchmarkPlant | PhysicalPlant, reference: PeriodicReference,
                     position_limit: float, velocity_limit: float) -> float:
    """Return ``2 B_min / g_sup``, the limit on the P-type ILC gain.

    Below it every frequency of the learned input contracts (``rho(w) < 1``, module
    docstring) for every branch of B and every g in the constraint box.
    """
    g_sup = suggest_bounds(plant, reference, position_limit, velocity_limit)["g_sup"]
    return 2.0 * damping_lower_bound(plant) / g_sup


def check_baseline_preconditions(settings: ControllerSettings, reference: PeriodicReference,
                                 position_limit: float, velocity_limit: float,
                                 plant: BenchmarkPlant | PhysicalPlant | None = None) -> None:
    """Refuse what does not apply to a baseline (called by :func:`check_preconditions`).

    Both: their gains positive; ``k1``, ``kb1``, ``kb2`` positive and the clamp
    ratio in (0, 1) (they report sigma, gamma2 and the margins).  P-type ILC,
    with the plant known: ``u_bar >= sup|u_r|`` (the projection must leave the
    desired input reachable) and ``L < 2 B_min / g_sup`` (:func:`p_ilc_gain_limit`).
    Remark 2 and the barrier's domain at the first sample are the BLF law's
    and are not checked.
    """
    s = settings
    if s.law == PTypeIlcLaw.name:
        problems = p_ilc_settings_problems(s)
        if plant is not None and not problems:
            sup_u = suggest_bounds(plant, reference, position_limit,
                                   velocity_limit)["u_ilc_bound_at_least"]
            require(problems, "projection.u_ilc_bound", s.u_ilc_bound,
                    np.asarray(s.u_ilc_bound, dtype=float) >= sup_u,
                    f">= {sup_u:.6g}, sup|u_r(t)|, the desired input along the reference "
                    "(the projection must leave it reachable)")
            limit = p_ilc_gain_limit(plant, reference, position_limit, velocity_limit)
            require(problems, "p_ilc.gain", s.p_ilc_gain,
                    np.asarray(s.p_ilc_gain, dtype=float) < limit,
                    f"< 2 B_min / g_sup = 2 x {damping_lower_bound(plant):.6g} / "
                    f"{2.0 * damping_lower_bound(plant) / limit:.6g} = {limit:.6g} kPa s/m, "
                    "below which every frequency of the learned input converges "
                    "(pm_ilc_controller.preconditions)")
    elif s.law == PdFeedbackLaw.name:
        problems = pd_settings_problems(s)
    elif s.law == PdIlcLaw.name:
        problems = pd_ilc_settings_problems(s)
    else:
        raise unknown_law(s.law)
    if problems:
        raise ScenarioError("scenario refused: " + "; ".join(problems))
