"""Scenario files: one ROS 2 parameters YAML for the nodes and the offline run.

A scenario is an ordinary ``--params-file`` YAML::

    /**:                       # shared by every node
      ros__parameters:
        scenario_name: paper_case1
        sample_rate: 1000.0
        constraints: {position_limit: 0.02, velocity_limit: 0.15}
        trajectory: {kind: sinusoid, amplitude: 0.015, period: 1.0, ...}
    pm_sim:
      ros__parameters:
        plant: {model: benchmark, benchmark: {a: 0.5e-4, ...}, ...}
    pm_ilc_controller:
      ros__parameters:
        gains: {p: 100.0, q: 100.0, k1: 10.0, k2: 50.0}
        bounds: {kb1: 0.0048, kb2: 0.006}
        ...

Nested maps are ROS 2 dotted parameter names (``gains.p``).  :data:`SCHEMA`
lists every parameter once -- name, section, type, default, unit and
description -- and is what the nodes declare with descriptors and what
:func:`load_scenario` checks a file against.  Units are SI (REP 103) except
``u`` and pressure bounds of the law, which are kPa (see :mod:`.plant`).

Floats must be written as floats (``100.0``, not ``100``): ROS 2 types a
parameter by its first value and refuses an integer for a double parameter,
so the loader refuses it here too, with the parameter named.
"""

from __future__ import annotations

import difflib
import math
import re
import sys
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

from .plant import (BenchmarkParameters, BenchmarkPlant, Friction, PhysicalParameters,
                    PhysicalPlant, SensorNoise, Valve)
from .trajectory import PeriodicReference, TrajectoryError, from_file, plan_lead_in, sinusoid

__all__ = ["ScenarioError", "ParamSpec", "SCHEMA", "parse_overrides", "SHARED", "SIM_NODE",
           "REFERENCE_NODE", "CONTROLLER_NODE", "ControllerSettings", "Scenario", "load_scenario",
           "parse_scenario", "specs_for", "paper_scenario_path", "PAPER_CASES", "LAWS"]

SHARED = "/**"
SIM_NODE = "pm_sim"
REFERENCE_NODE = "pm_reference"
CONTROLLER_NODE = "pm_ilc_controller"
SECTIONS = (SHARED, SIM_NODE, REFERENCE_NODE, CONTROLLER_NODE)

PAPER_CASES = ("paper_case1", "paper_case2")

#: The control laws the controller runs (``controller.law``): the paper's BLF-ILC
#: (the default) and three baselines to compare against it
#: (:mod:`pm_ilc_controller.baselines`).
LAWS = ("blf_ilc", "p_ilc", "pd", "pd_ilc")


class ScenarioError(ValueError):
    """A scenario file or value that is malformed or breaks a precondition."""


@dataclass(frozen=True)
class ParamSpec:
    section: str
    name: str
    default: Any
    unit: str
    description: str
    choices: tuple[str, ...] = ()

    @property
    def type_name(self) -> str:
        return _type_name(self.default)


def _type_name(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "double"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list) and all(isinstance(v, float) for v in value):
        return "double_array"
    raise TypeError(f"unsupported parameter default {value!r}")


