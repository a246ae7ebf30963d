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

Start alone::

    python -m pm_ilc_controller.controller_node --ros-args \\
        --params-file src/pm_description/config/paper_case1.yaml
"""

from __future__ import annotations

import array
import sys
from math import isfinite
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from pm_description import interface as api
from pm_description.ros_shell import declare_extra, declare_scenario, msg_type, qos_profile, \
    run_node, set_stamp, stamp_ns
from pm_description.scenario import CONTROLLER_NODE, ScenarioError
from pm_reference.messages import message_to_trajectory

from .baselines import describe_law, make_law
from .buffers import BufferFileError, LearningBuffers
from .law import IterativeLaw, check_preconditions
from .metrics import COLUMNS, Limits, iteration_metrics

__all__ = ["IlcControllerNode", "main", "LATEST_BUFFERS"]

LATEST_BUFFERS = "latest.npz"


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
        self.p0_kpa = self.scenario.nominal_pressure / api.PA_PER_KPA
        self.dt_ns = api.sample_period_ns(self.scenario.sample_rate)
        self.limits = Limits(float(self.settings.kb1), float(self.settings.kb2),
                             self.scenario.position_limit, self.scenario.velocity_limit)
        self._scenario_yaml = self.scenario.to_yaml()
        self._initial_buffers = self._load_resume_buffers()

        self._command_pub = self.create_publisher(
            msg_type(api.PRESSURE_COMMAND), api.PRESSURE_COMMAND.name,
            qos_profile(api.PRESSURE_COMMAND))
        self._state_pub = self.create_publisher(
            msg_type(api.CONTROLLER_STATE), api.CONTROLLER_STATE.name,
            qos_profile(api.CONTROLLER_STATE))
        self._summary_pub = self.create_publisher(
            DiagnosticArray, api.ITERATION_SUMMARY.name, qos_profile(api.ITERATION_SUMMARY))

        self._command = msg_type(api.PRESSURE_COMMAND)()
        self._command.header.frame_id = api.PRESSURE_FRAME
        self._law_msg = msg_type(api.CONTROLLER_STATE)()
        self._law_msg.name = [field[0] for field in api.CONTROLLER_STATE_FIELDS]
        self._law_msg.position = array.array("d", [0.0] * len(api.CONTROLLER_STATE_FIELDS))
        # The setter stores a copy: update the array the message holds, in place.
        self._law_values = self._law_msg.position

        self.law: IterativeLaw | None = None
        self._pending: Any = None
        self._gate_open = False
        self._gate_timer = self.create_timer(0.01, self._release_pending,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._last_n: int | None = None
        self._iteration_index: int | None = None  # 0-based learning iteration in progress
        self.missing_samples = 0
        self.rejected_samples = 0
        self._saver = ThreadPoolExecutor(max_workers=1, thread_name_prefix="buffer_saver")
        self._saves: list[Future[Any]] = []

        self.create_subscription(msg_type(api.REFERENCE_TRAJECTORY), api.REFERENCE_TRAJECTORY.name,
                                 self._on_reference, qos_profile(api.REFERENCE_TRAJECTORY))
        self.create_subscription(msg_type(api.STATE), api.STATE.name, self._on_state,
                                 qos_profile(api.LOOP_CONSUMER_QOS))
        self.get_logger().info(f"controller.law = {self.settings.law}: "
                               f"{describe_law(self.settings)}; "
                               f"waiting for {api.REFERENCE_TRAJECTORY.name}")

    # -- start-up -----------------------------------------------------------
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
        self.get_logger().info(f"resuming from {path}: {buffers.iteration} iterations learned")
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
        self.iteration_offset = initial.iteration
        self.t0_ns = t0_ns
        self.samples = reference.samples
        self._ref = (reference.x1.tolist(), reference.x2.tolist(), reference.x2_dot.tolist())
        self._lead = ((lead.x1.tolist(), lead.x2.tolist(), lead.x2_dot.tolist())
                      if lead is not None else ([], [], []))
        self._lead_samples = lead.samples if lead is not None else 0
        n = reference.samples
        self._trace = {name: np.zeros(n) for name in ("x1", "x2", "e1", "e2", "gamma2", "u")}
        self._trace_arrays = tuple(self._trace[name] for name in
                                   ("x1", "x2", "e1", "e2", "gamma2", "u"))
        self._barrier_samples = 0
        self.get_logger().info(
            f"reference: {n} samples per period, lead-in {self._lead_samples} samples, "
            f"learning from t0 = {t0_ns * 1e-9:.3f} s"
            + (f", resuming after iteration {self.iteration_offset}" if self.iteration_offset else ""))
        self._release_pending()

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
        if self._pending is not None:
            pending, self._pending = self._pending, None
            self._on_state(pending)

    # -- the 1 kHz path -------------------------------------------------------
    def _on_state(self, msg: Any) -> None:
        if not self._gate_open:
            self._pending = msg
            self._release_pending()
            return
        law = self.law
        t_ns = stamp_ns(msg.header.stamp)
        n, off_grid = divmod(t_ns - self.t0_ns, self.dt_ns)
        if off_grid or (self._last_n is not None and n <= self._last_n):
            self.rejected_samples += 1
            return
        x1 = msg.position[0]
        x2 = msg.velocity[0]
        if not (isfinite(x1) and isfinite(x2)):
            # Never into the law or the buffers; the plant gets the safe pressure P0.
            self.rejected_samples += 1
            if self.rejected_samples == 1:
                self.get_logger().error(f"non-finite state ({x1!r} m, {x2!r} m/s) at {t_ns} ns "
                                        "rejected: commanding P0 (counted from now on)")
            self._answer(t_ns, 0.0)
            return
        self._last_n = n
        values = self._law_values
        if n < 0:
            m = self._lead_samples + n
            if m < 0:
                m = 0
            lx1, lx2, lacc = self._lead
            out = law.alignment_step(x1, x2, lx1[m], lx2[m], lacc[m])
            values[0] = 0.0
            values[1] = float(m)
        else:
            i, k = divmod(n, self.samples)
            if self.trial_iterations and i >= self.trial_iterations:
                self._answer(t_ns, 0.0)
                return
            if law.in_iteration and i != self._iteration_index:
                self._close_iteration(law, t_ns)
            if not law.in_iteration:
                law.start_iteration()
                self._iteration_index = i
                self._barrier_samples = 0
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
            values[0] = float(i + 1 + self.iteration_offset)
            values[1] = float(k)
        self._answer(t_ns, out.u)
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
        set_stamp(self._law_msg.header.stamp, t_ns)
        self._state_pub.publish(self._law_msg)
        if n >= 0 and law.visited == self.samples:
            self._close_iteration(law, t_ns)

    def _answer(self, t_ns: int, u_kpa: float) -> None:
        command = self._command
        command.fluid_pressure = (self.p0_kpa + u_kpa) * api.PA_PER_KPA
        set_stamp(command.header.stamp, t_ns)
        self._command_pub.publish(command)

    # -- iteration boundaries ---------------------------------------------------
    def _close_iteration(self, law: IterativeLaw, t_ns: int) -> None:
        if law.visited < self.samples:
            self.missing_samples += law.hold_until(self.samples)
        buffers = law.finish_iteration()
        iteration = buffers.iteration
        if self.buffer_dir is not None:
            self._saves = [f for f in self._saves if not f.done()]
            self._saves.append(self._saver.submit(self._save, buffers, self.buffer_dir))
        row = iteration_metrics(self._trace, self.limits, iteration)
        self._publish_summary(row, t_ns)

    @staticmethod
    def _save(buffers: LearningBuffers, folder: Path) -> None:
        buffers.save(folder / f"iteration_{buffers.iteration:04d}.npz")
        buffers.save(folder / LATEST_BUFFERS)

    def _publish_summary(self, row: dict[str, Any], t_ns: int) -> None:
        status = DiagnosticStatus()
        status.name = f"{CONTROLLER_NODE}: iteration"
        status.hardware_id = CONTROLLER_NODE
        barrier = self._barrier_samples
        status.level = DiagnosticStatus.WARN if barrier or self.missing_samples else \
            DiagnosticStatus.OK
        status.message = (f"iteration {row['iteration']}: rms e1 {row['rms_e1']:.3e} m, "
                          f"max|gamma2|/kb2 {row['max_gamma2'] / self.limits.kb2:.3f}")
        status.values = [KeyValue(key=name, value=str(row[name]) if name == "iteration"
                                  else repr(float(row[name]))) for name, *_ in COLUMNS]
        status.values.append(KeyValue(key="barrier_samples", value=str(barrier)))
        status.values.append(KeyValue(key="missing_samples_total", value=str(self.missing_samples)))
        status.values.append(KeyValue(key="rejected_samples_total",
                                      value=str(self.rejected_samples)))
        summary = DiagnosticArray()
        set_stamp(summary.header.stamp, t_ns)
        summary.status = [status]
        self._summary_pub.publish(summary)
        self.get_logger().info(status.message)
        if self.trial_iterations and row["iteration"] - self.iteration_offset == \
                self.trial_iterations:
            self.get_logger().info(f"trial complete: {self.trial_iterations} iterations")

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
