"""``pm_ilc_controller`` node: the BLF-ILC law (4)-(6) on the plant's state stream.

A thin ROS shell around :class:`pm_ilc_controller.law.BlfIlcLaw`, the same
object the offline run uses -- or around a baseline law
(:mod:`pm_ilc_controller.baselines`) when ``controller.law`` is ``p_ilc`` or
``pd``: the same topics, labels and buffers whichever law runs
(:func:`~pm_ilc_controller.baselines.make_law`; the node logs which at start).
See :mod:`pm_description.interface` for the topics; in short:

* subscribes ``joint_states`` (x1, x2, stamped on the sample grid) and the
  latched ``reference_trajectory`` (lead-in + one period, header stamp t0);
* for each state sample: finds its reference sample from the stamp (no DDS hop
  per sample), runs the law, publishes ``pressure_command`` (absolute Pa,
  stamped with the state's stamp) and ``controller_state`` (labelled law
  internals);
* at each iteration end: publishes ``iteration_summary`` and saves the
  learning buffers (``buffers.directory``) from a worker thread, so a trial
  can continue where it stopped (``buffers.resume``).

Alignment (READING_NOTES item 6): samples before t0 are the lead-in onto the
orbit planned by ``pm_reference``; they run the law's ``alignment_step``
(:meth:`BlfIlcLaw.alignment_step`: the law from zero learned terms, nothing
stored) and are labelled iteration 0.  Learning iteration 1 starts at t0 exactly on phase 0.

Start gate: until the reference is known and ``pressure_command`` /
``controller_state`` have ``start.min_command_subscribers`` /
``start.min_state_subscribers`` matched subscribers (the plant, the recorder),
the controller holds the newest state sample and answers it as soon as the
gate opens, so no first message is lost (in lockstep the simulator waits; in
realtime older samples go unanswered and the simulator counts them).  A sample missing inside an iteration keeps the
previous iteration's learned values (:meth:`BlfIlcLaw.hold_until`).

Safety (README "Faults"; the rules are :mod:`pm_ilc_controller.safety`).  The
node is in one of the modes of :data:`pm_description.interface.CONTROLLER_MODES`
and says which, and why, on ``controller_status`` at every change and once a
second:

* bad state samples are rejected (not answered; counted per rule, logged with
  the value, first and then once a second);
* **watchdog**: no valid state for ``watchdog.timeout`` s -> the safe pressure
  ``watchdog.safe_pressure`` (repeated every timeout while silent, stamped as the
  newest sample answered, which a plant takes as a new answer to it), back to the
  law as soon as valid samples return;
* pm_reference's liveliness lost (it died) -> the watchdog's safe pressure until
  it returns;
* **latched faults** (constraint, barrier, valve range, a plant fault on
  ``sim_status``) -> the safe pressure until
  the ``reset_fault`` service; the iteration in progress is abandoned (its
  learning discarded); after a reset the controller waits for the next
  iteration boundary, plans a lead-in from the measured state
  (:func:`pm_description.trajectory.plan_lead_in`, labelled iteration 0) and
  then learns on from the last finished iteration's buffers;
* **runtime parameters**: a change of the law's gains or bounds is checked
  (:func:`pm_ilc_controller.safety.runtime_change`: Remark 2 and the other
  preconditions) and refused with the reason, or applied at the next
  iteration boundary;
* **restart after a crash** (``buffers.resume``): the buffers of the last
  finished iteration are loaded (their SHA-256 is logged and reported); a
  restart in the middle of an iteration learns on from the first sample it
  sees, the samples before it keep the previous iteration's learned values (as
  any missing sample) and that iteration's summary covers the samples seen.

Iteration labels count learned iterations: the summary of the n-th finished
iteration of the buffers' history says iteration n, whether the trial was
resumed or interrupted by a fault.

Start alone::

    python -m pm_ilc_controller.controller_node --ros-args \\
        --params-file src/pm_description/config/paper_case1.yaml
"""

from __future__ import annotations

import array
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message

from pm_description import interface as api
from pm_ros_common.cdr import CdrTemplate, find_double, joint_names_bytes, read_joint_state
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, declare_scenario
from pm_ros_common.qos import msg_type, qos_profile, srv_type, with_liveliness
from pm_ros_common.serialization import serialize_exact
from pm_ros_common.stamps import set_stamp, stamp_ns
from pm_description.scenario import CONTROLLER_NODE, ScenarioError
from pm_description.trajectory import TrajectoryError, plan_lead_in
from pm_ros_common.reference_codec import message_to_trajectory

