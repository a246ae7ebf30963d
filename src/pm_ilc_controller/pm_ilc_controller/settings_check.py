"""Checks of controller settings that need no scenario: signs, ranges, modes.

Every law refuses settings it cannot run with at construction
(:meth:`pm_ilc_controller.law.IterativeLaw._check`); the checks that need the
reference, the plant or the initial state are :mod:`.preconditions`.  Settings
may hold arrays (a sweep): the first failing parameter set is named.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pm_description.scenario import ControllerSettings, ScenarioError

__all__ = ["require", "require_positive", "check_report_settings", "check_settings",
           "format_values", "failing_set", "p_ilc_settings_problems", "pd_settings_problems",
           "pd_ilc_settings_problems", "refuse"]


def failing_set(v: Any) -> str:
    """Return `` (parameter set i)`` for the first true element of a batch, else ``""``."""
    arr = np.atleast_1d(np.asarray(v))
    if arr.size == 1:
        return ""
    return f" (parameter set {int(np.flatnonzero(arr)[0])})"


def format_values(v: Any) -> str:
    """Return a value (or a batch of values) formatted for a refusal message."""
    arr = np.asarray(v, dtype=float)
    if arr.size == 1:
        return f"{float(arr.reshape(-1)[0]):.6g}"
    return np.array2string(arr, precision=6)


def require(problems: list[str], name: str, value: Any, ok: Any, rule: str) -> None:
    """Append ``"<name> = <value> must be <rule>"`` to ``problems`` unless the value passes.

    It fails where ``ok`` fails or ``value`` is not finite (the first failing parameter
    set of a sweep is named).
    """
    bad = ~np.asarray(ok)
    if np.any(bad) or not np.all(np.isfinite(np.asarray(value, dtype=float))):
        first = np.flatnonzero(np.atleast_1d(bad | ~np.isfinite(np.asarray(value, float))))
        idx = int(first[0]) if first.size else 0
        flat = np.atleast_1d(np.asarray(value, dtype=float)).reshape(-1)
        shown = flat[idx] if flat.size > 1 else flat[0]
        where = f" (parameter set {idx})" if flat.size > 1 else ""
        problems.append(f"{name} = {shown:.6g}{where} must be {rule}")


def require_positive(problems: list[str], *named: tuple[str, Any]) -> None:
    """:func:`require` ``> 0`` for each ``(parameter name, value)``."""
    for name, value in named:
        require(problems, name, value, np.asarray(value, dtype=float) > 0.0, "> 0")


def check_report_settings(s: ControllerSettings, problems: list[str]) -> None:
    """Check the settings every law needs to compute sigma, gamma2 and the barrier margins.

    ``k1``, ``kb1``, ``kb2`` must be positive and ``barrier.clamp_ratio`` in (0, 1).
    """
    require_positive(problems, ("gains.k1", s.k1), ("bounds.kb1", s.kb1), ("bounds.kb2", s.kb2))
    clamp = np.asarray(s.barrier_clamp_ratio, dtype=float)
    require(problems, "barrier.clamp_ratio", clamp, (clamp > 0.0) & (clamp < 1.0), "in (0, 1)")


def check_settings(s: ControllerSettings) -> None:
    """Refuse gains and bounds that no scenario can make valid (signs, ranges, modes)."""
    problems: list[str] = []

    def need(name: str, value: Any, ok: Any, rule: str) -> None:
        require(problems, name, value, ok, rule)

    require_positive(problems, ("gains.p", s.p), ("gains.q", s.q), ("gains.k1", s.k1),
                     ("gains.k2", s.k2), ("bounds.kb1", s.kb1), ("bounds.kb2", s.kb2),
                     ("robust.g_min", s.g_min), ("projection.u_ilc_bound", s.u_ilc_bound),
                     ("projection.theta_bound[0]", s.theta_bound[0]),
                     ("projection.theta_bound[1]", s.theta_bound[1]))
    for name, value in (("robust.alpha", s.alpha), ("robust.beta", s.beta)):
        need(name, value, np.asarray(value, dtype=float) >= 0.0, ">= 0")
    clamp = np.asarray(s.barrier_clamp_ratio, dtype=float)
    need("barrier.clamp_ratio", clamp, (clamp > 0.0) & (clamp < 1.0), "in (0, 1)")
    if s.switching not in ("sign", "boundary_layer"):
        problems.append(f"robust.switching = {s.switching!r} must be 'sign' or 'boundary_layer'")
    elif s.switching == "boundary_layer":
        need("robust.boundary_layer_width", s.boundary_layer_width,
             np.asarray(s.boundary_layer_width, dtype=float) > 0.0, "> 0 with a boundary layer")
    refuse(problems)


def refuse(problems: list[str]) -> None:
    """Raise the one error of refused controller settings when there are ``problems``."""
    if problems:
        raise ScenarioError("controller settings refused: " + "; ".join(problems))


def p_ilc_settings_problems(s: ControllerSettings) -> list[str]:
    """Return what is wrong with the P-type ILC baseline's own settings (its gain, u_bar)."""
    problems: list[str] = []
    require_positive(problems, ("p_ilc.gain", s.p_ilc_gain),
                     ("projection.u_ilc_bound", s.u_ilc_bound))
    check_report_settings(s, problems)
    return problems


def pd_settings_problems(s: ControllerSettings) -> list[str]:
    """Return what is wrong with the PD baseline's own settings (kp, kd)."""
    problems: list[str] = []
    require_positive(problems, ("pd.kp", s.pd_kp), ("pd.kd", s.pd_kd))
    check_report_settings(s, problems)
    return problems


def pd_ilc_settings_problems(s: ControllerSettings) -> list[str]:
    """Return what is wrong with the PD + P-type learning baseline's settings."""
    problems: list[str] = []
    require_positive(problems, ("pd.kp", s.pd_kp), ("pd.kd", s.pd_kd),
                     ("pd_ilc.gain", s.pd_ilc_gain), ("projection.u_ilc_bound", s.u_ilc_bound))
    gain = np.asarray(s.pd_ilc_gain, dtype=float)
    require(problems, "pd_ilc.gain", gain, gain < 2.0,
            "< 2 (the learned share of the feedback; 1 takes it all over in one iteration)")
    check_report_settings(s, problems)
    return problems
