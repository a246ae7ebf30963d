"""A plant written from docs/interface.md alone drives the real reference and controller.

The page is tested the way a rig builder uses it: :class:`MinimalPlant` below
follows only "Writing a plant: the rules in full" and "What a plant must do"
(start gate, lockstep protocol, stamps, trial end from ``reference_trajectory``,
the command subscriber's depth, frame and names, initial state, and the benchmark
model (2) integrated as the page states it, B(t) and K(t) on the plant's own
time base).  It imports neither pm_sim_node nor ``pm_description.plant``: the
scenario gives it numbers only.  Its lockstep trial with pm_reference and
pm_ilc_controller (real processes) commands exactly what the offline run
(:func:`pm_ilc_controller.simulation.simulate`) does, for two iterations.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
# The imports below need rclpy, so they follow the skip (E402).
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from pm_description import interface as api  # noqa: E402
from pm_description.scenario import Scenario, load_scenario  # noqa: E402
from pm_ilc_controller.simulation import simulate  # noqa: E402
from pm_ros_common.qos import msg_type, qos_profile  # noqa: E402
from pm_ros_common.stamps import stamp_ns  # noqa: E402
from support.node_processes import PARAMS, Process  # noqa: E402

pytestmark = pytest.mark.ros

ITERATIONS = 2


def set_stamp(stamp: Any, t_ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(t_ns, api.NANOSECONDS_PER_SECOND)


class BenchmarkModel:
    """Model (2) with the scenario's coefficients, RK4 as the interface page states it."""

    def __init__(self, scenario: Scenario, x1: float, x2: float) -> None:
        get = scenario.get
        self.coefficient = {name: float(get(f"plant.benchmark.{name}")) for name in (
            "damping_inflation_mean", "damping_inflation_amplitude", "damping_deflation_mean",
            "damping_deflation_amplitude", "stiffness_low_pressure_mean",
            "stiffness_low_pressure_amplitude", "stiffness_high_pressure_mean",
            "stiffness_high_pressure_amplitude", "variation_frequency", "a", "b", "c",
            "stiffness_switch_pressure_kpa")}
        self.p0_pa = float(get("nominal_pressure"))
        self.valve = (float(get("valve.min_pressure")), float(get("valve.max_pressure")))
        self.substeps = int(get("plant.substeps"))
        self.dt = 1.0 / float(get("sample_rate"))
        self.x1, self.x2 = x1, x2
        self.k = 0                       # samples stepped: t = k dt
        self.inflating, self.previous_u = True, 0.0

    def u_of(self, pressure_pa: float) -> float:
        low, high = self.valve
        return min(max(pressure_pa, low), high) / 1000.0 - self.p0_pa / 1000.0

    def step(self, u: float) -> None:
        c = self.coefficient
        if u > self.previous_u:
            self.inflating = True
        elif u < self.previous_u:
            self.inflating = False
        self.previous_u = u
        branch = "inflation" if self.inflating else "deflation"
        b_mean, b_amp = c[f"damping_{branch}_mean"], c[f"damping_{branch}_amplitude"]
        level = "high" if self.p0_pa / 1000.0 + u > c["stiffness_switch_pressure_kpa"] else "low"
        k_mean, k_amp = (c[f"stiffness_{level}_pressure_mean"],
                         c[f"stiffness_{level}_pressure_amplitude"])
        omega, a, b, cc = 2.0 * math.pi * c["variation_frequency"], c["a"], c["b"], c["c"]

        def f(t: float, x1: float, x2: float) -> float:
            s = math.sin(omega * t)
            return -(k_mean + k_amp * s) * x1 - (b_mean + b_amp * s) * x2 + (a * x2 + b * x1
                                                                             + cc) * u

        h = self.dt / self.substeps
        x1, x2, t = self.x1, self.x2, self.k * self.dt
        for _ in range(self.substeps):
            a1 = f(t, x1, x2)
            y2 = x2 + 0.5 * h * a1
            a2 = f(t + 0.5 * h, x1 + 0.5 * h * x2, y2)
            z2 = x2 + 0.5 * h * a2
            a3 = f(t + 0.5 * h, x1 + 0.5 * h * y2, z2)
            w2 = x2 + h * a3
            a4 = f(t + h, x1 + h * z2, w2)
            x1 = x1 + h / 6.0 * (x2 + 2.0 * y2 + 2.0 * z2 + w2)
            x2 = x2 + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            t = t + h
        self.x1, self.x2 = x1, x2
        self.k += 1