@dataclass(frozen=True)
class ControllerSettings:
    """Gains and bounds of the BLF-ILC law (4)-(6), Section V defaults.

    ``g_min``, ``alpha``, ``beta``, ``u_ilc_bound`` and ``theta_bound`` are not
    given numerically in the paper (docs/paper_decisions.md, decision 4); the shipped values
    are derived from the benchmark model, see ``README.md`` ("Bounds the paper
    leaves open") and :func:`pm_ilc_controller.preconditions.suggest_bounds`.

    ``law`` selects the controller (:data:`LAWS`; the paper's ``blf_ilc`` by
    default).  The baselines' own gains are ``p_ilc_gain`` (P-type ILC),
    ``pd_kp``, ``pd_kd`` (PD feedback) and ``pd_ilc_gain`` (PD + P-type
    learning); their defaults are derived from the benchmark model in
    :mod:`pm_ilc_controller.baselines`.  The baselines
    also use ``u_ilc_bound`` (P-type projection) and ``k1``, ``kb1``, ``kb2``,
    ``barrier_clamp_ratio`` to *report* sigma, gamma2 and the barrier margins
    exactly as the BLF law computes them (not to enforce anything).

    ``q_filter_cutoff_hz``, ``q_filter_order`` and ``forgetting`` (``learning.*``)
    low-pass and shrink the learned input between iterations
    (:mod:`pm_ilc_controller.learning_filter`, docs/learning.md); off by default,
    as in the paper.  ``initial_input`` is u_ilc_0
    (:func:`pm_ilc_controller.preconditions.initial_learned_input`; zero, the paper's).
    """

    p: float = 100.0
    q: float = 100.0
    k1: float = 10.0
    k2: float = 50.0
    kb1: float = 0.0048
    kb2: float = 0.006
    g_min: float = 0.0498
    alpha: float = 0.0061
    beta: float = 0.0
    u_ilc_bound: float = 30.0
    theta_bound: tuple[float, float] = (10.0, 1.0)
    switching: str = "sign"
    boundary_layer_width: float = 0.0006
    barrier_clamp_ratio: float = 0.97
    law: str = "blf_ilc"
    p_ilc_gain: float = 14.0
    pd_kp: float = 1.97e6
    pd_kd: float = 1.26e4
    pd_ilc_gain: float = 0.5
    q_filter_cutoff_hz: float = 0.0
    q_filter_order: int = 2
    forgetting: float = 0.0
    initial_input: str = "zero"
    estimator: str = "none"
    estimator_sensing: str = "length_velocity"
    estimator_position_std: float = 0.0
    estimator_velocity_std: float = 0.0
    estimator_process_std: float = 0.015
    estimator_stiffness: float = 4.01
    estimator_damping: float = 0.705
    estimator_input_gain: tuple[float, float, float] = (0.5e-4, 0.6e-2, 0.05)
    #: not a parameter: ``1 / sample_rate`` of the scenario (the estimator's model step)
    sample_period: float = 0.001


