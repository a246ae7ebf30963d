"""The controller's supervisor: everything between a decoded state sample and its command.

Pure (no rclpy, no message classes).  :class:`ControllerSupervisor` owns the
law (:func:`~pm_ilc_controller.baselines.make_law`: the BLF-ILC law (4)-(6) or a
baseline) and what is around it; the node
(:mod:`pm_ilc_controller.controller_node`) only decodes bytes, calls it and
publishes what it returns.  Its inputs are plain numbers -- a state sample's
stamp and values, the decoded reference, the plant's status, the current time
(integer ns of a monotonic clock: the supervisor reads no clock) -- and its
outputs plain data: the absolute pressure answering a sample, the law sample
for ``controller_state`` (:attr:`~ControllerSupervisor.law_values`), an
:class:`IterationSummary` when an iteration closes, a status change.

What it decides (docs/faults.md; the rules are
:mod:`pm_ilc_controller.safety`):

* **modes** (:data:`pm_description.interface.CONTROLLER_MODES`) with a reason
  and counts (:meth:`~ControllerSupervisor.status_values`);
* **rejection**: a sample whose stamp is off the grid, repeated or backwards, or
  whose content breaks a rule is counted by rule, logged (first, then once a
  second) and never answered;
* **alignment** (docs/paper_decisions.md, decision 7): samples before t0 are the
  lead-in, run through the law's ``alignment_step`` and labelled iteration 0; learning
  iteration 1 starts at t0 on phase 0;
* **iteration boundaries**: an iteration opens at its first sample seen and
  closes at its last (or at the first sample of the next: a partial
  iteration, its missing samples held by ``hold_until``); a closed iteration
  gives a metrics row and its buffers go to the injected saver;
* **latched faults** (constraint, barrier, valve range, plant) -> the hold
  (:class:`~pm_ilc_controller.hold.SafeHold`: a ramped PD regulator to rest at
  the plant's equilibrium; ``hold.mode = safe_pressure``: the safe pressure)
  until :meth:`~ControllerSupervisor.reset_fault` (refused while the cause
  persists), then ``resuming``: the hold to the next boundary, a lead-in
  planned from the measured state, learning on from the last finished buffers;
* the **watchdog** (:meth:`~ControllerSupervisor.check_watchdog`, asked on a
  timer) and the reference's **liveliness**: the safe pressure until valid
  samples (and the reference) return;
* **runtime parameters**: checked at once, applied at the next boundary.
"""

from __future__ import annotations

import array
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from pm_description import interface as api
from pm_description.scenario import Scenario, ScenarioError
from pm_ros_common.log import Log
from pm_ros_common.reference_codec import check_reference
from pm_description.trajectory import TrajectoryError, plan_lead_in

from .baselines import describe_law, make_law
from .buffers import LearningBuffers
from .hold import SafeHold
from .law import IterativeLaw
from .preconditions import check_preconditions, initial_learned_input
from .metrics import COLUMNS, Limits, iteration_metrics
from .safety import REJECTION_RULES, RejectionCounter, SafetyConfig, check_layout, \
    check_values, describe_changes, runtime_change

__all__ = ["ControllerSupervisor", "IterationSummary", "MODE_LEVEL", "SafeCommand"]

#: The ``controller_status`` level (DiagnosticStatus) of each mode.
MODE_LEVEL: dict[str, int] = {"waiting": api.LEVEL_WARN, "running": api.LEVEL_OK,
                              "watchdog": api.LEVEL_WARN, "fault": api.LEVEL_ERROR,
                              "resuming": api.LEVEL_WARN, "done": api.LEVEL_OK}
_RULE_MEANING = dict(REJECTION_RULES)
_TRACE = ("x1", "x2", "e1", "e2", "gamma2", "u")

#: A command sent outside a sample's answer: (stamp ns, absolute pressure Pa).
SafeCommand = tuple[int, float]


@dataclass(frozen=True)
class IterationSummary:
    """One closed iteration, as ``iteration_summary`` carries it (values are strings)."""

    stamp_ns: int
    level: int                  # LEVEL_OK, or LEVEL_WARN (barrier or missing samples, partial)
    message: str
    values: tuple[tuple[str, str], ...]
    row: Mapping[str, Any]      # the metrics row (metrics.COLUMNS)
    partial: bool