from .baselines import describe_law, make_law
from .buffers import BufferFileError, LearningBuffers
from .law import IterativeLaw
from .preconditions import check_preconditions
from .metrics import COLUMNS, Limits, iteration_metrics
from .safety import REJECTION_RULES, RejectionCounter, SafetyLimits, check_state, \
    check_values, describe_changes, runtime_change

__all__ = ["IlcControllerNode", "main", "LATEST_BUFFERS"]

LATEST_BUFFERS = "latest.npz"
_STATUS_PERIOD_S = 1.0
_MARKER = 1.0e300      # a value no field of a template holds, to find the offsets to patch
_PLANT_FAULT_LEVEL = bytes([api.PLANT_FAULT_LEVEL])
_LEVELS = {"waiting": DiagnosticStatus.WARN, "running": DiagnosticStatus.OK,
           "watchdog": DiagnosticStatus.WARN, "fault": DiagnosticStatus.ERROR,
           "resuming": DiagnosticStatus.WARN, "done": DiagnosticStatus.OK}


class IlcControllerNode(Node):
    """Runs the law on every state sample; see the module docstring."""

    def __init__(self) -> None:
        super().__init__(CONTROLLER_NODE)
        self.scenario = declare_scenario(self, CONTROLLER_NODE)
        self.settings = self.scenario.controller()
        self.trial_iterations = int(declare_extra(
            self, "trial.iterations", 0, "learning iterations of the trial (0 = no end)"))
        buffer_dir = str(declare_extra(
            self, "buffers.directory", "",
            "folder where each finished iteration's learning buffers are saved ('' = none)"))
        self.resume = bool(declare_extra(
            self, "buffers.resume", False,
            f"start from buffers.directory/{LATEST_BUFFERS} if it exists"))
        self.buffer_dir = Path(buffer_dir) if buffer_dir else None
        self._min_command_subscribers = int(declare_extra(
            self, "start.min_command_subscribers", 1,
            "matched pressure_command subscribers (plant, recorder) before the first command"))
        self._min_state_subscribers = int(declare_extra(
            self, "start.min_state_subscribers", 0,
            "matched controller_state subscribers (recorder) before the first sample"))
        self._declare_safety()
        self.p0_kpa = self.scenario.nominal_pressure / api.PA_PER_KPA
        self.dt_ns = api.sample_period_ns(self.scenario.sample_rate)
        self.limits = Limits(float(self.settings.kb1), float(self.settings.kb2),
                             self.scenario.position_limit, self.scenario.velocity_limit)
        self._scenario_yaml = self.scenario.to_yaml()
        self.resumed_sha256 = ""
        self._initial_buffers = self._load_resume_buffers()

        self._command_pub = self.create_publisher(
            msg_type(api.PRESSURE_COMMAND), api.PRESSURE_COMMAND.name,
            qos_profile(api.PRESSURE_COMMAND))
        self._state_pub = self.create_publisher(
            msg_type(api.CONTROLLER_STATE), api.CONTROLLER_STATE.name,
            qos_profile(api.CONTROLLER_STATE))
        self._summary_pub = self.create_publisher(
            DiagnosticArray, api.ITERATION_SUMMARY.name, qos_profile(api.ITERATION_SUMMARY))
        self._status_pub = self.create_publisher(
            DiagnosticArray, api.CONTROLLER_STATUS.name, qos_profile(api.CONTROLLER_STATUS))

        # The loop's messages go out as CDR templates patched in place (pm_ros_common.cdr:
        # 4 us a publish instead of rclpy's 11-17 us conversion), and joint_states is
        # read from its bytes; the messages are the contract's types, byte for byte.
        command = msg_type(api.PRESSURE_COMMAND)()
        command.header.frame_id = api.PRESSURE_FRAME
        command.fluid_pressure = _MARKER
        data = serialize_exact(command)
        self._command_cdr = CdrTemplate(data, [find_double(data, _MARKER)])
        fields = len(api.CONTROLLER_STATE_FIELDS)
        law_msg = msg_type(api.CONTROLLER_STATE)()
        law_msg.name = [field[0] for field in api.CONTROLLER_STATE_FIELDS]
        markers = [_MARKER + i * 1e285 for i in range(fields)]
        law_msg.position = array.array("d", markers)
        data = serialize_exact(law_msg)
        self._law_cdr = CdrTemplate(data, [find_double(data, m) for m in markers])
        self._law_values = array.array("d", [0.0] * fields)
        self._publish_command = self._command_pub.publish
        self._publish_law = self._state_pub.publish
        self._joint_names = [api.JOINT_NAME]
        self._joint_names_cdr = joint_names_bytes(self._joint_names)
        self._state_type = msg_type(api.STATE)

        self.law: IterativeLaw | None = None
        self._pending: Any = None
        self._gate_open = False
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._gate_timer = self.create_timer(0.01, self._release_pending, clock=steady)
        self._last_n: int | None = None
        self._last_t_ns = 0
        self._last_x1 = self._last_x2 = 0.0
        self._last_valid_ns: int | None = None   # monotonic time of the last valid sample
        self._last_safe_ns = 0
        self._iteration_index: int | None = None  # stamp iteration (0-based) in progress
        self._learn_from_n = 0                     # learning runs from this sample on
        self._first_k = 0                          # first sample stepped in this iteration
        self.missing_samples = 0
        self.rejections = RejectionCounter()
        self.watchdog_trips = 0
        self.faults_latched = 0
        self.mode = "waiting"
        self.reason = f"waiting for {api.REFERENCE_TRAJECTORY.name}"
        self._fault_kind = ""
        self._plant_fault = ""        # the plant's current ERROR message ('' = none)
        self._reference_alive = True
        self._pending_scenario: Any = None
        self._saver = ThreadPoolExecutor(max_workers=1, thread_name_prefix="buffer_saver")
        self._saves: list[Future[Any]] = []

        # Ask for a lease as long as the watchdog deadline (pm_reference must offer at
        # most that): its death is noticed within the deadline.
        reference_qos = with_liveliness(qos_profile(api.REFERENCE_TRAJECTORY),
                                        self.watchdog_timeout_s)
        self.create_subscription(
            msg_type(api.REFERENCE_TRAJECTORY), api.REFERENCE_TRAJECTORY.name,
            self._on_reference, reference_qos,
            event_callbacks=SubscriptionEventCallbacks(
                liveliness=self._on_reference_liveliness,
                incompatible_qos=self._on_reference_incompatible))
        self.create_subscription(msg_type(api.STATE), api.STATE.name, self._on_state,
                                 qos_profile(api.LOOP_CONSUMER_QOS), raw=True)
        self.create_subscription(DiagnosticArray, api.SIM_STATUS.name, self._on_plant_status,
                                 qos_profile(api.SIM_STATUS))
        self.create_service(srv_type(api.RESET_FAULT), api.RESET_FAULT.name, self._on_reset)
        self.create_timer(self.watchdog_timeout_s / 5.0, self._check_watchdog, clock=steady)
        self.create_timer(_STATUS_PERIOD_S, self._publish_status, clock=steady)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(f"controller.law = {self.settings.law}: "
                               f"{describe_law(self.settings)}; "
                               f"waiting for {api.REFERENCE_TRAJECTORY.name}")
        self._publish_status()

    # -- start-up -----------------------------------------------------------
    def _declare_safety(self) -> None:
        timeout = float(declare_extra(
            self, "watchdog.timeout", 0.1,
            "no valid state for this long -> the safe pressure until valid samples return; "
            "also the liveliness lease asked of pm_reference (its liveliness.lease, default "
            f"{api.REFERENCE_LIVELINESS_LEASE:g} s, must not be longer) [s]"))
        if not (timeout > 0.0 and timeout < float("inf")):
            raise ScenarioError(f"watchdog.timeout = {timeout!r} s must be a finite time > 0")
        self.watchdog_timeout_s = timeout
        self._watchdog_ns = int(round(timeout * 1e9))
        valve = self.scenario.valve()
        safe = float(declare_extra(
            self, "watchdog.safe_pressure", float(self.scenario.nominal_pressure),
            "absolute pressure commanded by the watchdog and in a latched fault (default P0) "
            "[Pa]"))
        if not valve.min_pressure <= safe <= valve.max_pressure:
            raise ScenarioError(f"watchdog.safe_pressure = {safe!r} Pa must be within the valve "
                                f"range [{valve.min_pressure:g}, {valve.max_pressure:g}] Pa")
        self.safe_pressure = safe
        self._valve_range = (valve.min_pressure, valve.max_pressure)
        self.safety = SafetyLimits(
            float(declare_extra(self, "input.position_range", 0.1,
                                "|x1| beyond this is not a reading of the rig: rejected [m]")),
            float(declare_extra(self, "input.velocity_range", 2.0,
                                "|x2| beyond this is not a reading of the rig: rejected [m/s]")),
            self.scenario.position_limit, self.scenario.velocity_limit)
        self._fault_on = {kind: bool(declare_extra(
            self, f"faults.{kind}", True, f"latch a fault on: {meaning}"))
            for kind, meaning in (("constraint", "|x1| >= k_s1 or |x2| >= k_s2"),
                                  ("barrier", "|e1| >= kb1 or |gamma2| >= kb2"),
                                  ("valve_range", "a command outside the valve's range"))}

    def _load_resume_buffers(self) -> LearningBuffers | None:
        if not self.resume:
            return None
        if self.buffer_dir is None:
            raise ScenarioError("buffers.resume = true needs buffers.directory")
        path = self.buffer_dir / LATEST_BUFFERS
        if not path.is_file():
            self.get_logger().info(f"buffers.resume: no {path} yet, starting from zero")
            return None
        try:
            buffers = LearningBuffers.load(path, expected_scenario_yaml=self._scenario_yaml)
        except BufferFileError as exc:
            raise ScenarioError(f"buffers.resume: {exc}") from None
        self.resumed_sha256 = buffers.sha256()
        self.get_logger().info(f"resuming from {path}: {buffers.iteration} iterations learned, "
                               f"sha256 {self.resumed_sha256}")
        return buffers

    def _on_reference(self, msg: Any) -> None:
        if self.law is not None:
            return  # the trial's reference is fixed once learning runs
        lead, reference, t0_ns, dt_ns = message_to_trajectory(msg)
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
        else:
            initial = LearningBuffers.zeros(reference.samples, scenario_yaml=self._scenario_yaml)
        self.law = make_law(self.settings, reference.samples, initial_buffers=initial)
        self.t0_ns = t0_ns
        self.samples = reference.samples
        self.reference = reference
        self._ref = (reference.x1.tolist(), reference.x2.tolist(), reference.x2_dot.tolist())
        self._set_alignment(lead, -(lead.samples if lead is not None else 0))
        n = reference.samples
        self._trace = {name: np.zeros(n) for name in ("x1", "x2", "e1", "e2", "gamma2", "u")}
        self._trace_arrays = tuple(self._trace[name] for name in
                                   ("x1", "x2", "e1", "e2", "gamma2", "u"))
        self._barrier_samples = 0
        self.get_logger().info(
            f"reference: {n} samples per period, lead-in {self._align_samples} samples, "
            f"learning from t0 = {t0_ns * 1e-9:.3f} s"
            + (f", resuming after iteration {initial.iteration}" if initial.iteration else ""))
        self._release_pending()

    def _set_alignment(self, lead: Any, start_n: int) -> None:
        """Run ``lead`` (a lead-in, or None) as the alignment phase from sample ``start_n``."""
        if lead is None:
            self._align = ([], [], [])
            self._align_samples = 0
        else:
            self._align = (lead.x1.tolist(), lead.x2.tolist(), lead.x2_dot.tolist())
            self._align_samples = lead.samples
        self._align_start_n = start_n
        self._learn_from_n = start_n + self._align_samples

    def _release_pending(self) -> None:
        """Open the start gate once the reference and the subscribers are there."""
        if self._gate_open or self.law is None:
            return
        if (self._command_pub.get_subscription_count() < self._min_command_subscribers
                or self._state_pub.get_subscription_count() < self._min_state_subscribers):
            return
        self._gate_open = True
        self._gate_timer.cancel()
        self.destroy_timer(self._gate_timer)
        self._set_mode("running", "the law is running")
        if self._pending is not None:
            pending, self._pending = self._pending, None
            self._on_state(pending)

    # -- the 1 kHz path -------------------------------------------------------
    def _on_state(self, data: bytes) -> None:
        """A ``joint_states`` sample, as the CDR bytes that came over the wire."""
        if not self._gate_open:
            self._pending = data
            self._release_pending()
            return
        fast = read_joint_state(data, self._joint_names_cdr)
        if fast is not None:   # the usual sample: one rig joint, little-endian
            t_ns, x1, x2 = fast
            msg = None
        else:                  # anything else: rclpy decodes it, the full rules judge it
            msg = deserialize_message(data, self._state_type)
            t_ns = stamp_ns(msg.header.stamp)
        n, off_grid = divmod(t_ns - self.t0_ns, self.dt_ns)
        last_n = self._last_n
        if off_grid or (last_n is not None and n <= last_n):
            rule = "off_grid" if off_grid else ("stamp_repeated" if n == last_n
                                                else "stamp_backwards")
            self._reject(rule, f"stamp {t_ns} ns (last accepted {self._last_t_ns} ns)")
            return
        if msg is None:
            rule = check_values(x1, x2, self.safety)
            if rule is not None:
                self._reject(rule, f"position {x1!r}, velocity {x2!r} at {t_ns} ns")
                return
        else:
            rule = check_state(msg.name, msg.position, msg.velocity, self._joint_names,
                               self.safety)
            if rule is not None:
                self._reject(rule, f"name {list(msg.name)!r}, position {list(msg.position)!r}, "
                                   f"velocity {list(msg.velocity)!r} at {t_ns} ns")
                return
            x1 = msg.position[0]
            x2 = msg.velocity[0]
        self._last_n = n
        self._last_t_ns = t_ns
        self._last_x1 = x1
        self._last_x2 = x2
        self._last_valid_ns = time.monotonic_ns()
        mode = self.mode
        if mode != "running":
            if mode == "watchdog":
                if not self._reference_alive:
                    self._answer(t_ns, self.safe_pressure)
                    return
                self._set_mode("running", "valid samples returned")
            elif mode == "done":
                self._answer(t_ns, self.safe_pressure)
                return
            elif mode == "resuming" and n % self.samples == 0:
                self._reenter(n, x1, x2)
                if self.mode != "running":
                    self._answer(t_ns, self.safe_pressure)
                    return
            else:
                self._answer(t_ns, self.safe_pressure)
                return
        if self._fault_on["constraint"] and (abs(x1) >= self.safety.position_limit
                                             or abs(x2) >= self.safety.velocity_limit):
            self._latch("constraint", f"state ({x1!r} m, {x2!r} m/s) at {t_ns} ns reaches a "
                        f"constraint |x1| < {self.safety.position_limit:g} m, "
                        f"|x2| < {self.safety.velocity_limit:g} m/s", command=False)
            self._answer(t_ns, self.safe_pressure)
            return
        law = self.law
        values = self._law_values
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
                self._close_iteration(law, t_ns)
                if self.mode == "done":
                    self._answer(t_ns, self.safe_pressure)
                    return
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
            if out.barrier_reached:
                self._barrier_samples += 1
            values[0] = float(law.completed_iterations + 1)
            values[1] = float(k)
        pressure = (self.p0_kpa + out.u) * api.PA_PER_KPA
        if out.barrier_reached and self._fault_on["barrier"]:
            self._latch("barrier", f"sample at {t_ns} ns at or beyond a barrier: e1 = "
                        f"{out.e1!r} m (kb1 {self.limits.kb1:g}), gamma2 = {out.gamma2!r} m/s "
                        f"(kb2 {self.limits.kb2:g})", command=False)
            pressure = self.safe_pressure
        elif not (self._valve_range[0] <= pressure <= self._valve_range[1]) \
                and self._fault_on["valve_range"]:
            self._latch("valve_range", f"command {pressure!r} Pa at {t_ns} ns outside the valve "
                        f"range [{self._valve_range[0]:g}, {self._valve_range[1]:g}] Pa",
                        command=False)
            pressure = self.safe_pressure
        self._answer(t_ns, pressure)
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
        self._publish_law(self._law_cdr.pack(t_ns, values))
        if self.mode == "running" and n >= self._learn_from_n and law.visited == self.samples:
            self._close_iteration(law, t_ns)

    def _answer(self, t_ns: int, pressure_pa: float) -> None:
        self._publish_command(self._command_cdr.pack1(t_ns, pressure_pa))

    def _reject(self, rule: str, detail: str) -> None:
        """A bad sample: counted, logged (first, then once a second), never used."""
        if self.rejections.add(rule, time.monotonic_ns()):
            self.get_logger().warn(
                f"rejected state sample ({rule}: {dict(REJECTION_RULES)[rule]}): {detail}; "
                f"{self.rejections.counts[rule]} rejected by this rule so far")

    # -- iteration boundaries ---------------------------------------------------
    def _start_iteration(self, i: int, k: int) -> IterativeLaw:
        law = self.law
        assert law is not None
        if self._pending_scenario is not None:
            scenario, self._pending_scenario = self._pending_scenario, None
            self._apply_scenario(scenario)
            law = self.law
        law.start_iteration()
        self._iteration_index = i
        self._first_k = k
        self._barrier_samples = 0
        return law

    def _apply_scenario(self, scenario: Any) -> None:
        """New gains or bounds, between iterations only (never mid-period)."""
        law = self.law
        assert law is not None and not law.in_iteration
        self.scenario = scenario
        self.settings = scenario.controller()
        self._scenario_yaml = scenario.to_yaml()
        law.update_settings(self.settings)
        law.finished = law.finished.with_scenario(self._scenario_yaml)
        self.limits = Limits(float(self.settings.kb1), float(self.settings.kb2),
                             scenario.position_limit, scenario.velocity_limit)
        self.get_logger().info(f"new settings from iteration {law.completed_iterations + 1}: "
                               f"{describe_law(self.settings)}")

    def _close_iteration(self, law: IterativeLaw, t_ns: int) -> None:
        seen = law.visited
        if law.visited < self.samples:
            self.missing_samples += law.hold_until(self.samples)
        buffers = law.finish_iteration()
        if self.buffer_dir is not None:
            self._saves = [f for f in self._saves if not f.done()]
            self._saves.append(self._saver.submit(self._save, buffers, self.buffer_dir))
        trace = self._trace
        first = self._first_k
        partial = first > 0 or seen < self.samples
        if partial:  # the metrics of the samples this controller stepped
            trace = {name: values[first:seen] for name, values in trace.items()}
        row = iteration_metrics(trace, self.limits, buffers.iteration)
        self._publish_summary(row, t_ns, partial=partial)
        stamp_iteration = (self._iteration_index or 0) + 1
        if self.trial_iterations and stamp_iteration >= self.trial_iterations:
            self._set_mode("done", f"trial.iterations = {self.trial_iterations} finished")
            self.get_logger().info(f"trial complete: {self.trial_iterations} iterations")

    @staticmethod
    def _save(buffers: LearningBuffers, folder: Path) -> None:
        buffers.save(folder / f"iteration_{buffers.iteration:04d}.npz")
        buffers.save(folder / LATEST_BUFFERS)

    def _publish_summary(self, row: dict[str, Any], t_ns: int, partial: bool = False) -> None:
        status = DiagnosticStatus()
        status.name = f"{CONTROLLER_NODE}: iteration"
        status.hardware_id = CONTROLLER_NODE
        barrier = self._barrier_samples
        status.level = DiagnosticStatus.WARN if barrier or self.missing_samples or partial else \
            DiagnosticStatus.OK
        status.message = (f"iteration {row['iteration']}: rms e1 {row['rms_e1']:.3e} m, "
                          f"max|gamma2|/kb2 {row['max_gamma2'] / self.limits.kb2:.3f}"
                          + (" (partial: samples missing)" if partial else ""))
        status.values = [KeyValue(key=name, value=str(row[name]) if name == "iteration"
                                  else repr(float(row[name]))) for name, *_ in COLUMNS]
        status.values.append(KeyValue(key="barrier_samples", value=str(barrier)))
        status.values.append(KeyValue(key="missing_samples_total", value=str(self.missing_samples)))
        status.values.append(KeyValue(key="rejected_samples_total",
                                      value=str(self.rejections.total)))
        status.values.append(KeyValue(key="partial", value="true" if partial else "false"))
        summary = DiagnosticArray()
        set_stamp(summary.header.stamp, t_ns)
        summary.status = [status]
        self._summary_pub.publish(summary)
        self.get_logger().info(status.message)

    # -- modes, faults, the watchdog ---------------------------------------------
    def _set_mode(self, mode: str, reason: str) -> None:
        if mode == self.mode and reason == self.reason:
            return
        self.mode = mode
        self.reason = reason
        self._publish_status()

    def _latch(self, kind: str, reason: str, command: bool = True) -> None:
        """Enter the fault state: the safe pressure until reset_fault (``command``: send it
        now; False when the caller answers the current sample with it)."""
        if self.mode in ("fault", "done"):
            return
        self.faults_latched += 1
        self._fault_kind = kind
        law = self.law
        if law is not None and law.in_iteration:
            # The iteration in progress is abandoned: learning resumes, after a reset,
            # from the last finished iteration's buffers.
            self.law = make_law(self.settings, self.samples, initial_buffers=law.finished)
            self._iteration_index = None
        self.get_logger().error(f"FAULT ({kind}): {reason}; commanding the safe pressure "
                                f"{self.safe_pressure:g} Pa until {api.RESET_FAULT.name}")
        self._set_mode("fault", f"{kind}: {reason}")
        if command:
            self._command_safe()

    def _reenter(self, n: int, x1: float, x2: float) -> None:
        """After a reset, at an iteration boundary: a lead-in from the measured state."""
        s = self.scenario
        try:
            lead = plan_lead_in(self.reference, x1, x2,
                                float(s.get("alignment.lead_in_duration")), s.sample_rate,
                                float(s.get("alignment.position_tolerance")),
                                float(s.get("alignment.velocity_tolerance")),
                                float(s.get("alignment.dwell")))
        except TrajectoryError as exc:
            self._latch("constraint", f"no lead-in back onto the orbit: {exc}", command=False)
            return
        self._set_alignment(lead, n)
        self._set_mode("running", f"resumed after a reset: lead-in of "
                       f"{self._align_samples} samples, then learning from iteration "
                       f"{self.law.completed_iterations + 1 if self.law else 1}")

    def _on_reset(self, request: Any, response: Any) -> Any:
        if self.mode != "fault":
            response.success = False
            response.message = f"no latched fault to reset (mode {self.mode})"
            return response
        persists = self._fault_persists()
        if persists:
            response.success = False
            response.message = f"refused: {persists}"
            self.get_logger().warn(f"{api.RESET_FAULT.name} {response.message}")
            return response
        response.success = True
        response.message = (f"fault '{self._fault_kind}' cleared; the safe pressure until the "
                            "next iteration boundary, then a lead-in and learning from the last "
                            "finished iteration")
        self.get_logger().info(f"{api.RESET_FAULT.name}: {response.message}")
        self._set_mode("resuming", response.message)
        return response

    def _fault_persists(self) -> str:
        if self._fault_kind == "plant" and self._plant_fault:
            return f"the plant still reports a fault: {self._plant_fault}"
        if self._last_valid_ns is None or \
                time.monotonic_ns() - self._last_valid_ns >= self._watchdog_ns:
            return f"no valid state for {self.watchdog_timeout_s:g} s"
        if abs(self._last_x1) >= self.safety.position_limit or \
                abs(self._last_x2) >= self.safety.velocity_limit:
            return (f"the state ({self._last_x1!r} m, {self._last_x2!r} m/s) is still at or "
                    f"past a constraint (|x1| < {self.safety.position_limit:g} m, "
                    f"|x2| < {self.safety.velocity_limit:g} m/s)")
        return ""

    def _command_safe(self) -> None:
        """The safe pressure, stamped as the newest sample answered: the plant takes it as a
        new answer to that sample (interface, "What a plant must do")."""
        self._last_safe_ns = time.monotonic_ns()
        self._answer(self._last_t_ns, self.safe_pressure)

    def _check_watchdog(self) -> None:
        if not self._gate_open or self._last_valid_ns is None or self.mode == "done":
            return
        now = time.monotonic_ns()
        silence = now - self._last_valid_ns
        if silence < self._watchdog_ns:
            return
        if self.mode == "running":
            self.watchdog_trips += 1
            reason = (f"no valid {api.STATE.name} for {silence * 1e-9:.3f} s (watchdog.timeout "
                      f"{self.watchdog_timeout_s:g} s; last accepted stamp {self._last_t_ns} ns, "
                      f"{self.rejections.total} rejected so far)")
            self.get_logger().error(f"WATCHDOG: {reason}; commanding the safe pressure "
                                    f"{self.safe_pressure:g} Pa")
            self._set_mode("watchdog", reason)
            self._command_safe()
        elif now - self._last_safe_ns >= self._watchdog_ns:
            self._command_safe()

    def _on_plant_status(self, msg: Any) -> None:
        for status in msg.status:
            if status.level == _PLANT_FAULT_LEVEL:
                self._plant_fault = status.message or status.name
                if self.mode not in ("waiting", "done"):
                    self._latch("plant", f"the plant reports: {self._plant_fault}")
                return
        self._plant_fault = ""

    def _on_reference_liveliness(self, info: Any) -> None:
        """pm_reference's liveliness: lost -> the watchdog's safe pressure until it returns.

        Not a latched fault: the controller does not need the node per sample (it has the
        latched trajectory), and a liveliness blip on a starved machine must not end a trial.
        """
        self._reference_alive = info.alive_count > 0
        if not self._reference_alive and self.mode == "running":
            self.watchdog_trips += 1
            reason = (f"{api.REFERENCE_TRAJECTORY.name}'s publisher (pm_reference) lost its "
                      "liveliness: the node died or stalls")
            self.get_logger().error(f"WATCHDOG: {reason}; commanding the safe pressure "
                                    f"{self.safe_pressure:g} Pa until it is back")
            self._set_mode("watchdog", reason)
            self._command_safe()
        elif self._reference_alive and self.mode == "watchdog" and self._last_valid_ns \
                is not None and time.monotonic_ns() - self._last_valid_ns < self._watchdog_ns:
            self.get_logger().info("pm_reference's liveliness is back")
            self._set_mode("running", "pm_reference's liveliness returned")

    def _on_reference_incompatible(self, info: Any) -> None:
        self.get_logger().error(
            f"{api.REFERENCE_TRAJECTORY.name}: the publisher's QoS is incompatible "
            f"(policy {info.last_policy_kind}); most likely pm_reference's liveliness.lease is "
            f"longer than this node's watchdog.timeout = {self.watchdog_timeout_s:g} s: set it "
            "to at most the watchdog deadline")

    def _publish_status(self) -> None:
        status = DiagnosticStatus()
        status.name = f"{CONTROLLER_NODE}: safety"
        status.hardware_id = CONTROLLER_NODE
        status.level = _LEVELS[self.mode]
        status.message = f"{self.mode}: {self.reason}"
        values = [("mode", self.mode), ("reason", self.reason), ("fault_kind", self._fault_kind),
                  ("safe_pressure_pa", repr(self.safe_pressure)),
                  ("watchdog_timeout_s", repr(self.watchdog_timeout_s)),
                  ("watchdog_trips", str(self.watchdog_trips)),
                  ("faults_latched", str(self.faults_latched)),
                  ("rejected_total", str(self.rejections.total)),
                  ("missing_samples_total", str(self.missing_samples)),
                  ("learned_iterations",
                   str(self.law.completed_iterations if self.law is not None else 0)),
                  ("resumed_sha256", self.resumed_sha256)]
        values += [(f"rejected_{rule}", str(count))
                   for rule, count in self.rejections.counts.items()]
        status.values = [KeyValue(key=k, value=v) for k, v in values]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self._status_pub.publish(msg)

    # -- runtime parameters -------------------------------------------------------
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        try:
            scenario = runtime_change(self._pending_scenario or self.scenario, changes,
                                      getattr(self, "reference", None), self.dt_ns * 1e-9)
        except (ScenarioError, ValueError) as exc:
            reason = f"refused {describe_changes(changes.items())}: {exc}"
            self.get_logger().warn(reason)
            return SetParametersResult(successful=False, reason=reason)
        if self.law is None:
            self.scenario = scenario
            self.settings = scenario.controller()
            self._scenario_yaml = scenario.to_yaml()
            when = "at start"
        else:
            self._pending_scenario = scenario
            when = "at the next iteration boundary"
        reason = f"accepted {describe_changes(changes.items())}: applied {when}"
        self.get_logger().info(reason)
        return SetParametersResult(successful=True, reason=reason)

    def close(self) -> None:
        """Finish pending buffer saves (called by run_node before destroy_node)."""
        self._saver.shutdown(wait=True)
        for future in self._saves:
            exc = future.exception()
            if exc is not None:
                self.get_logger().error(f"saving learning buffers failed: {exc}")


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(IlcControllerNode, args))


if __name__ == "__main__":
    main()
