"""The composite energy function E_i(T) of (9), per iteration: the value Theorem 1 bounds.

The paper's CEF (9), evaluated at the end of each iteration::

    E_i(T) = V^1_{1,i}(T) + V^1_{2,i}(T) + V^2_i(T) + V^3_i(T)
    V^1_{1,i}(T) = kb1^2/pi tan(pi e1_i(T)^2 / (2 kb1^2))          tangent BLF (8) of e1
    V^1_{2,i}(T) = kb2^2/pi tan(pi gamma2_i(T)^2 / (2 kb2^2))      tangent BLF (8) of gamma2
    V^2_i(T)     = 1/(2p) int_0^T g_r (u_ilc_i - u_r)^2 dt          learning error of (5)
    V^3_i(T)     = 1/(2q) int_0^T |theta - theta_hat_i|^2 dt        estimation error of (6)

Part II of the proof, (26), shows ``E_i(T) - E_{i-1}(T) <= -int_0^T (k1 e1_i^2 + k2
gamma2_i^2) dt`` (:attr:`CompositeEnergy.dissipation` is that integral): E_i(T) does not
increase from one iteration to the next, and it is finite only while ``|e1| < kb1`` and
``|gamma2| < kb2`` (the barriers).

How it is evaluated on sampled data (the decisions, said once):

* ``u_r`` is the paper's desired input (the u that holds the reference exactly,
  :func:`pm_ilc_controller.preconditions.desired_input_profile`), ``g_r = g(x_r)``,
  ``theta = [-K(t), -B(t)]`` (3): all three come from the scenario's *plant model*.
  On the simulated plant they are the truth; for a rig they are the model's values,
  so V^2 and V^3 measure the distance to the model, not to the unknown rig.
* the integrals are left Riemann sums over the period's N samples (``dt`` each),
  the law's zero-order hold: sample k stands for ``[k dt, (k+1) dt)``;
* ``t = T`` is the period's last sample (the next sample is the next
  iteration's ``t = 0``, which the alignment condition makes the same state);
* theta's branch (inflating or not, above or below the K switch pressure) is
  the plant's own rule applied to the commanded u after the valve
  (:func:`inflation_branches`); K(t), B(t) at the plant's time of the sample,
  counted from the trial's first sample (lead-in included).
* a plant model without a theta of its own (the physical model (1) has
  pressure-dependent B, K; theta of (3) is not a function of t alone) gives
  V^3 = NaN and then E = NaN: the parts that are known are still returned.

Units are the implementation's (m, m/s, kPa, 1/s, 1/s^2), as in the law: the
paper's E adds terms of different units, so only its trend over the
iterations means something, not its value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from pm_description.numerics import ARRAY
from pm_description.scenario import Scenario, ScenarioError
from pm_description.trajectory import TrajectoryError
from pm_ilc_controller.law import tangent_blf
from pm_ilc_controller.preconditions import desired_input_profile

__all__ = ["CompositeEnergy", "composite_energy", "inflation_branches", "model_terms",
           "trial_energy", "ENERGY_PARTS"]

#: (attribute, label) of the parts of E_i(T), in the order of (9).
ENERGY_PARTS = (("v1_e1", "$V^1_1$: BLF of $e_1$"),
                ("v1_gamma2", "$V^1_2$: BLF of $\\gamma_2$"),
                ("v2", "$V^2$: $u^{ilc}$ learning error"),
                ("v3", "$V^3$: $\\hat\\theta$ estimation error"))


@dataclass(frozen=True)
class CompositeEnergy:
    """E_i(T) of (9) and its parts, one value per iteration (arrays of shape (I,))."""

    iterations: np.ndarray
    v1_e1: np.ndarray
    v1_gamma2: np.ndarray
    v2: np.ndarray
    v3: np.ndarray
    dissipation: np.ndarray  # int_0^T (k1 e1^2 + k2 gamma2^2) dt, the bound of (26)

    @property
    def total(self) -> np.ndarray:
        """E_i(T) = V^1_1 + V^1_2 + V^2 + V^3 (inf past a barrier, NaN if a part is unknown)."""
        return self.v1_e1 + self.v1_gamma2 + self.v2 + self.v3

    def rows(self) -> list[dict[str, float]]:
        """One dict per iteration: ``iteration``, the parts and ``energy`` (E_i(T))."""
        total = self.total
        return [{"iteration": int(it), "v1_e1": float(self.v1_e1[j]),
                 "v1_gamma2": float(self.v1_gamma2[j]), "v2": float(self.v2[j]),
                 "v3": float(self.v3[j]), "energy": float(total[j]),
                 "dissipation": float(self.dissipation[j])}
                for j, it in enumerate(self.iterations)]


def composite_energy(iterations: Any, e1_end: Any, gamma2_end: Any, kb1: float, kb2: float,
                     u_ilc: Any, u_desired: Any, g_r: Any, theta_hat: Any, theta: Any,
                     p: float, q: float, dt: float, k1: float = 0.0, k2: float = 0.0,
                     e1: Any = None, gamma2: Any = None) -> CompositeEnergy:
    """Evaluate (9) at t = T for every iteration (see the module docstring).

    ``e1_end``, ``gamma2_end``: shape (I,), the errors at the period's end;
    ``u_ilc``: (I, N); ``u_desired`` and ``g_r``: (N,) or (I, N);
    ``theta_hat`` and ``theta``: (I, N, 2) or broadcastable ([theta_1, theta_2]
    = [-K, -B]).  ``e1``, ``gamma2`` (I, N) with the gains ``k1``, ``k2`` give the
    dissipation of (26) (NaN without them).  Samples that are NaN (not recorded)
    are left out of the sums.
    """
    if not (p > 0.0 and q > 0.0 and dt > 0.0):
        raise ValueError(f"p = {p!r}, q = {q!r} and dt = {dt!r} must all be > 0")
    u_ilc = np.asarray(u_ilc, dtype=float)
    learning = np.broadcast_to(np.asarray(g_r, dtype=float), u_ilc.shape) * \
        np.square(u_ilc - np.asarray(u_desired, dtype=float))
    mismatch = np.asarray(theta, dtype=float) - np.asarray(theta_hat, dtype=float)
    estimation = np.sum(np.square(mismatch), axis=-1)
    # A sample nothing was recorded for is left out; theta unknown everywhere stays NaN.
    recorded = np.isfinite(u_ilc)
    v2 = np.sum(np.where(recorded, learning, 0.0), axis=-1) * dt / (2.0 * p)
    v3 = np.sum(np.where(recorded, estimation, 0.0), axis=-1) * dt / (2.0 * q)
    v3 = np.where(np.all(np.isnan(estimation), axis=-1), np.nan, v3)
    if e1 is None or gamma2 is None:
        dissipation = np.full(np.shape(e1_end), np.nan)
    else:
        rate = k1 * np.square(np.asarray(e1, dtype=float)) + \
            k2 * np.square(np.asarray(gamma2, dtype=float))
        dissipation = np.sum(np.where(np.isfinite(rate), rate, 0.0), axis=-1) * dt
    return CompositeEnergy(np.asarray(iterations, dtype=int),
                           np.asarray(tangent_blf(e1_end, kb1), dtype=float),
                           np.asarray(tangent_blf(gamma2_end, kb2), dtype=float),
                           np.asarray(v2, dtype=float), np.asarray(v3, dtype=float),
                           np.asarray(dissipation, dtype=float))


def inflation_branches(u: Any, previous: float = 0.0, inflating: bool = True) -> np.ndarray:
    """Whether the plant is inflating at each sample of the command sequence ``u``.

    :class:`pm_description.plant.PlantSimulator`'s rule: inflating while u rises
    from the previous command, deflating while it falls, unchanged when it is
    equal (or not known: NaN).  ``previous``/``inflating``: the state before ``u[0]``
    (the simulator starts at 0.0, inflating).
    """
    out = np.empty(np.shape(u), dtype=bool)
    state, last = bool(inflating), float(previous)
    for j, value in enumerate(np.asarray(u, dtype=float).tolist()):
        if value > last:
            state = True
        elif value < last:
            state = False
        if not math.isnan(value):
            last = value
        out[j] = state
    return out


def model_terms(scenario: Scenario, u: np.ndarray, lead_in_u: np.ndarray | None = None,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return u_r (N,), g_r (N,) and theta (I, N, 2) of the scenario's plant model.

    ``u`` (I, N) is the commanded input of each iteration, ``lead_in_u`` the
    lead-in's (they fix theta's branch and the plant's time).  theta is NaN
    for a plant model without ``coefficients(t, ...)`` (module docstring); all
    three are NaN when the scenario's model cannot be built.
    """
    u = np.asarray(u, dtype=float)
    theta = np.full(u.shape + (2,), np.nan)
    try:
        plant = scenario.plant()
        reference = scenario.reference()
        u_desired = desired_input_profile(plant, reference)
    except (ScenarioError, TrajectoryError, OSError):  # no model: V2 and V3 are unknown
        return np.full(u.shape[-1], np.nan), np.full(u.shape[-1], np.nan), theta
    g_r = np.asarray(plant.gain(reference.x1, reference.x2), dtype=float)
    coefficients = getattr(plant, "coefficients", None)
    if coefficients is not None:
        lead = np.asarray(lead_in_u if lead_in_u is not None else [], dtype=float)
        applied = scenario.valve().command_through_valve(
            np.concatenate([lead, u.reshape(-1)]), ARRAY)
        inflating = inflation_branches(applied)[lead.size:].reshape(u.shape)
        high = plant.is_high_pressure(applied[lead.size:].reshape(u.shape), ARRAY)
        t = (lead.size + np.arange(u.size).reshape(u.shape)) * reference.dt
        damping, stiffness = coefficients(t, inflating, high, ARRAY)
        theta = np.stack([-stiffness, -damping], axis=-1)
    return u_desired, g_r, theta


def trial_energy(scenario: Scenario, iterations: Any, signals: Mapping[str, np.ndarray],
                 lead_in_u: np.ndarray | None = None) -> CompositeEnergy:
    """E_i(T) of a trial from its per-sample signals ``[iteration, k]`` (offline or a bag).

    ``signals`` needs ``e1, gamma2, u, u_ilc, theta_hat_1, theta_hat_2``; the
    errors at T are the last sample's (NaN if the bag lacks it).
    """
    settings = scenario.controller()
    u_desired, g_r, theta = model_terms(scenario, signals["u"], lead_in_u)
    theta_hat = np.stack([signals["theta_hat_1"], signals["theta_hat_2"]], axis=-1)
    return composite_energy(iterations, np.asarray(signals["e1"])[:, -1],
                            np.asarray(signals["gamma2"])[:, -1], float(settings.kb1),
                            float(settings.kb2), signals["u_ilc"], u_desired, g_r, theta_hat,
                            theta, float(settings.p), float(settings.q),
                            1.0 / scenario.sample_rate, float(settings.k1), float(settings.k2),
                            signals["e1"], signals["gamma2"])