class ControllerSupervisor:
    """Run the law on decoded state samples, and the modes and faults around it.

    ``publish_status()`` is called at every change of mode or reason,
    ``publish_summary(summary)`` when an iteration closes, ``save_buffers(buffers)``
    (if given) with each finished iteration's buffers.  ``initial_buffers`` are
    the buffers a resumed trial learns on from (``resumed_sha256`` their digest).
    """

    def __init__(self, scenario: Scenario, safety: SafetyConfig, log: Log,
                 publish_status: Callable[[], None],
                 publish_summary: Callable[[IterationSummary], None],
                 save_buffers: Callable[[LearningBuffers], None] | None = None,
                 trial_iterations: int = 0,
                 initial_buffers: LearningBuffers | None = None,
                 resumed_sha256: str = "") -> None:
        self.safety = safety
        self._input_limits = safety.limits
        self._joint_names = [api.JOINT_NAME]
        self._safe_pressure = safety.safe_pressure
        self._valve_range = safety.valve_range
        self._watchdog_ns = safety.watchdog_timeout_ns
        self._max_lead_ns = int(round(safety.max_stamp_lead_s * 1e9))
        self.lockstep = safety.lockstep
        self._fault_on = dict(safety.fault_on)
        self._log = log
        self._publish_status = publish_status
        self._publish_summary = publish_summary
        self._save_buffers = save_buffers
        self.trial_iterations = trial_iterations
        self._initial_buffers = initial_buffers
        self.resumed_sha256 = resumed_sha256
        self._set_scenario(scenario)
        self.p0_kpa = scenario.nominal_pressure / api.PA_PER_KPA
        self.dt_ns = api.sample_period_ns(scenario.sample_rate)

        self.law: IterativeLaw | None = None
        self._velocity_estimated = False     # bound by _bind_constraints with each law
        self._measured_velocity_limit = safety.limits.velocity_limit
        self._judge_estimated_velocity = False
        self.reference: Any = None
        self._hold: SafeHold | None = None   # the fault hold (hold.mode = regulate)
        #: controller_state's values of the newest sample answered by the law
        #: (api.CONTROLLER_STATE_FIELDS order); fresh when law_sample_ready.
        self.law_values = array.array("d", [0.0] * len(api.CONTROLLER_STATE_FIELDS))
        self.law_sample_ready = False
        #: the law has stepped the last sample of the iteration: close_iteration() is due
        self.iteration_complete = False
        self._last_n: int | None = None
        self._last_t_ns = 0
        self._last_x1 = self._last_x2 = 0.0
        self._last_valid_ns: int | None = None   # monotonic time of the last valid sample
        self._last_safe_ns = 0
        self._iteration_index: int | None = None  # stamp iteration (0-based) in progress
        self._learn_from_n = 0                     # learning runs from this sample on
        self._first_k = 0                          # first sample stepped in this iteration
        self._barrier_samples = 0
        self.missing_samples = 0
        self.rejections = RejectionCounter()
        self.watchdog_trips = 0
        self.faults_latched = 0
        self.mode = "waiting"
        self.reason = f"waiting for {api.REFERENCE_TRAJECTORY.name}"
        self.fault_kind = ""
        self._plant_fault = ""        # the plant's current ERROR message ('' = none)
        self._reference_alive = True
        self._pending_scenario: Scenario | None = None
        self._end_n: int | None = None     # the first sample past the trial (None: no end)
        self.rebases = 0
        self._rebase_candidate: tuple[int, float, float] | None = None
        self.references_refused = 0
        self.malformed_status = 0
        self._save_failures: list[tuple[int, str]] = []   # appended by the saver's thread

    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.settings = scenario.controller()
        self._scenario_yaml = scenario.to_yaml()
        self.limits = Limits(float(self.settings.kb1), float(self.settings.kb2),
                             scenario.position_limit, scenario.velocity_limit)

    # -- start-up -------------------------------------------------------------
    @property
    def has_reference(self) -> bool:
        """Return True once the trial's reference is known (it is fixed from then on)."""
        return self.law is not None

    def offer_reference(self, decoded: tuple[Any, Any, int, int] | str,
                        newest_stamp_ns: int | None, ros_now_ns: int) -> bool:
        """Take a ``reference_trajectory`` if it is valid; False (logged, counted) if not.

        ``decoded`` is :func:`~pm_ros_common.reference_codec.message_to_trajectory`'s
        result, or why the message does not decode; ``newest_stamp_ns`` the newest
        state stamp seen, or None: then the plant's clock is taken as at its start, the
        node's clock ``ros_now_ns`` (pm_sim's epoch in both modes).  Judged by
        :func:`~pm_ros_common.reference_codec.check_reference` and
        :meth:`set_reference`; a refused reference leaves the controller waiting for a
        valid one, and the first valid one is the trial's for good.
        """
        if self.has_reference:
            return False
        try:
            if isinstance(decoded, str):
                raise TrajectoryError(decoded)
            lead, reference, t0_ns, dt_ns = decoded
            if newest_stamp_ns is None:
                newest_stamp_ns = ros_now_ns
            check_reference(lead, reference, t0_ns, dt_ns, self.dt_ns,
                            self.scenario.position_limit, self.scenario.velocity_limit,
                            newest_stamp_ns)
            self.set_reference(lead, reference, t0_ns, dt_ns)
        except (TrajectoryError, ScenarioError, ValueError) as exc:
            self.law = None
            self.references_refused += 1
            self._log.error(f"refused {api.REFERENCE_TRAJECTORY.name}: {exc}; waiting for a "
                            f"valid one ({self.references_refused} refused)")
            return False
        return True

    def set_reference(self, lead: Any, reference: Any, t0_ns: int, dt_ns: int) -> None:
        """Take the trial's reference (lead-in or None, one period, t0, dt); make the law.

        Raises ScenarioError when it does not fit the scenario or the resumed buffers,
        or breaks a precondition of the law.
        """
        if dt_ns != self.dt_ns:
            raise ScenarioError(f"reference_trajectory has dt = {dt_ns} ns but sample_rate = "
                                f"{self.scenario.sample_rate} Hz gives {self.dt_ns} ns")
        check_preconditions(self.settings, reference, self.scenario.position_limit,
                            self.scenario.velocity_limit, sample_period=self.dt_ns * 1e-9)
        initial = self._initial_buffers
        if initial is not None and initial.samples != reference.samples:
            raise ScenarioError(f"resumed buffers hold {initial.samples} samples per iteration, "
                                f"the reference {reference.samples}")
        if initial is not None:
            initial = initial.with_scenario(self._scenario_yaml)
        elif self.settings.initial_input != "zero":   # learning.initial_input: u_ilc_0
            u0 = initial_learned_input(self.settings.initial_input, self.scenario.plant(),
                                       reference)
            initial = LearningBuffers(u0, np.zeros((reference.samples, 2)), 0,
                                      self._scenario_yaml)
        else:
            initial = LearningBuffers.zeros(reference.samples, scenario_yaml=self._scenario_yaml)
        self.law = make_law(self.settings, reference.samples, initial_buffers=initial,
                            sample_period=self.dt_ns * 1e-9)
        self._bind_constraints()
        if self.safety.hold.regulates:
            valve = self.scenario.valve()
            self._hold = SafeHold(self.safety.hold, self.scenario.plant(),
                                  self.scenario.nominal_pressure,
                                  (valve.min_pressure, valve.max_pressure), self.dt_ns * 1e-9,
                                  reference.period, self.scenario.position_limit)
        self.t0_ns = t0_ns
        self.samples = n = reference.samples
        self._end_n = self.trial_iterations * n if self.trial_iterations else None
        self.reference = reference
        self._ref = (reference.x1.tolist(), reference.x2.tolist(), reference.x2_dot.tolist())
        self._set_alignment(lead, -(lead.samples if lead is not None else 0))
        self._trace = {name: np.zeros(n) for name in _TRACE}
        self._trace_arrays = tuple(self._trace[name] for name in _TRACE)
        self._barrier_samples = 0
        self._log.info(
            f"reference: {n} samples per period, lead-in {self._align_samples} samples, "
            f"learning from t0 = {t0_ns * 1e-9:.3f} s"
            + (f", resuming after iteration {initial.iteration}" if initial.iteration else ""))

    def _bind_constraints(self) -> None:
        """Bind what the per-sample path judges the constraint |x2| < k_s2 on, for this law.

        The constraints protect the true muscle.  A measured value is a direct reading
        of it: the position always, and the velocity when the rig senses it, are judged
        as measured, before the law steps.  Length-only (``estimator.sensing =
        length``) the velocity field carries nothing (docs/estimation.md): |x2| is
        judged on the filter's estimate the law was given (its ``given_estimate``),
        after the step, and the field not at all.  The position stays measured there
        too: 10 um of sensor noise is nothing against k_s1, while the estimate lags a
        push the filter's model does not know.  Bound here (a new law, new settings),
        so that without a length-only filter the per-sample path is what it was.
        """
        law = self.law
        estimator = law.estimator if law is not None else None
        self._velocity_estimated = estimator is not None and estimator.length_only
        limit = self._input_limits.velocity_limit
        self._measured_velocity_limit = float("inf") if self._velocity_estimated else limit
        self._judge_estimated_velocity = self._velocity_estimated and self._fault_on["constraint"]

    def _velocity(self, measured: float) -> tuple[float, str]:
        """Return the velocity the constraint and a re-entry take now, and how it is known.

        Length-only: the filter's current estimate (off the per-sample path).
        """
        law = self.law
        if self._velocity_estimated and law is not None and law.estimator is not None:
            return float(law.estimator.estimate[1]), "estimated"
        return measured, "measured"

    def _set_alignment(self, lead: Any, start_n: int) -> None:
        """Run ``lead`` (a lead-in, or None) as the alignment phase from sample ``start_n``."""
        if lead is None:
            self._align: tuple[list[float], list[float], list[float]] = ([], [], [])
            self._align_samples = 0
        else:
            self._align = (lead.x1.tolist(), lead.x2.tolist(), lead.x2_dot.tolist())
            self._align_samples = lead.samples
        self._align_start_n = start_n
        self._learn_from_n = start_n + self._align_samples

    def start(self) -> None:
        """Start answering with the law (the node's start gate has opened)."""
        self._set_mode("running", "the law is running")

    # -- the 1 kHz path -------------------------------------------------------
    def on_state(self, t_ns: int, x1: float, x2: float, now_ns: int) -> float | None:
        """Return the absolute pressure [Pa] answering a sample, or None if it is rejected.

        Running, the answer is the law's ``P0 + u`` (u = u_ilc + u_r of (4), the
        learning (5)-(6) stored for phase k); otherwise, or when the sample latches a
        fault, the safe pressure.  ``x1``, ``x2`` come from a sample of the rig's one
        joint (the fast decoder's case; :meth:`on_state_message` judges any other).
        When the law answered, :attr:`law_values` holds its sample and
        :attr:`law_sample_ready` is True; when :attr:`iteration_complete` is True
        afterwards, call :meth:`close_iteration` (after publishing: it is not per
        sample).
        """
        self.law_sample_ready = False
        n, off_grid = divmod(t_ns - self.t0_ns, self.dt_ns)
        last_n = self._last_n
        if off_grid or last_n is None or n - last_n != 1:   # not the usual next sample
            rule = self._stamp_rule(n, off_grid, t_ns, now_ns)
            if rule is not None and self._may_rebase(rule, n, x1, x2, now_ns):
                self._rebase(t_ns, now_ns)
            elif rule is not None:
                self._reject(rule, f"stamp {t_ns} ns (last accepted {self._last_t_ns} ns)",
                             now_ns)
                return None
        rule = check_values(x1, x2, self._input_limits)
        if rule is not None:
            self._reject(rule, f"position {x1!r}, velocity {x2!r} at {t_ns} ns", now_ns)
            return None
        self._last_n = n
        self._last_t_ns = t_ns
        self._last_x1 = x1
        self._last_x2 = x2
        self._last_valid_ns = now_ns
        mode = self.mode
        if mode != "running":
            if mode == "watchdog":
                if not self._reference_alive:
                    return self._safe_pressure
                self._set_mode("running", "valid samples returned")
            elif mode == "resuming" and n % self.samples == 0:
                self._reenter(n, x1, x2)
                if self.mode != "running":
                    return self._held(x1, x2)
            elif mode in ("fault", "resuming"):
                return self._held(x1, x2)
            else:   # waiting, done
                return self._safe_pressure
        limits = self._input_limits
        if self._fault_on["constraint"] and (abs(x1) >= limits.position_limit
                                             or abs(x2) >= self._measured_velocity_limit):
            velocity, known = self._velocity(x2)
            self._latch("constraint", f"state ({x1!r} m, {velocity!r} m/s {known}) at {t_ns} ns "
                        f"reaches a constraint |x1| < {limits.position_limit:g} m, "
                        f"|x2| < {limits.velocity_limit:g} m/s")
            return self._held(x1, x2)
        law = self.law
        values = self.law_values
        if n < self._learn_from_n:
            m = n - self._align_start_n
            if m < 0:
                m = 0
            lx1, lx2, lacc = self._align
            out = law.alignment_step(x1, x2, lx1[m], lx2[m], lacc[m])
            values[0] = 0.0
            values[1] = float(m)
        else:
            i, k = divmod(n, self.samples)
            if law.in_iteration and i != self._iteration_index:
                self.close_iteration()
                if self.mode == "done":
                    return self._safe_pressure
            if not law.in_iteration:
                law = self._start_iteration(i, k)
            if k > law.visited:
                self.missing_samples += law.hold_until(k)
            rx1, rx2, racc = self._ref
            out = law.step(k, x1, x2, rx1[k], rx2[k], racc[k])
            tx1, tx2, te1, te2, tg2, tu = self._trace_arrays
            tx1[k] = x1
            tx2[k] = x2
            te1[k] = out.e1
            te2[k] = out.e2
            tg2[k] = out.gamma2
            tu[k] = out.u
            if out.barrier_clamped:   # the offline run's count (metrics); the fault: reached
                self._barrier_samples += 1
            values[0] = float(law.completed_iterations + 1)
            values[1] = float(k)
            self.iteration_complete = law.visited == self.samples
        pressure = (self.p0_kpa + out.u) * api.PA_PER_KPA
        if self._judge_estimated_velocity and \
                abs(law.given_estimate[1]) >= limits.velocity_limit:   # type: ignore[index]
            self._latch("constraint", f"estimated velocity {law.given_estimate[1]!r} m/s "
                        f"(length-only sensing) at {t_ns} ns reaches the constraint "
                        f"|x2| < {limits.velocity_limit:g} m/s (x1 = {x1!r} m measured)")
            pressure = self._held(x1, x2, stepped=True)
        elif out.barrier_reached and self._fault_on["barrier"]:
            self._latch("barrier", f"sample at {t_ns} ns at or beyond a barrier: e1 = "
                        f"{out.e1!r} m (kb1 {self.limits.kb1:g}), gamma2 = {out.gamma2!r} m/s "
                        f"(kb2 {self.limits.kb2:g})")
            pressure = self._held(x1, x2, stepped=True)
        else:
            low, high = self._valve_range
            if not (low <= pressure <= high) and self._fault_on["valve_range"]:
                self._latch("valve_range", f"command {pressure!r} Pa at {t_ns} ns outside the "
                            f"valve range [{low:g}, {high:g}] Pa")
                pressure = self._held(x1, x2, stepped=True)
        values[2] = out.u
        values[3] = out.u_ilc
        values[4] = out.u_r
        values[5] = out.e1
        values[6] = out.e2
        values[7] = out.gamma2
        values[8] = out.sigma
        values[9] = out.theta_hat_1
        values[10] = out.theta_hat_2
        values[11] = out.margin_e1
        values[12] = out.margin_gamma2
        values[13] = 1.0 if out.barrier_reached else 0.0
        values[14] = 1.0 if out.barrier_clamped else 0.0
        self.law_sample_ready = True
        return pressure

    def _stamp_rule(self, n: int, off_grid: int, t_ns: int, now_ns: int) -> str | None:
        """Return the stamp rule a sample other than the next one breaks, or None.

        The time base: the grid ``t0 + n dt``; the last accepted sample and the
        monotonic time since it (realtime: the plant's clock cannot have run further
        than that plus ``input.max_stamp_lead``; lockstep: the plant publishes
        sample n + 1 only after the answer to n); the trial's end.
        """
        if off_grid:
            return "off_grid"
        end = self._end_n
        if end is not None and n >= end:
            return "stamp_ahead"        # the plant publishes nothing at or after t_end
        last_n = self._last_n
        if last_n is None:
            return None
        if n == last_n:
            return "stamp_repeated"
        if n < last_n:
            return "stamp_backwards"
        if self.lockstep:
            return "stamp_ahead"
        lead = (t_ns - self._last_t_ns) - (now_ns - (self._last_valid_ns or now_ns))
        return "stamp_ahead" if lead > self._max_lead_ns else None

    def answer_again(self, t_ns: int) -> bool:
        """Return True when a rejected sample is a lockstep plant asking again for its answer.

        The simulator resends the awaited sample after a long stall: the sample or
        its answer may have been lost in a flood.  The sample last answered comes
        again (rejected as ``stamp_repeated``): the node sends the same answer again,
        byte for byte; the law does not step twice.
        """
        return self.lockstep and self._last_n is not None and t_ns == self._last_t_ns

    def _stream_lost(self, now_ns: int) -> bool:
        """Return True when no sample was accepted for the watchdog deadline (re-anchor)."""
        return (self._last_valid_ns is not None and self.mode not in ("waiting", "done")
                and now_ns - self._last_valid_ns >= self._watchdog_ns)

    def _may_rebase(self, rule: str, n: int, x1: float, x2: float, now_ns: int) -> bool:
        """Return True when the stream has been behind the last accepted stamp for the deadline.

        A stamp from the future taken first, a plant restarted on an older epoch.
        The stream must show itself: a first sample behind is only a candidate, and
        the next one confirms it if it is the sample after it, or the same sample
        again, bit for bit (a lockstep plant resending it), so one stray sample from
        the past cannot become the time base.  Never for a stream ahead: in realtime
        it is accepted anyway once the time since the last sample covers its lead,
        and in lockstep the simulator never runs ahead of its controller (it waits
        while a second commander is there), so a sample ahead there is a stranger's.
        """
        if rule != "stamp_backwards" or not self._stream_lost(now_ns) or \
                check_values(x1, x2, self._input_limits) is not None:
            return False
        candidate, self._rebase_candidate = self._rebase_candidate, (n, x1, x2)
        return candidate is not None and (n == candidate[0] + 1 or candidate == (n, x1, x2))

    def _rebase(self, t_ns: int, now_ns: int) -> None:
        """Take the stream as it is (:meth:`_may_rebase`): nothing accepted for the deadline."""
        self.rebases += 1
        self._log.error(
            f"re-anchored on {api.STATE.name}: no sample for "
            f"{(now_ns - (self._last_valid_ns or now_ns)) * 1e-9:.3f} s followed the last "
            f"accepted stamp {self._last_t_ns} ns (now {t_ns} ns); the iteration in progress "
            "is abandoned, learning goes on from the last finished one")
        self._abandon_iteration()
        self._last_n = None
        self._rebase_candidate = None

    def on_state_message(self, t_ns: int, names: Any, position: Any, velocity: Any,
                         now_ns: int) -> float | None:
        """Return :meth:`on_state`'s answer for a fully decoded sample (any layout)."""
        n, off_grid = divmod(t_ns - self.t0_ns, self.dt_ns)
        if not off_grid and (self._last_n is None or n > self._last_n
                             or self._stream_lost(now_ns)):
            # the layout here; the values (and everything else) in on_state, once
            rule = check_layout(names, position, velocity, self._joint_names)
            if rule is not None:
                self.law_sample_ready = False
                self._reject(rule, f"name {list(names)!r}, position {list(position)!r}, "
                                   f"velocity {list(velocity)!r} at {t_ns} ns", now_ns)
                return None
            return self.on_state(t_ns, position[0], velocity[0], now_ns)
        return self.on_state(t_ns, 0.0, 0.0, now_ns)   # rejected by its stamp there

    def on_undecodable_state(self, size: int, now_ns: int) -> None:
        """Reject ``size`` bytes on ``joint_states`` that do not decode: rule ``malformed``."""
        self.law_sample_ready = False
        self._reject("malformed", f"{size} bytes that do not decode as "
                                  f"{api.STATE.type_name}", now_ns)

    def _reject(self, rule: str, detail: str, now_ns: int) -> None:
        """Count a bad sample and log it (first, then once a second); it is never used."""
        if self.rejections.add(rule, now_ns):
            self._log.warning(
                f"rejected state sample ({rule}: {_RULE_MEANING[rule]}): {detail}; "
                f"{self.rejections.counts[rule]} rejected by this rule so far")

    # -- iteration boundaries ---------------------------------------------------
    def _start_iteration(self, i: int, k: int) -> IterativeLaw:
        if self._pending_scenario is not None:
            scenario, self._pending_scenario = self._pending_scenario, None
            self._apply_scenario(scenario)
        law = self.law
        assert law is not None
        law.start_iteration()
        self._iteration_index = i
        self._first_k = k
        self._barrier_samples = 0
        return law

    def _apply_scenario(self, scenario: Scenario) -> None:
        """Take new gains or bounds, between iterations only (never mid-period)."""
        law = self.law
        assert law is not None and not law.in_iteration
        self._set_scenario(scenario)
        law.update_settings(self.settings)
        law.finished = law.finished.with_scenario(self._scenario_yaml)
        self._bind_constraints()   # the estimator may have changed with the settings
        self._log.info(f"new settings from iteration {law.completed_iterations + 1}: "
                       f"{describe_law(self.settings)}")

    def close_iteration(self) -> None:
        """Close the iteration in progress at the newest sample accepted.

        Missing samples are held (the previous iteration's learned values), the
        buffers go to the saver, the summary row out; the trial may be done.
        """
        self.iteration_complete = False
        law = self.law
        assert law is not None and law.in_iteration
        seen = law.visited
        if seen < self.samples:
            self.missing_samples += law.hold_until(self.samples)
        buffers = law.finish_iteration()
        if self._save_buffers is not None:
            self._save_buffers(buffers)
        trace: Mapping[str, Any] = self._trace
        first = self._first_k
        partial = first > 0 or seen < self.samples
        if partial:  # the metrics of the samples this controller stepped
            trace = {name: values[first:seen] for name, values in trace.items()}
        row = iteration_metrics(trace, self.limits, buffers.iteration)
        summary = self._summary(row, partial)
        self._publish_summary(summary)
        self._log.info(summary.message)
        stamp_iteration = (self._iteration_index or 0) + 1
        if self.trial_iterations and stamp_iteration >= self.trial_iterations:
            self._set_mode("done", f"trial.iterations = {self.trial_iterations} finished")
            self._log.info(f"trial complete: {self.trial_iterations} iterations")

    def _summary(self, row: Mapping[str, Any], partial: bool) -> IterationSummary:
        barrier = self._barrier_samples
        warn = bool(barrier or self.missing_samples or partial)
        message = (f"iteration {row['iteration']}: rms e1 {row['rms_e1']:.3e} m, "
                   f"max|gamma2|/kb2 {row['max_gamma2'] / self.limits.kb2:.3f}"
                   + (" (partial: samples missing)" if partial else ""))
        values = [(name, str(row[name]) if name == "iteration" else repr(float(row[name])))
                  for name, *_ in COLUMNS]
        values += [("barrier_samples", str(barrier)),
                   ("missing_samples_total", str(self.missing_samples)),
                   ("rejected_samples_total", str(self.rejections.total)),
                   ("partial", "true" if partial else "false")]
        return IterationSummary(self._last_t_ns, api.LEVEL_WARN if warn else api.LEVEL_OK, message,
                                tuple(values), row, partial)

    # -- modes, faults, the watchdog ---------------------------------------------
    def _set_mode(self, mode: str, reason: str) -> None:
        if mode == self.mode and reason == self.reason:
            return
        self.mode = mode
        self.reason = reason
        self._publish_status()

    def _latch(self, kind: str, reason: str) -> bool:
        """Enter the fault state (the safe pressure until reset_fault); False if not entered.

        The caller sends the safe pressure: as the current sample's answer, or
        :meth:`_command_safe` when no sample is being answered.
        """
        if self.mode in ("fault", "done"):
            return False
        self.faults_latched += 1
        self.fault_kind = kind
        self._abandon_iteration()
        if self._hold is not None:
            self._hold.start(self._last_x1)
            held = (f"holding the muscle (a ramped PD hold to rest at x = "
                    f"{self._hold.rest_position:.4g} m, {self._hold.rest_pressure:g} Pa)")
        else:
            held = f"commanding the safe pressure {self.safety.safe_pressure:g} Pa"
        self._log.error(f"FAULT ({kind}): {reason}; {held} until {api.RESET_FAULT.name}")
        self._set_mode("fault", f"{kind}: {reason}")
        return True

    def _held(self, x1: float, x2: float, stepped: bool = False) -> float:
        """Return the answer to a sample in a fault: the hold's command, or the safe pressure.

        While the plant reports a fault it applies no command of ours (a board in fault
        holds its own safe pressure): the safe pressure then, the hold once it clears.
        With a state estimator, the hold regulates on its estimate (a length-only rig
        measures no velocity), and the estimator follows the muscle under the held
        input, so the lead-in after a reset starts from a current estimate.
        ``stepped``: the law already took this sample (a barrier or valve-range latch);
        the estimate is then its prediction for the next one.
        """
        law = self.law
        estimator = law.estimator if law is not None else None
        if estimator is not None:
            x1, x2 = estimator.estimate if stepped else estimator.update(x1, x2, 0.0)
        hold = self._hold
        pressure = (self._safe_pressure if hold is None or self._plant_fault
                    else hold.command(x1, x2))
        if estimator is not None and not stepped:
            estimator.predict(pressure / api.PA_PER_KPA - self.p0_kpa)
        return pressure

    def _abandon_iteration(self) -> None:
        """Drop the iteration in progress: learning goes on from the last finished buffers."""
        law = self.law
        if law is not None and law.in_iteration:
            self.law = make_law(self.settings, self.samples, initial_buffers=law.finished,
                                sample_period=law.sample_period)
            if law.estimator is not None and self.law.estimator is not None:
                self.law.estimator.carry_on(law.estimator)   # the same muscle, watched on
            self._bind_constraints()
            self._iteration_index = None
            self.iteration_complete = False

    def on_save_failed(self, iteration: int, error: BaseException) -> None:
        """Note a failed buffer save (the saver's worker thread); latched at the next check.

        Only appends (atomic under the GIL): the fault latches on the supervisor's
        thread, in :meth:`check_watchdog`.
        """
        self._save_failures.append((iteration, f"{type(error).__name__}: {error}"))

    def _latch_save_failure(self) -> bool:
        failures, self._save_failures = self._save_failures, []
        iteration, error = failures[-1]
        more = f" ({len(failures)} saves failed)" if len(failures) > 1 else ""
        return self._latch("buffer_save", f"saving the learning buffers of iteration "
                           f"{iteration} failed: {error}{more}; what is not saved cannot be "
                           "resumed from")

    def _reenter(self, n: int, x1: float, x2: float) -> None:
        """After a reset, at an iteration boundary: a lead-in from the measured state.

        With the hold, the muscle is already under control: no dwell, a quintic of
        ``hold.reentry_duration``, the shortest entry onto the orbit.
        """
        s = self.scenario
        hold = self._hold
        x2, _known = self._velocity(x2)    # length-only: from the filter's estimate
        try:
            if hold is not None:
                lead = plan_lead_in(self.reference, x1, x2, hold.settings.reentry_duration,
                                    s.sample_rate, float(s.get("alignment.position_tolerance")),
                                    float(s.get("alignment.velocity_tolerance")), 0.0,
                                    shortest=True)
            else:
                lead = plan_lead_in(self.reference, x1, x2,
                                    float(s.get("alignment.lead_in_duration")), s.sample_rate,
                                    float(s.get("alignment.position_tolerance")),
                                    float(s.get("alignment.velocity_tolerance")),
                                    float(s.get("alignment.dwell")))
        except TrajectoryError as exc:
            self._latch("constraint", f"no lead-in back onto the orbit: {exc}")
            return
        self._set_alignment(lead, n)
        learned = self.law.completed_iterations if self.law is not None else 0
        self._set_mode("running", f"resumed after a reset: lead-in of "
                       f"{self._align_samples} samples, then learning from iteration "
                       f"{learned + 1}")

    def reset_fault(self, now_ns: int) -> tuple[bool, str]:
        """Return (accepted, message) for a ``reset_fault`` request at ``now_ns``."""
        if self.mode != "fault":
            return False, f"no latched fault to reset (mode {self.mode})"
        persists = self._fault_persists(now_ns)
        if persists:
            message = f"refused: {persists}"
            self._log.warning(f"{api.RESET_FAULT.name} {message}")
            return False, message
        message = (f"fault '{self.fault_kind}' cleared; "
                   + ("the hold" if self._hold is not None else "the safe pressure")
                   + " until the next iteration boundary, then a lead-in and learning from "
                   "the last finished iteration")
        self._log.info(f"{api.RESET_FAULT.name}: {message}")
        self._set_mode("resuming", message)
        return True, message

    def _fault_persists(self, now_ns: int) -> str:
        if self.fault_kind == "plant" and self._plant_fault:
            return f"the plant still reports a fault: {self._plant_fault}"
        if self._last_valid_ns is None or now_ns - self._last_valid_ns >= self._watchdog_ns:
            return f"no valid state for {self.safety.watchdog_timeout_s:g} s"
        limits = self._input_limits
        x2, known = self._velocity(self._last_x2)
        if abs(self._last_x1) >= limits.position_limit or abs(x2) >= limits.velocity_limit:
            return (f"the state ({self._last_x1!r} m measured, {x2!r} m/s {known}) is still at "
                    f"or past a constraint (|x1| < {limits.position_limit:g} m, "
                    f"|x2| < {limits.velocity_limit:g} m/s)")
        return ""

    def _command_safe(self, now_ns: int) -> SafeCommand:
        """Return the safe pressure stamped as the newest sample answered.

        The plant takes it as a new answer to that sample (interface, "What a
        plant must do").
        """
        self._last_safe_ns = now_ns
        return self._last_t_ns, self.safety.safe_pressure

    def check_watchdog(self, now_ns: int) -> SafeCommand | None:
        """Return the safe command if no valid sample came for ``watchdog.timeout``.

        Asked on a timer (a fifth of the timeout); while the silence lasts the
        safe pressure is repeated every timeout.  A failed buffer save latches here.
        In lockstep nothing is commanded: the simulated plant waits for the answer
        to its sample, and a command from the wall clock would make the trial
        depend on the machine's load; the silence is said and counted.
        """
        if self._save_failures and self.mode not in ("waiting", "done"):
            if self._latch_save_failure() and not self.lockstep and self._last_valid_ns:
                return self._command_safe(now_ns)
        if self._last_valid_ns is None or self.mode in ("waiting", "done"):
            return None
        silence = now_ns - self._last_valid_ns
        if silence < self._watchdog_ns:
            return None
        if self.mode == "running":
            self.watchdog_trips += 1
            reason = (f"no valid {api.STATE.name} for {silence * 1e-9:.3f} s (watchdog.timeout "
                      f"{self.safety.watchdog_timeout_s:g} s; last accepted stamp "
                      f"{self._last_t_ns} ns, {self.rejections.total} rejected so far)")
            if self.lockstep:
                self._log.warning(f"WATCHDOG: {reason}; lockstep: the plant waits for the "
                                  "answer, nothing is commanded")
                self._set_mode("watchdog", reason)
                return None
            self._log.error(f"WATCHDOG: {reason}; commanding the safe pressure "
                            f"{self.safety.safe_pressure:g} Pa")
            self._set_mode("watchdog", reason)
            return self._command_safe(now_ns)
        if self.lockstep:
            return None
        if now_ns - self._last_safe_ns >= self._watchdog_ns:
            return self._command_safe(now_ns)
        return None

    def on_plant_status(self, statuses: Iterable[tuple[int, str]], now_ns: int
                        ) -> SafeCommand | None:
        """Take the plant's status, (level, text) per entry; a fault latches.

        Returns the safe command when a fault was latched now.
        """
        for level, text in statuses:
            if level == api.PLANT_FAULT_LEVEL:
                self._plant_fault = text
                if self.mode not in ("waiting", "done") and \
                        self._latch("plant", f"the plant reports: {text}"):
                    return self._command_safe(now_ns)
                return None
        if self._plant_fault and self._hold is not None and self.mode in ("fault", "resuming"):
            self._hold.start(self._last_x1)   # the hold takes over from where the muscle is
        self._plant_fault = ""
        return None

    def on_undecodable_status(self, size: int) -> None:
        """Count bytes on ``sim_status`` that are no DiagnosticArray (the first is logged)."""
        self.malformed_status += 1
        if self.malformed_status == 1:
            self._log.warning(f"dropped {size} bytes on {api.SIM_STATUS.name} that do not decode "
                              "as diagnostic_msgs/msg/DiagnosticArray (counted in "
                              "malformed_status)")

    def on_reference_liveliness(self, alive: bool, now_ns: int) -> SafeCommand | None:
        """Follow pm_reference's liveliness: lost -> the watchdog's safe pressure until back.

        Not a latched fault: the controller does not need the node per sample (it
        has the latched trajectory), and a liveliness blip on a starved machine
        must not end a trial.  Returns the safe command when it is lost now.
        """
        if self.lockstep:
            # The controller has the latched trajectory and the plant waits for each
            # answer: a lapsed lease (a loaded machine) must not change a command.
            if not alive:
                self._log.warning(f"{api.REFERENCE_TRAJECTORY.name}'s publisher (pm_reference) "
                                  "lost its liveliness; lockstep: the trial goes on unchanged")
            return None
        self._reference_alive = alive
        if not alive and self.mode == "running":
            self.watchdog_trips += 1
            reason = (f"{api.REFERENCE_TRAJECTORY.name}'s publisher (pm_reference) lost its "
                      "liveliness: the node died or stalls")
            self._log.error(f"WATCHDOG: {reason}; commanding the safe pressure "
                            f"{self.safety.safe_pressure:g} Pa until it is back")
            self._set_mode("watchdog", reason)
            return self._command_safe(now_ns)
        if alive and self.mode == "watchdog" and self._last_valid_ns is not None \
                and now_ns - self._last_valid_ns < self._watchdog_ns:
            self._log.info("pm_reference's liveliness is back")
            self._set_mode("running", "pm_reference's liveliness returned")
        return None

    def status_values(self) -> list[tuple[str, str]]:
        """Return ``controller_status``'s key-value pairs (the interface's keys)."""
        values = [("mode", self.mode), ("reason", self.reason), ("fault_kind", self.fault_kind),
                  ("safe_pressure_pa", repr(self.safety.safe_pressure)),
                  ("watchdog_timeout_s", repr(self.safety.watchdog_timeout_s)),
                  ("watchdog_trips", str(self.watchdog_trips)),
                  ("faults_latched", str(self.faults_latched)),
                  ("rejected_total", str(self.rejections.total)),
                  ("missing_samples_total", str(self.missing_samples)),
                  ("stream_rebases", str(self.rebases)),
                  ("references_refused", str(self.references_refused)),
                  ("malformed_status", str(self.malformed_status)),
                  ("learned_iterations",
                   str(self.law.completed_iterations if self.law is not None else 0)),
                  ("resumed_sha256", self.resumed_sha256)]
        values += [(f"rejected_{rule}", str(count))
                   for rule, count in self.rejections.counts.items()]
        return values

    # -- runtime parameters -------------------------------------------------------
    def request_parameters(self, changes: Mapping[str, Any]) -> tuple[bool, str]:
        """Return (accepted, reason) for new values of the law's parameters.

        Checked at once (:func:`~pm_ilc_controller.safety.runtime_change`: Remark 2
        and the other preconditions); an accepted change is applied at the next
        iteration boundary (at once before the reference is known).
        """
        try:
            scenario = runtime_change(self._pending_scenario or self.scenario, changes,
                                      self.reference, self.dt_ns * 1e-9)
        except (ScenarioError, ValueError) as exc:
            reason = f"refused {describe_changes(changes.items())}: {exc}"
            self._log.warning(reason)
            return False, reason
        if self.law is None:
            self._set_scenario(scenario)
            when = "at start"
        else:
            self._pending_scenario = scenario
            when = "at the next iteration boundary"
        reason = f"accepted {describe_changes(changes.items())}: applied {when}"
        self._log.info(reason)
        return True, reason