CONTROLLER_PARAMETERS: tuple[tuple[str, str, str, str], ...] = (
    # (parameter name, ControllerSettings field, unit, description)
    ("gains.p", "p", "kPa s/m", "ILC gain p of the input learning law (5)"),
    ("gains.q", "q", "1/s", "ILC gain q of the parameter learning law (6)"),
    ("gains.k1", "k1", "1/s", "kappa_1 of the stabilizing function sigma"),
    ("gains.k2", "k2", "1/s", "kappa_2 of the robust part (4)"),
    ("bounds.kb1", "kb1", "m", "barrier k_b1 on e1 (tangent BLF (8))"),
    ("bounds.kb2", "kb2", "m/s", "barrier k_b2 on gamma2 (tangent BLF (8))"),
    ("robust.g_min", "g_min", "m/(s^2 kPa)", "lower bound g_min of g(x) (Property 2)"),
    ("robust.alpha", "alpha", "m/(s^2 kPa) per unit ||e||",
     "Lipschitz bound alpha of g (Assumption 1)"),
    ("robust.beta", "beta", "1/s^2 per unit ||e||", "Lipschitz bound beta of d (Assumption 1)"),
    ("projection.u_ilc_bound", "u_ilc_bound", "kPa", "projection bound u_bar of (5)"),
    ("projection.theta_bound", "theta_bound", "[1/s^2, 1/s]",
     "projection bounds theta_bar = [stiffness, damping] of (6)"),
    ("robust.switching", "switching", "", "sgn() of (4): 'sign' (paper) or 'boundary_layer'"),
    ("robust.boundary_layer_width", "boundary_layer_width", "m/s",
     "width delta of sat(gamma2/delta) when robust.switching = boundary_layer"),
    ("barrier.clamp_ratio", "barrier_clamp_ratio", "",
     "|e1|/kb1 and |gamma2|/kb2 are clamped to this ratio inside the barrier terms "
     "so a sample at or past a barrier never divides by ~0 (docs/paper_decisions.md, decision 8)"),
    ("controller.law", "law", "",
     "control law: blf_ilc (the paper's BLF-ILC (4)-(6), default), p_ilc (baseline: P-type "
     "Arimoto ILC, no feedback), pd (baseline: fixed-gain PD feedback, no learning) or pd_ilc "
     "(baseline: the PD plus P-type learning of its effort)"),
    ("p_ilc.gain", "p_ilc_gain", "kPa s/m",
     "learning gain L of the P-type ILC u_i(k) = proj(u_{i-1}(k)) - L e2_{i-1}(k+1); "
     "converges at every frequency for 0 < L < 2 B/g (benchmark: 24.8), fastest at L = B/g"),
    ("pd.kp", "pd_kp", "kPa/m", "proportional gain of the PD baseline u = -(kp e1 + kd e2)"),
    ("pd.kd", "pd_kd", "kPa s/m", "derivative gain of the PD baseline u = -(kp e1 + kd e2)"),
    ("pd_ilc.gain", "pd_ilc_gain", "",
     "share gamma of the PD feedback that the PD + P-type learning baseline learns per "
     "iteration: u_ilc_i(k) = proj(u_ilc_(i-1)(k)) + gamma u_fb_(i-1)(k+1); in (0, 2)"),
    ("learning.q_filter_cutoff_hz", "q_filter_cutoff_hz", "Hz",
     "Q-filter: cutoff of the zero-phase (forward-backward, circular) Butterworth low-pass "
     "applied to the learned input u_ilc at every iteration boundary; 0 = off (the paper's "
     "law (5)); docs/learning.md"),
    ("learning.q_filter_order", "q_filter_order", "",
     "Q-filter: Butterworth order n (run forward and backward: |H|^2, zero phase)"),
    ("learning.forgetting", "forgetting", "",
     "forgetting factor lambda in [0, 1): the next iteration learns from (1 - lambda) Q[u_ilc]; "
     "0 = off (the paper's law (5))"),
    ("learning.initial_input", "initial_input", "",
     "u_ilc_0, what iteration 1 learns from when no saved buffers are resumed: zero (the "
     "paper), nominal_model (the desired input of the plant model linearised at P0: the "
     "normalized model (2) with constant coefficients) or plant_model (the desired input of "
     "the scenario's plant model itself)"),
    ("estimator.kind", "estimator", "",
     "state the law is given: none (the samples as measured, the paper's exact states) or "
     "kalman (a steady-state Kalman filter on the model (2), docs/estimation.md)"),
    ("estimator.sensing", "estimator_sensing", "",
     "what the filter reads: length_velocity (x1 and x2 samples) or length (x1 only; the "
     "velocity field of joint_states is ignored)"),
    ("estimator.position_std", "estimator_position_std", "m",
     "std of the length sensor's noise as the controller assumes it (0: exact); the filter's "
     "R and the noise precondition use it"),
    ("estimator.velocity_std", "estimator_velocity_std", "m/s",
     "std of the velocity sensor's noise as the controller assumes it (0: exact)"),
    ("estimator.process_std", "estimator_process_std", "m/s^2",
     "std of the model's acceleration error held over a sample (the filter's Q)"),
    ("estimator.model.stiffness", "estimator_stiffness", "1/s^2",
     "nominal K of the filter's model (2) (benchmark: K above 330 kPa, where P0 lies)"),
    ("estimator.model.damping", "estimator_damping", "1/s",
     "nominal B of the filter's model (2) (benchmark: mean of inflation and deflation)"),
    ("estimator.model.input_gain", "estimator_input_gain", "[m/(s kPa), 1/(s^2 kPa), m/(s^2 kPa)]",
     "[a, b, c] of the filter's model (2): g(x) = a x2 + b x1 + c"),
)

#: String parameters of the controller with a fixed set of values.
_CONTROLLER_CHOICES = {"switching": ("sign", "boundary_layer"), "law": LAWS,
                       "estimator": ("none", "kalman"),
                       "estimator_sensing": ("length_velocity", "length"),
                       "initial_input": ("zero", "nominal_model", "plant_model")}

_BENCHMARK_UNITS = {"variation_frequency": "Hz", "nominal_pressure_kpa": "kPa",
                    "stiffness_switch_pressure_kpa": "kPa"}
_PHYSICAL_UNITS = {"stiffness_switch_pressure": "Pa", "load_weight": "N", "gravity": "m/s^2",
                   "nominal_pressure": "Pa"}


#: Plant fields set from the shared ``nominal_pressure`` parameter, not per plant.
_SHARED_PLANT_FIELDS = ("nominal_pressure_kpa", "nominal_pressure")


