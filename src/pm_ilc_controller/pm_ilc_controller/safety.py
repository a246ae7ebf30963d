"""The controller's safety rules as pure code (no rclpy).

Input checks, the runtime-parameter check, the safety parameters, and the
counters and wording the controller reports.  The supervisor
(:mod:`pm_ilc_controller.supervisor`) applies them per sample;
they live here so that they are tested without ROS and read in one place.
The rules (docs/faults.md):

* a state sample is **rejected** (never reaches the law or the buffers, is not
  answered, is counted by rule and logged with its value) when its stamp is off
  the sample grid, repeats or goes backwards, its joint is not the rig's, it
  has no position/velocity, a value is not finite, or a value is outside the
  physical range of the sensor (``input.position_range`` /
  ``input.velocity_range``);
* a valid sample at or beyond a constraint (``|x1| >= k_s1``, ``|x2| >= k_s2``;
  length-only sensing: x2 the estimate the law was given, the velocity field is
  only checked as a reading by :func:`check_values`),
  at or beyond a barrier (``|e1| >= kb1``, ``|gamma2| >= kb2``), or whose
  command ``P0 + u`` is outside the valve's range **latches a fault**.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import isfinite
from typing import Any, Iterable, Mapping

from pm_description.interface import REFERENCE_LIVELINESS_LEASE, REFERENCE_TRAJECTORY
from pm_description.scenario import CONTROLLER_NODE, SCHEMA, Scenario, ScenarioError, \
    check_value

from .hold import HoldSettings, hold_parameters
from .preconditions import check_preconditions

__all__ = ["REJECTION_RULES", "FAULT_KINDS", "LATCHABLE_FAULTS", "CONTROLLER_CLOCK_MODES",
           "incompatible_reference_text", "SafetyLimits", "SafetyConfig", "safety_parameters",
           "RejectionCounter",
           "check_layout", "check_state", "check_values", "runtime_change", "RUNTIME_PARAMETERS",
           "describe_changes"]

#: Why a state sample is rejected: (rule, what it means).
REJECTION_RULES: tuple[tuple[str, str], ...] = (
    ("off_grid", "stamp not on the sample grid t0 + n dt"),
    ("stamp_repeated", "stamp equal to the last accepted sample's"),
    ("stamp_backwards", "stamp older than the last accepted sample's"),
    ("stamp_ahead", "stamp further ahead of the trial's time base than the plant's clock can "
                    "be (input.max_stamp_lead; lockstep: more than one sample after the last "
                    "accepted; a first sample or a jump at or past the trial's end)"),
    ("wrong_joint", "joint names are not the rig's one joint"),
    ("malformed", "bytes that are no JointState, or not one position and one velocity per "
                  "joint name"),
    ("non_finite", "position or velocity is NaN or infinite"),
    ("out_of_range", "position or velocity outside the sensor's physical range"),
)

#: What latches a fault: (kind, what it means).
FAULT_KINDS: tuple[tuple[str, str], ...] = (
    ("constraint", "a valid sample with |x1| >= k_s1 or |x2| >= k_s2"),
    ("barrier", "a sample at or beyond a barrier: |e1| >= kb1 or |gamma2| >= kb2"),
    ("valve_range", "a command P0 + u outside [valve.min_pressure, valve.max_pressure]"),
    ("plant", "the plant (simulator or driver) reported a fault (sim_status level ERROR)"),
    ("buffer_save", "a finished iteration's learning buffers could not be saved "
                    "(buffers.directory: a full disk, a read-only folder)"),
)


@dataclass(frozen=True)
class SafetyLimits:
    """The bounds a valid sample must respect (all > 0)."""

    position_range: float   # m: the sensor cannot read beyond this
    velocity_range: float   # m/s
    position_limit: float   # k_s1, m: a valid sample at or past it is a fault
    velocity_limit: float   # k_s2, m/s

    def __post_init__(self) -> None:
        for name in ("position_range", "velocity_range"):
            value = getattr(self, name)
            if not (isfinite(value) and value > 0.0):
                raise ScenarioError(f"input.{name} = {value!r} must be a finite value > 0")
        if not self.position_range > self.position_limit:
            raise ScenarioError(f"input.position_range = {self.position_range!r} m must exceed "
                                f"constraints.position_limit = {self.position_limit!r} m (a "
                                "reading past the constraint is a fault, not a bad sample)")
        if not self.velocity_range > self.velocity_limit:
            raise ScenarioError(f"input.velocity_range = {self.velocity_range!r} m/s must exceed "
                                f"constraints.velocity_limit = {self.velocity_limit!r} m/s")


def check_layout(names: Any, position: Any, velocity: Any, joint_names: list[str]
                 ) -> str | None:
    """Return the rule a sample's layout breaks (joint names, no values), or None."""
    if names != joint_names:
        return "wrong_joint"
    if len(position) != len(names) or len(velocity) != len(names):
        return "malformed"    # JointState: one position and one velocity per name
    return None