class MinimalPlant:
    """A lockstep plant from the page's rules: gate, answer to the awaited stamp, end."""

    def __init__(self, context: Any, scenario: Scenario, min_subscribers: int) -> None:
        self.node = Node("minimal_plant", context=context)
        node = self.node
        self.dt_ns = api.sample_period_ns(scenario.sample_rate)
        position, velocity = self._initial_state(scenario)
        self.model = BenchmarkModel(scenario, position, velocity)
        self.min_subscribers = min_subscribers
        self.state_pub = node.create_publisher(msg_type(api.STATE), api.STATE.name,
                                               qos_profile(api.STATE))
        self.pressure_pub = node.create_publisher(msg_type(api.PRESSURE), api.PRESSURE.name,
                                                  qos_profile(api.PRESSURE))
        self.status_pub = node.create_publisher(DiagnosticArray, api.SIM_STATUS.name,
                                                qos_profile(api.SIM_STATUS))
        # lockstep: the contract's depth, not 1 (a replacement command must not push out
        # the answer the plant waits for)
        self.command_sub = node.create_subscription(
            msg_type(api.PRESSURE_COMMAND), api.PRESSURE_COMMAND.name, self._on_command,
            qos_profile(api.PRESSURE_COMMAND))
        node.create_subscription(msg_type(api.REFERENCE_TRAJECTORY),
                                 api.REFERENCE_TRAJECTORY.name, self._on_trajectory,
                                 qos_profile(api.REFERENCE_TRAJECTORY))
        self.held_pa = self.model.p0_pa           # the valve at P0 before the first command
        self.k = -1
        self.t_end_ns: int | None = None
        self.t0_ns: int | None = None
        self.commands: dict[int, float] = {}       # stamp -> the answer the plant stepped on
        self.stale = 0
        self.complete = False

    @staticmethod
    def _initial_state(scenario: Scenario) -> tuple[float, float]:
        mode = scenario.get("initial_state.mode")
        if mode == "on_orbit":        # the reference's first point, x_r(0)
            reference = scenario.reference()
            return float(reference.x1[0]), float(reference.x2[0])
        if mode == "rest":
            return 0.0, 0.0
        return (float(scenario.get("initial_state.position")),
                float(scenario.get("initial_state.velocity")))

    def gate_open(self) -> bool:
        return (self.state_pub.get_subscription_count() >= self.min_subscribers
                and self.command_sub.get_publisher_count() >= 1)

    def publish(self, k: int) -> None:
        """Pressure (held), then joint_states of sample k, stamped k dt (epoch 0)."""
        self.k = k
        t = k * self.dt_ns
        pressure = msg_type(api.PRESSURE)()
        set_stamp(pressure.header.stamp, t)
        pressure.header.frame_id = api.PRESSURE_FRAME
        pressure.fluid_pressure = self.held_pa
        self.pressure_pub.publish(pressure)
        state = msg_type(api.STATE)()
        set_stamp(state.header.stamp, t)
        state.name = [api.JOINT_NAME]
        state.position, state.velocity = [self.model.x1], [self.model.x2]
        self.state_pub.publish(state)

    def _on_trajectory(self, msg: Any) -> None:
        if self.t0_ns is None:
            samples = sum(1 for p in msg.points if stamp_ns(p.time_from_start) >= 0)
            self.t0_ns = stamp_ns(msg.header.stamp)
            self.t_end_ns = self.t0_ns + ITERATIONS * samples * self.dt_ns

    def _on_command(self, msg: Any) -> None:
        t = stamp_ns(msg.header.stamp)
        if self.complete or self.k < 0 or t != self.k * self.dt_ns:
            self.stale += 1               # not the awaited stamp: stale
            return
        self.commands[t] = msg.fluid_pressure
        u = self.model.u_of(msg.fluid_pressure)
        self.held_pa = (self.model.p0_pa / 1000.0 + u) * 1000.0
        self.model.step(u)
        k = self.k + 1
        if self.t_end_ns is not None and k * self.dt_ns >= self.t_end_ns:
            self.complete = True
            self.publish_status()
            return
        self.publish(k)

    def publish_status(self) -> None:
        status = DiagnosticStatus(level=bytes([api.LEVEL_OK]), name="minimal_plant",
                                  message="trial complete" if self.complete else "running")
        status.values = [KeyValue(key="samples_published", value=str(self.k + 1)),
                         KeyValue(key="stale_commands", value=str(self.stale)),
                         KeyValue(key="trial_complete", value=str(self.complete).lower())]
        msg = DiagnosticArray()
        set_stamp(msg.header.stamp, max(self.k, 0) * self.dt_ns)
        msg.status = [status]
        self.status_pub.publish(msg)


def test_a_plant_written_from_the_interface_page_runs_the_offline_trial(
        context: Any, tmp_path: Path):
    scenario = load_scenario(PARAMS)
    plant = MinimalPlant(context, scenario, min_subscribers=2)   # controller, reference
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(plant.node)
    params = ["--ros-args", "--params-file", str(PARAMS)]
    procs = [Process("pm_reference.reference_node", params, tmp_path),
             Process("pm_ilc_controller.controller_node", params + [
                 "-p", "clock_mode:=lockstep", "-p", "watchdog.timeout:=1.0",
                 "-p", f"trial.iterations:={ITERATIONS}",
                 "-p", f"buffers.directory:={tmp_path / 'buffers'}",
                 "-p", "start.min_command_subscribers:=1"], tmp_path)]

    def spin_until(condition, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            for p in procs:
                if p.proc.poll() is not None:
                    pytest.fail(f"{what}: a node exited with {p.proc.returncode}:\n{p.output()}")
            if time.monotonic() > deadline:
                logs = "\n".join(p.output()[-3000:] for p in procs)
                pytest.fail(f"timed out after {timeout} s waiting for {what} (sample "
                            f"{plant.k}, stale {plant.stale})\n{logs}")
            executor.spin_once(timeout_sec=0.01)

    try:
        spin_until(plant.gate_open, 60.0, "the start gate")
        plant.publish(0)
        spin_until(lambda: plant.complete, 300.0, "the trial end")
    finally:
        for p in procs:
            p.stop()
        executor.shutdown(timeout_sec=1.0)
        plant.node.destroy_node()

    offline = simulate(scenario, ITERATIONS)
    assert not offline.lead_in       # on the orbit from sample 0: t0 is sample 0
    n = offline.samples
    t0 = plant.t0_ns
    assert t0 is not None
    learning = [t0 + j * plant.dt_ns for j in range(ITERATIONS * n)]
    # every sample up to the end answered once, nothing past t_end
    assert t0 == 0 and sorted(plant.commands) == learning
    p0_kpa = scenario.nominal_pressure / 1000.0
    u = np.array([plant.commands[t] / 1000.0 - p0_kpa for t in learning]).reshape(ITERATIONS, n)
    assert np.max(np.abs(u - offline.signals["u"])) < 1e-9
    assert np.max(np.abs(u[1] - u[0])) > 1e-3        # it learned: iteration 2 is not 1's