def _build_schema() -> tuple[ParamSpec, ...]:
    specs: list[ParamSpec] = [
        ParamSpec(SHARED, "scenario_name", "unnamed", "", "name of the scenario"),
        ParamSpec(SHARED, "sample_rate", 1000.0, "Hz", "control and simulation sample rate"),
        ParamSpec(SHARED, "nominal_pressure", 338536.0, "Pa",
                  "P0: the operating pressure; u = P - P0 (Section V: 338.536 kPa)"),
        ParamSpec(SHARED, "valve.min_pressure", 0.0, "Pa",
                  "lowest absolute pressure the valve can apply (commands below are clipped)"),
        ParamSpec(SHARED, "valve.max_pressure", 800000.0, "Pa",
                  "highest absolute pressure the valve can apply (its supply; commands above "
                  "are clipped)"),
        ParamSpec(SHARED, "constraints.position_limit", 0.02, "m", "k_s1: |x1| < k_s1"),
        ParamSpec(SHARED, "constraints.velocity_limit", 0.15, "m/s", "k_s2: |x2| < k_s2"),
        ParamSpec(SHARED, "trajectory.kind", "sinusoid", "", "reference kind",
                  choices=("sinusoid", "file")),
        ParamSpec(SHARED, "trajectory.amplitude", 0.015, "m", "sinusoid amplitude A"),
        ParamSpec(SHARED, "trajectory.offset", 0.0, "m", "sinusoid offset"),
        ParamSpec(SHARED, "trajectory.period", 1.0, "s", "iteration period T"),
        ParamSpec(SHARED, "trajectory.file", "", "",
                  "CSV t,x1r,x2r,x2r_dot (k = 0..N) when trajectory.kind = file; relative "
                  "paths are relative to the scenario file"),
        ParamSpec(SHARED, "alignment.lead_in_duration", 1.0, "s",
                  "duration of the lead-in onto the orbit when the plant does not start on it"),
        ParamSpec(SHARED, "alignment.dwell", 0.75, "s",
                  "a plant at rest first dwells this long where it is before the lead-in "
                  "moves (room for a realtime controller's take-over delay)"),
        ParamSpec(SHARED, "alignment.position_tolerance", 1e-6, "m",
                  "a first state within this of x1r(0) (and velocity_tolerance of x2r(0)) "
                  "counts as on the orbit: no lead-in"),
        ParamSpec(SHARED, "alignment.velocity_tolerance", 1e-5, "m/s",
                  "see alignment.position_tolerance"),
        ParamSpec(SIM_NODE, "plant.model", "benchmark", "", "plant model",
                  choices=("benchmark", "physical")),
        ParamSpec(SIM_NODE, "plant.substeps", 1, "", "RK4 steps per sample period"),
        ParamSpec(SIM_NODE, "plant.friction.coulomb", 0.0, "m/s^2", "friction d: Coulomb level"),
        ParamSpec(SIM_NODE, "plant.friction.viscous", 0.0, "1/s", "friction d: viscous slope"),
        ParamSpec(SIM_NODE, "plant.friction.velocity_scale", 0.01, "m/s",
                  "friction d: tanh velocity scale"),
        ParamSpec(SIM_NODE, "plant.noise.position_std", 0.0, "m", "sensor noise on x1 (std)"),
        ParamSpec(SIM_NODE, "plant.noise.velocity_std", 0.0, "m/s", "sensor noise on x2 (std)"),
        ParamSpec(SIM_NODE, "plant.noise.seed", 0, "", "sensor noise RNG seed"),
        ParamSpec(SIM_NODE, "initial_state.mode", "on_orbit", "",
                  "on_orbit: x(0) = x_r(0) (the paper's initial condition); rest: x = 0 at "
                  "rest, with a lead-in; explicit: initial_state.position/velocity",
                  choices=("on_orbit", "rest", "explicit")),
        ParamSpec(SIM_NODE, "initial_state.position", 0.0, "m", "x1(0) when mode = explicit"),
        ParamSpec(SIM_NODE, "initial_state.velocity", 0.0, "m/s", "x2(0) when mode = explicit"),
    ]
    for f in fields(BenchmarkParameters):
        if f.name in _SHARED_PLANT_FIELDS:
            continue
        specs.append(ParamSpec(SIM_NODE, f"plant.benchmark.{f.name}", float(f.default),
                               _BENCHMARK_UNITS.get(f.name, "SI"),
                               f"normalized model (2) / Fig. 2: {f.name}"))
    for f in fields(PhysicalParameters):
        if f.name in _SHARED_PLANT_FIELDS:
            continue
        specs.append(ParamSpec(SIM_NODE, f"plant.physical.{f.name}", float(f.default),
                               _PHYSICAL_UNITS.get(f.name, "SI"),
                               f"three-element model (1) / Section V: {f.name}"))
    defaults = ControllerSettings()
    for name, attr, unit, desc in CONTROLLER_PARAMETERS:
        value = getattr(defaults, attr)
        if isinstance(value, tuple):
            value = [float(v) for v in value]
        choices = _CONTROLLER_CHOICES.get(attr, ())
        specs.append(ParamSpec(CONTROLLER_NODE, name, value, unit, desc, choices=choices))
    return tuple(specs)