def check_state(names: Any, position: Any, velocity: Any, joint_names: list[str],
                limits: SafetyLimits) -> str | None:
    """Return the rejection rule a sample's content breaks, or None (stamps are checked apart).

    The common case -- a good sample -- costs one list compare and four float tests.
    """
    return (check_layout(names, position, velocity, joint_names)
            or check_values(position[0], velocity[0], limits))


def check_values(x1: float, x2: float, limits: SafetyLimits) -> str | None:
    """Return the value rule of :func:`check_state` that x1, x2 break, or None.

    For a sample whose joint and layout are already known good (the fast decoder's).
    """
    if not (isfinite(x1) and isfinite(x2)):
        return "non_finite"
    if abs(x1) > limits.position_range or abs(x2) > limits.velocity_range:
        return "out_of_range"
    return None


#: The fault kinds a parameter ``faults.<kind>`` can switch off (a plant's fault and a failed
#: buffer save always latch).
LATCHABLE_FAULTS: tuple[tuple[str, str], ...] = tuple(
    (kind, meaning) for kind, meaning in FAULT_KINDS if kind not in ("plant", "buffer_save"))

#: The controller's ``clock_mode`` values: in lockstep the simulated plant waits for every
#: answer, so nothing on the wall clock (the watchdog, the reference's liveliness) commands.
CONTROLLER_CLOCK_MODES = ("realtime", "lockstep")


def safety_parameters(scenario: Scenario) -> tuple[tuple[str, Any, str], ...]:
    """Return the controller's safety parameters as (name, default, description).

    The node declares each (its own parameters, not the scenario's) and passes
    the values to :meth:`SafetyConfig.from_values`.
    """
    return (
        ("watchdog.timeout", 0.1,
         "no valid state for this long -> the safe pressure until valid samples return; "
         "also the liveliness lease asked of pm_reference (its liveliness.lease, default "
         f"{REFERENCE_LIVELINESS_LEASE:g} s, must not be longer) [s]"),
        ("watchdog.safe_pressure", float(scenario.nominal_pressure),
         "absolute pressure commanded by the watchdog and in a latched fault (default P0) "
         "[Pa]"),
        ("input.position_range", 0.1,
         "|x1| beyond this is not a reading of the rig: rejected [m]"),
        ("input.velocity_range", 2.0,
         "|x2| beyond this is not a reading of the rig: rejected [m/s]"),
        ("input.max_stamp_lead", 0.5,
         "realtime: a sample whose stamp leads the last accepted one by more than the "
         "monotonic time elapsed since plus this is rejected (stamp_ahead), so a stamp from "
         "the future cannot lock the real stream out [s]"),
        ("clock_mode", "realtime",
         "the plant's clock: realtime (the watchdog and the reference's liveliness command "
         "the safe pressure) or lockstep (a simulator that waits for every answer: nothing on "
         "the wall clock commands, each sample must be the next one; one of: "
         + ", ".join(CONTROLLER_CLOCK_MODES) + ")"),
    ) + tuple((f"faults.{kind}", True, f"latch a fault on: {meaning}")
              for kind, meaning in LATCHABLE_FAULTS) + hold_parameters()


