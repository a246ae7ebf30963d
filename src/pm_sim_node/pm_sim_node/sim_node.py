r"""pm_sim: the pneumatic-muscle plant of a scenario as a ROS 2 node.

Topics (:mod:`pm_description.interface`): pub ``joint_states`` (sample k, stamp
``epoch + k dt``: measured x1 [m], x2 [m/s] with the scenario's noise), ``pressure``
(the held absolute pressure [Pa] ``P0 + u`` over the interval that ended at sample
k; same stamp), ``/clock`` (lockstep: ``t_k``, first), ``pm_sim/true_joint_states``
(noise on: the plant state) and ``sim_status`` (1 Hz, at the end, on close); sub
``pressure_command`` (absolute [Pa], stamped with the state it answers) and
``reference_trajectory`` (latched: t0 and the period give the trial end).

Parameters: the scenario's shared and ``pm_sim`` sections, ``start.*``,
``trial.iterations``, ``clock_mode``, ``lockstep.stall_warning``, ``realtime.*`` and
``safe_pressure`` (descriptions and defaults: :mod:`.plant_side`). One commander: while
a second publisher is matched on ``pressure_command`` every command is refused (the safe
pressure instead) and ``sim_status`` is ERROR naming the publishers; a non-finite
command is refused and counted. The loop's decisions and counts are :mod:`.plant_loop`'s
(pure). The plant steps as the offline run (:func:`pm_ilc_controller.simulation.simulate`):
``PlantSimulator`` with ``dt = reference.dt``, one noise draw per sample from the same
seeded generator. Stamps ``epoch + k dt_ns``, the epoch the start's wall time rounded up
to the grid; lockstep: the answer to ``t_k`` steps the plant and publishes k+1; realtime:
a thread ticks on monotonic deadlines, holds the newest.

Start it alone: ``python -m pm_sim_node.sim_node --ros-args --params-file
src/pm_description/config/paper_case1.yaml -p clock_mode:=realtime``; composed with the
controller: :mod:`pm_bringup.loop_host`.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Callable

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray
from pm_description.interface import (CLOCK, LOOP_CONSUMER_QOS, PA_PER_KPA, PRESSURE_COMMAND,
                                      STATE, command_to_pressure, sample_period_ns)
from pm_description.plant import PlantSimulator
from pm_description.scenario import SIM_NODE, ScenarioError
from pm_description.trajectory import TrajectoryError
from pm_ros_common.diagnostics import diagnostic_array
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_scenario, freeze_parameters
from pm_ros_common.qos import msg_type, qos_profile
from pm_ros_common.realtime import set_thread_timer_slack
from pm_ros_common.cdr import tee
from pm_ros_common.serialization import cdr_template

from .plant_loop import CLOCK_MODES, LockstepLoop, RealtimeLoop, check_sim_settings
from .plant_side import (PlantTopics, declare_plant_start, declare_sim_settings, take_reference,
                         true_state_topic, wall_timers)

__all__ = ["PmSimNode", "main", "CLOCK_MODES"]


class PmSimNode(Node):
    """The plant simulator node ``pm_sim`` (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(SIM_NODE)
        try:
            scenario = declare_scenario(self, SIM_NODE)
            self._start = declare_plant_start(self, SIM_NODE)
            mode, stall_warning, spin_us, safe_pa, timeout_s = declare_sim_settings(self,
                                                                                    scenario)
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ScenarioError(f"{SIM_NODE}: {exc}") from None
        try:
            reference, dt_ns = scenario.reference(), sample_period_ns(scenario.sample_rate)
        except (TrajectoryError, ValueError) as exc:
            raise ScenarioError(f"{SIM_NODE}: {exc}") from None
        check_sim_settings(SIM_NODE, mode, stall_warning, spin_us, dt_ns, timeout_s)
        freeze_parameters(self)    # read once, here: `ros2 param set` is refused, not lost
        self._spin_window_ns = int(round(spin_us * 1000.0))
        plant, noise = scenario.plant(), scenario.noise()
        x1_0, x2_0 = scenario.initial_state(reference)
        self._realtime, self._dt_ns = mode == "realtime", dt_ns
        self._limits = (scenario.position_limit, scenario.velocity_limit)
        self._held_pa = scenario.nominal_pressure
        self._p0_kpa = self._held_pa / PA_PER_KPA
        applied = scenario.valve().applied_command  # range clip + Pa -> kPa
        self._loop: LockstepLoop | RealtimeLoop = (
            RealtimeLoop(dt_ns, applied) if self._realtime
            else LockstepLoop(dt_ns, applied, float(stall_warning)))
        if self._realtime:
            self._loop.set_command_timeout(int(round(timeout_s * 1e9)), applied(safe_pa))
        # The offline run's plant: dt = reference.dt, t_k = k dt from 0.
        self._sim = PlantSimulator(plant, reference.dt, x1_0, x2_0, substeps=scenario.substeps)
        self._noise: Callable[[], tuple[float, float]] = noise.source()
        self._stop, self._status_lock = threading.Event(), threading.Lock()
        self._thread: threading.Thread | None = None
        self._topics = topics = PlantTopics(
            self, self._on_command_realtime if self._realtime else self._on_command_lockstep,
            self._on_reference_trajectory,
            # realtime: the newest command only (zero-order hold); lockstep: one valid
            # command is in flight, and a deeper queue lets stale ones be counted.
            LOOP_CONSUMER_QOS if self._realtime else PRESSURE_COMMAND)
        self._state_cdr, self._pressure_cdr = topics.state_cdr, topics.pressure_cdr
        self._true_cdr, self._publish_true = true_state_topic(self, topics, noise.enabled)
        topics.safe_pa, topics.on_alarm = safe_pa, self._publish_status
        self._clock_cdr = cdr_template(msg_type(CLOCK)(), ())
        self._sent = (b"", b"", b"")      # the last sample's (clock, pressure, state) bytes
        self._clock_pub = (None if self._realtime else
                           self.create_publisher(msg_type(CLOCK), CLOCK.name, qos_profile(CLOCK)))
        self._command, self._loop_on_command = topics.command, self._loop.on_command  # bound once
        self._pressure_pub = pressure_pub = topics.pressure_pub
        self._publish_pressure = pressure_pub.publish
        self._publish_state = topics.state_pub.publish   # composed: .compose tees it
        self._publish_clock = None if self._clock_pub is None else self._clock_pub.publish
        self._start_timer, wall = wall_timers(self, self._try_start, self._publish_status)
        if not self._realtime:
            self.create_timer(min(0.1, stall_warning / 5.0), self._check_stall, clock=wall)
        self.get_logger().info(
            f"clock_mode {mode}; plant '{plant.name}' (substeps {scenario.substeps}); "
            f"x(0) = ({x1_0:.9g} m, {x2_0:.9g} m/s) [{scenario.get('initial_state.mode')}]; "
            f"dt = {dt_ns} ns; noise std ({noise.position_std:g} m, {noise.velocity_std:g} m/s, "
            f"seed {noise.seed}); waiting for {self._start.min_subscribers} subscriber(s) on "
            f"{STATE.name}; trial.iterations = {self._start.iterations or 'forever'}")

    def _try_start(self) -> None:
        """Poll (20 ms wall) until the start gate opens, then sample 0."""
        if not self._topics.gate_open(self._start):
            return
        self._start_timer.cancel()
        ros_now = self.get_clock().now().nanoseconds
        mono_now = time.monotonic_ns()
        dt = self._dt_ns
        epoch = -(-ros_now // dt) * dt + dt   # next grid point, at least one dt ahead
        self._loop.start(epoch)    # lockstep too: the trial's time, so its bag is dated
        if not self._realtime:
            self._publish_sample(0)
            return
        # CPython's default GIL switch interval (5 ms) is kept: 100 us made ticks far later.
        self._thread = threading.Thread(target=self._realtime_loop,
                                        args=(mono_now + (epoch - ros_now),),
                                        name="pm_sim_realtime", daemon=True)
        self._thread.start()

    def _publish_sample(self, k: int) -> None:
        """Publish sample k: /clock (lockstep), pressure, then the measured state."""
        loop = self._loop
        t = loop.publishing(k)     # before the state goes out: its answer may come at once
        # /clock and pressure are published only when matched: a volatile topic's sample
        # reaches no one while no reader is matched, so skipping it then changes nothing
        # seen, and saves its write (the counts are one cheap C call).
        clock = b""
        if self._publish_clock is not None and self._clock_pub.get_subscription_count():
            clock = self._clock_cdr.pack(t, ())
            self._publish_clock(clock)
        n1, n2 = self._noise()
        x1, x2 = self._sim.x1, self._sim.x2
        state = self._state_cdr.pack(t, (x1 + n1, x2 + n2))
        pressure = b""
        if self._pressure_pub.get_subscription_count():
            pressure = self._pressure_cdr.pack1(t, self._held_pa)
            self._publish_pressure(pressure)
        if self._true_cdr is not None:    # noise on: joint_states is not the plant's state
            self._publish_true(self._true_cdr.pack(t, (x1, x2)))
        self._sent = (clock, pressure, state)
        loop.mark_sent(k, time.monotonic_ns())
        self._publish_state(state)

    def _on_command_lockstep(self, data: bytes) -> None:
        """Step the plant on the answer to the awaited stamp and publish the next sample."""
        command = self._command(data, self._loop)   # None: undecodable, counted
        u = None if command is None else self._loop_on_command(command[0], command[1],
                                                               time.monotonic_ns())
        if u is None:
            return
        self._held_pa = command_to_pressure(u, self._p0_kpa)
        self._sim.step(u)
        k = self._loop.k + 1
        if self._loop.at_end(k):
            self._finish(k)
            return
        self._publish_sample(k)

    def _check_stall(self) -> None:
        """Warn once per stall and resend the awaited sample (also to a restarted controller)."""
        loop = self._loop
        resend, stalled_s = loop.check_stall(time.monotonic_ns(),
                                             self._topics.command_sub.get_publisher_count())
        if resend:
            self.get_logger().info(f"{loop.resend_reason}: resending sample {loop.k} (stamp "
                                   f"{loop.await_ns} ns)")
            clock, pressure, state = self._sent
            if clock:
                self._publish_clock(clock)
            if pressure:
                self._publish_pressure(pressure)
            self._publish_state(state)
        if stalled_s:
            subscribers = self._topics.state_pub.get_subscription_count()
            self.get_logger().warn(loop.stall_text(self._start, stalled_s, subscribers))

    def _on_command_realtime(self, data: bytes) -> None:
        """Hold the newest command (the loop thread applies it at the next tick)."""
        command = self._command(data, self._loop)   # None: undecodable, counted
        if command is not None:
            self._loop_on_command(command[0], command[1], time.monotonic_ns())

    def _realtime_loop(self, start_ns: int) -> None:
        """Tick at ``start + k dt`` (monotonic): hold the latest command, step, publish k."""
        try:
            self._run_realtime(start_ns)
        except Exception as exc:  # noqa: BLE001 - a shut-down context ends the loop quietly
            if rclpy.ok(context=self.context) and not self._stop.is_set():
                self.get_logger().error(f"realtime loop stopped: {exc!r}")

    def _run_realtime(self, start_ns: int) -> None:
        dt, window, p0_kpa = self._dt_ns, self._spin_window_ns, self._p0_kpa
        stop, monotonic_ns, sleep = self._stop, time.monotonic_ns, time.sleep
        sim_step, sim_hold = self._sim.step, self._sim.hold
        tick, at_end = self._loop.tick, self._loop.at_end
        set_thread_timer_slack()   # 1 us: the loop sleeps up to each deadline
        k = 0
        while not stop.is_set():
            deadline = start_ns + k * dt
            remaining = deadline - monotonic_ns()
            if remaining > window:
                sleep((remaining - window) * 1e-9)
            while monotonic_ns() < deadline:
                sleep(0)          # (only with a spin window) releases the GIL while spinning
            u = tick(k, deadline, monotonic_ns())
            if u is not None:
                self._held_pa = command_to_pressure(u, p0_kpa)
                sim_step(u)
            elif k > 0:
                sim_hold()        # the plant waits where it started until the controller
            if k > 0 and at_end(k):   # takes over (as a rig at rest): time runs, no motion
                self._finish(k)
                return
            self._publish_sample(k)
            k += 1

    def _finish(self, k: int) -> None:
        """End the trial: sample k would be at t_end; publish nothing more."""
        self._loop.finish()
        self.get_logger().info(self._loop.completion_text(k))
        self._publish_status()

    def _on_reference_trajectory(self, data: bytes) -> None:
        """Learn t0 and T from the latched trajectory: the trial ends at t0 + iterations T."""
        take_reference(self, data, self._topics, self._loop, self._dt_ns, self._start.iterations,
                       self._limits)

    def _status_message(self) -> DiagnosticArray:
        loop = self._loop
        stamp = (self.get_clock().now().nanoseconds if self._realtime
                 else loop.epoch_ns + max(loop.k, 0) * self._dt_ns)
        return diagnostic_array(stamp, SIM_NODE, SIM_NODE, loop.status_level(),
                                loop.status_message(self._start),
                                loop.status_values(repr(self._sim.t)))

    def _publish_status(self) -> None:
        """Publish ``sim_status`` (timer thread or loop thread; serialized)."""
        with self._status_lock:
            self._topics.status_pub.publish(self._status_message())

    def compose(self, state_sink: Callable[[bytes], None],
                ready: Callable[[], bool] | None = None) -> Callable[[bytes], None]:
        """Composed host: each state also to ``state_sink``; return the command handler.

        joint_states is still published first; DDS commands are then only judged;
        sample 0 waits for ``ready()`` too.
        """
        self._publish_state = tee(self._topics.state_pub.publish, state_sink)
        self._topics.host_ready = ready
        self._topics.take_commands_in_process(self._loop)
        return self._on_command_realtime if self._realtime else self._on_command_lockstep

    def close(self) -> None:
        """Stop the realtime loop (join) and publish a final ``sim_status``."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._loop.freeze_missing()
        if self._loop.started:
            print("[pm_sim] loop statistics at close: " + self._loop.statistics_text(),
                  file=sys.stderr, flush=True)
        if rclpy.ok(context=self.context):
            try:
                self._publish_status()
            except Exception:  # noqa: BLE001 - shutting down; the status is best effort
                pass


def main(args: list[str] | None = None) -> None:
    """Run ``python -m pm_sim_node.sim_node --ros-args ...``."""
    sys.exit(run_node(PmSimNode, args))


if __name__ == "__main__":
    main()