SCHEMA: tuple[ParamSpec, ...] = _build_schema()
_BY_KEY: dict[tuple[str, str], ParamSpec] = {(s.section, s.name): s for s in SCHEMA}


def specs_for(node_name: str) -> list[ParamSpec]:
    """Return the parameters a node declares: the shared ones and its own section's."""
    return [s for s in SCHEMA if s.section in (SHARED, node_name)]


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value


def check_value(spec: ParamSpec, value: Any, where: str) -> Any:
    expected = spec.type_name
    if expected == "double":
        if isinstance(value, bool) or not isinstance(value, float):
            hint = f" (write {float(value)!r}: ROS 2 reads {value!r} as an integer)" \
                if isinstance(value, int) and not isinstance(value, bool) else ""
            raise ScenarioError(f"{where}{spec.name} = {value!r} must be a double{hint}")
        if not math.isfinite(value):
            raise ScenarioError(f"{where}{spec.name} = {value!r} must be finite")
    elif expected == "integer":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}{spec.name} = {value!r} must be an integer")
    elif expected == "string":
        if not isinstance(value, str):
            raise ScenarioError(f"{where}{spec.name} = {value!r} must be a string")
        if spec.choices and value not in spec.choices:
            raise ScenarioError(
                f"{where}{spec.name} = {value!r} must be one of {', '.join(spec.choices)}")
    elif expected == "double_array":
        if (not isinstance(value, list) or len(value) != len(spec.default)
                or not all(isinstance(v, float) and math.isfinite(v) for v in value)):
            raise ScenarioError(f"{where}{spec.name} = {value!r} must be a list of "
                                f"{len(spec.default)} finite doubles")
    elif expected == "bool" and not isinstance(value, bool):
        raise ScenarioError(f"{where}{spec.name} = {value!r} must be true or false")
    return value


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario: every parameter of :data:`SCHEMA` with its value."""

    values: Mapping[tuple[str, str], Any]
    source_text: str = ""
    source_path: Path | None = None

    def get(self, name: str, section: str | None = None) -> Any:
        if section is None:
            matches = [k for k in self.values if k[1] == name]
            if len(matches) != 1:
                raise KeyError(name)
            return self.values[matches[0]]
        return self.values[(section, name)]

    @property
    def name(self) -> str:
        return str(self.get("scenario_name"))

    @property
    def sample_rate(self) -> float:
        return float(self.get("sample_rate"))

    @property
    def dt(self) -> float:
        return 1.0 / self.sample_rate

    @property
    def nominal_pressure(self) -> float:
        """P0 in Pa."""
        p0 = float(self.get("nominal_pressure"))
        if not p0 > 0.0:
            raise ScenarioError(f"nominal_pressure = {p0!r} Pa must be > 0")
        return p0

    def valve(self) -> Valve:
        """Return the valve model: command range and the Pa encoding of the interface."""
        try:
            return Valve(self.nominal_pressure, float(self.get("valve.min_pressure")),
                         float(self.get("valve.max_pressure")))
        except ValueError as exc:
            raise ScenarioError(f"valve.min_pressure / valve.max_pressure: {exc}") from None

    @property
    def position_limit(self) -> float:
        return float(self.get("constraints.position_limit"))

    @property
    def velocity_limit(self) -> float:
        return float(self.get("constraints.velocity_limit"))

    def reference(self) -> PeriodicReference:
        """Return the periodic reference, checked against Property 1 and the constraints."""
        kind = self.get("trajectory.kind")
        if kind == "sinusoid":
            ref = sinusoid(float(self.get("trajectory.amplitude")),
                           float(self.get("trajectory.period")), self.sample_rate,
                           float(self.get("trajectory.offset")))
        else:
            file_name = str(self.get("trajectory.file"))
            if not file_name:
                raise ScenarioError("trajectory.kind = 'file' needs trajectory.file")
            path = Path(file_name)
            if not path.is_absolute() and self.source_path is not None:
                path = self.source_path.parent / path
            ref = from_file(path, self.sample_rate)
        ref.check(self.position_limit, self.velocity_limit)
        return ref

    def plant(self) -> BenchmarkPlant | PhysicalPlant:
        friction = Friction(
            coulomb=float(self.get("plant.friction.coulomb")),
            viscous=float(self.get("plant.friction.viscous")),
            velocity_scale=float(self.get("plant.friction.velocity_scale")))
        if not friction.velocity_scale > 0.0:
            raise ScenarioError(f"plant.friction.velocity_scale = {friction.velocity_scale!r} "
                                "must be > 0")
        if self.get("plant.model") == "benchmark":
            params = BenchmarkParameters(
                nominal_pressure_kpa=self.nominal_pressure / 1000.0,
                **{f.name: float(self.get(f"plant.benchmark.{f.name}"))
                   for f in fields(BenchmarkParameters) if f.name not in _SHARED_PLANT_FIELDS})
            return BenchmarkPlant(params, friction)
        phys = PhysicalParameters(
            nominal_pressure=self.nominal_pressure,
            **{f.name: float(self.get(f"plant.physical.{f.name}"))
               for f in fields(PhysicalParameters) if f.name not in _SHARED_PLANT_FIELDS})
        return PhysicalPlant(phys, friction)

    def noise(self) -> SensorNoise:
        noise = SensorNoise(float(self.get("plant.noise.position_std")),
                            float(self.get("plant.noise.velocity_std")),
                            int(self.get("plant.noise.seed")))
        for name, v in (("position_std", noise.position_std), ("velocity_std", noise.velocity_std)):
            if v < 0.0:
                raise ScenarioError(f"plant.noise.{name} = {v!r} must be >= 0")
        return noise

    @property
    def substeps(self) -> int:
        n = int(self.get("plant.substeps"))
        if n < 1:
            raise ScenarioError(f"plant.substeps = {n} must be >= 1")
        return n

    def initial_state(self, reference: PeriodicReference | None = None) -> tuple[float, float]:
        """x(0) of the plant: the paper's ``x(0) = x_r(0)`` by default."""
        mode = self.get("initial_state.mode")
        if mode == "on_orbit":
            ref = reference if reference is not None else self.reference()
            return float(ref.x1[0]), float(ref.x2[0])
        if mode == "rest":
            return 0.0, 0.0
        return float(self.get("initial_state.position")), float(self.get("initial_state.velocity"))

    def lead_in(self, reference: PeriodicReference | None = None) -> PeriodicReference | None:
        """Return the lead-in from the initial state onto the orbit (None when it starts on it)."""
        ref = reference if reference is not None else self.reference()
        x1, x2 = self.initial_state(ref)
        try:
            path = plan_lead_in(ref, x1, x2, float(self.get("alignment.lead_in_duration")),
                                self.sample_rate,
                                float(self.get("alignment.position_tolerance")),
                                float(self.get("alignment.velocity_tolerance")),
                                float(self.get("alignment.dwell")))
        except TrajectoryError as exc:
            raise ScenarioError(str(exc)) from None
        if path is not None:
            path.check(self.position_limit, self.velocity_limit, periodic=False)
        return path

    def controller(self) -> ControllerSettings:
        kwargs: dict[str, Any] = {}
        for name, attr, _unit, _desc in CONTROLLER_PARAMETERS:
            value = self.get(name, CONTROLLER_NODE)
            kwargs[attr] = tuple(value) if isinstance(value, list) else value
        return ControllerSettings(sample_period=self.dt, **kwargs)

    def with_values(self, **overrides: Any) -> Scenario:
        """Return a copy with parameters replaced.

        The overrides are keyed by dotted name, written with ``__`` (``gains__p`` for ``gains.p``).
        """
        values = dict(self.values)
        for key, value in overrides.items():
            name = key.replace("__", ".")
            matches = [k for k in values if k[1] == name]
            if len(matches) != 1:
                raise ScenarioError(f"unknown parameter {name!r}")
            spec = _BY_KEY[matches[0]]
            values[matches[0]] = check_value(spec, value, "override ")
        return replace(self, values=values)

    def to_yaml(self) -> str:
        """Return the full scenario, every parameter explicit, as a params-file YAML."""
        doc: dict[str, Any] = {}
        for (section, name), value in self.values.items():
            node = doc.setdefault(section, {"ros__parameters": {}})["ros__parameters"]
            parts = name.split(".")
            for part in parts[:-1]:
                node = node.setdefault(part, {})
            node[parts[-1]] = list(value) if isinstance(value, tuple) else value
        return yaml.safe_dump(doc, sort_keys=False, default_flow_style=False)