@dataclass(frozen=True)
class SafetyConfig:
    """The supervisor's safety settings, checked (from the node's parameters)."""

    watchdog_timeout_s: float
    safe_pressure: float                      # Pa, absolute
    limits: SafetyLimits
    valve_range: tuple[float, float]          # Pa, absolute
    fault_on: Mapping[str, bool]              # kind of LATCHABLE_FAULTS -> latch it
    hold: HoldSettings = HoldSettings()       # what answers samples in a latched fault
    max_stamp_lead_s: float = 0.5             # realtime: the stamp_ahead bound
    lockstep: bool = False                    # clock_mode == "lockstep"

    @property
    def watchdog_timeout_ns(self) -> int:
        return int(round(self.watchdog_timeout_s * 1e9))

    @classmethod
    def from_values(cls, scenario: Scenario, values: Mapping[str, Any]) -> SafetyConfig:
        """Return the config of the values of :func:`safety_parameters`, or ScenarioError."""
        timeout = float(values["watchdog.timeout"])
        if not (timeout > 0.0 and timeout < float("inf")):
            raise ScenarioError(f"watchdog.timeout = {timeout!r} s must be a finite time > 0")
        valve = scenario.valve()
        safe = float(values["watchdog.safe_pressure"])
        if not valve.min_pressure <= safe <= valve.max_pressure:
            raise ScenarioError(f"watchdog.safe_pressure = {safe!r} Pa must be within the valve "
                                f"range [{valve.min_pressure:g}, {valve.max_pressure:g}] Pa")
        limits = SafetyLimits(float(values["input.position_range"]),
                              float(values["input.velocity_range"]),
                              scenario.position_limit, scenario.velocity_limit)
        hold = HoldSettings(*(values.get(name, default) for name, default, _ in hold_parameters()))
        lead = float(values["input.max_stamp_lead"])
        if not (lead > 0.0 and isfinite(lead)):
            raise ScenarioError(f"input.max_stamp_lead = {lead!r} s must be a finite time > 0")
        clock_mode = str(values["clock_mode"])
        if clock_mode not in CONTROLLER_CLOCK_MODES:
            raise ScenarioError(f"clock_mode = {clock_mode!r} must be one of "
                                + ", ".join(CONTROLLER_CLOCK_MODES))
        return cls(timeout, safe, limits, (valve.min_pressure, valve.max_pressure),
                   {kind: bool(values[f"faults.{kind}"]) for kind, _ in LATCHABLE_FAULTS},
                   hold=hold, max_stamp_lead_s=lead, lockstep=clock_mode == "lockstep")


@dataclass
class RejectionCounter:
    """Counts per rule; says when a rejection is worth a log line (first, then 1/s)."""

    log_period_ns: int = 1_000_000_000
    counts: dict[str, int] = field(default_factory=lambda: {r: 0 for r, _ in REJECTION_RULES})
    _logged_ns: dict[str, int] = field(default_factory=dict)

    def add(self, rule: str, now_ns: int) -> bool:
        """Count one rejection; return True if it should be logged now."""
        self.counts[rule] += 1
        last = self._logged_ns.get(rule)
        if last is None or now_ns - last >= self.log_period_ns:
            self._logged_ns[rule] = now_ns
            return True
        return False

    @property
    def total(self) -> int:
        """Return the rejections of every rule."""
        return sum(self.counts.values())


#: Controller parameters that may change during a trial (gains and bounds of the law).
RUNTIME_PARAMETERS: frozenset[str] = frozenset(
    s.name for s in SCHEMA if s.section == CONTROLLER_NODE and s.name != "controller.law")


def runtime_change(scenario: Scenario, changes: Mapping[str, Any], reference: Any,
                   sample_period: float) -> Scenario:
    """Return the scenario with ``changes`` (name -> value) applied, or raise ScenarioError.

    Only the law's gains and bounds (the ``pm_ilc_controller`` section, but not
    ``controller.law``) may change while a trial runs; the new settings must
    pass :func:`~pm_ilc_controller.preconditions.check_preconditions` (Remark 2, the
    barrier clamp, ...) against the trial's reference when it is known.
    """
    values = dict(scenario.values)
    by_name = {s.name: s for s in SCHEMA if s.section == CONTROLLER_NODE}
    for name, value in changes.items():
        if name not in RUNTIME_PARAMETERS:
            raise ScenarioError(f"{name} cannot change while the node runs (only the law's "
                                f"gains and bounds can: {', '.join(sorted(RUNTIME_PARAMETERS))}); "
                                "restart the trial to change it")
        spec = by_name[name]
        if spec.type_name == "double_array" and not isinstance(value, list):
            value = [float(v) for v in value]
        values[(spec.section, name)] = check_value(spec, value, "")
    changed = Scenario(values, scenario.source_text, scenario.source_path)
    check_preconditions(changed.controller(),
                        reference if reference is not None else changed.reference(),
                        changed.position_limit, changed.velocity_limit,
                        sample_period=sample_period)
    return changed


def describe_changes(changes: Iterable[tuple[str, Any]]) -> str:
    """Return ``name = value, ...`` for a log line or a refusal."""
    return ", ".join(f"{name} = {value!r}" for name, value in changes)


def incompatible_reference_text(policy: object, safety: SafetyConfig) -> str:
    """Return the error line for a ``reference_trajectory`` publisher of incompatible QoS."""
    return (f"{REFERENCE_TRAJECTORY.name}: the publisher's QoS is incompatible (policy "
            f"{policy}); most likely pm_reference's liveliness.lease is longer than this "
            f"node's watchdog.timeout = {safety.watchdog_timeout_s:g} s: set it to at most the "
            "watchdog deadline")