class _RosParamsLoader(yaml.SafeLoader):
    """PyYAML's safe loader, but reading floats as ROS 2's rcl_yaml_param_parser does.

    YAML 1.1 (PyYAML) reads ``1e-6`` and ``1.0e3`` as strings; rcl reads them as
    doubles (strtol, then strtod).  Ints stay ints, as in rcl.
    """


_RosParamsLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
                |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                |[-+]?\.(?:inf|Inf|INF)
                |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def parse_scenario(text: str, source_path: Path | None = None,
                   extra_sections: Iterable[str] = ()) -> Scenario:
    """Parse and type-check a scenario YAML; unknown names are refused."""
    where = f"{source_path}: " if source_path else ""
    try:
        doc = yaml.load(text, Loader=_RosParamsLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ScenarioError(f"{where}not valid YAML: {exc}") from None
    if not isinstance(doc, Mapping):
        raise ScenarioError(f"{where}a scenario is a map of node sections ({', '.join(SECTIONS)})")
    allowed = set(SECTIONS) | set(extra_sections)
    values: dict[tuple[str, str], Any] = {(s.section, s.name): s.default for s in SCHEMA}
    for section, body in doc.items():
        if section not in allowed:
            hint = difflib.get_close_matches(str(section), sorted(allowed), n=1)
            raise ScenarioError(f"{where}unknown section {section!r}"
                                + (f" (did you mean {hint[0]!r}?)" if hint else "")
                                + f"; sections are {', '.join(sorted(allowed))}")
        if section not in SECTIONS:
            continue
        if not isinstance(body, Mapping) or set(body) != {"ros__parameters"}:
            raise ScenarioError(f"{where}section {section!r} must hold exactly 'ros__parameters'")
        flat: dict[str, Any] = {}
        _flatten("", body["ros__parameters"] or {}, flat)
        for name, value in flat.items():
            spec = _BY_KEY.get((section, name))
            if spec is None:
                known = [s.name for s in SCHEMA if s.section == section]
                elsewhere = [s.section for s in SCHEMA if s.name == name]
                hint = (f" (it belongs in section {elsewhere[0]!r})" if elsewhere else "")
                if not hint:
                    close = difflib.get_close_matches(name, known, n=1)
                    hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ScenarioError(f"{where}unknown parameter {name!r} in section "
                                    f"{section!r}{hint}")
            values[(section, name)] = check_value(spec, value, f"{where}{section}: ")
    return Scenario(values, source_text=text, source_path=source_path)


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``NAME=VALUE`` command-line overrides, as :meth:`Scenario.with_values` keywords.

    Values are read as the scenario file reads them (``100.0`` a double,
    ``rest`` a string); the parameter and its type are checked by
    :meth:`Scenario.with_values`.
    """
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r} must be NAME=VALUE, e.g. --set gains.p=50.0")
        name, text = item.split("=", 1)
        out[name.strip().replace(".", "__")] = yaml.load(  # noqa: S506 - a SafeLoader subclass
            text, Loader=_RosParamsLoader)
    return out


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario file (see the module docstring for the format)."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file '{path}' does not exist")
    return parse_scenario(path.read_text(), source_path=path.resolve(),
                          extra_sections=("pm_recorder", "pm_bringup"))


def paper_scenario_path(case: str) -> Path:
    """Path of a shipped scenario (``paper_case1``, ``paper_case2``, ``physical``)."""
    here = Path(__file__).resolve().parent
    candidates = [here.parent / "config" / f"{case}.yaml",  # source tree, editable install
                  Path(sys.prefix) / "share" / "pm_description" / "config" / f"{case}.yaml"]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(Path(get_package_share_directory("pm_description")) / "config"
                          / f"{case}.yaml")
    except Exception:  # noqa: BLE001 - not in a ROS environment; fall back to the source tree
        pass
    for c in candidates:
        if c.is_file():
            return c
    raise ScenarioError(f"no shipped scenario {case!r}; looked in "
                        + ", ".join(str(c) for c in candidates))
