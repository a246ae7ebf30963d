"""pm_sim as a real process over DDS: lockstep equals the offline plant, trial end, realtime.

The test side is an rclpy node in this process playing the controller (and,
for the trial end, the reference node).  Run inside a loopback-only network
namespace: ``scripts/rosns .venv/bin/python -m pytest tests/ros/test_sim_node.py``.
The loop's decisions themselves (stale, late, missing, stalls, statistics) are
tested without ROS in tests/pure/test_plant_loop.py; these are the wiring tests.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from pm_description.interface import (CLOCK, JOINT_NAME, PRESSURE, PRESSURE_COMMAND,  # noqa: E402
                                      PRESSURE_FRAME, REFERENCE_TRAJECTORY, SIM_STATUS, STATE,
                                      command_to_pressure, pressure_to_command)
from pm_description.plant import PlantSimulator  # noqa: E402
from pm_ros_common.qos import msg_type, qos_profile  # noqa: E402
from pm_ros_common.stamps import set_stamp, stamp_ns  # noqa: E402
from pm_description.scenario import load_scenario  # noqa: E402
from pm_description.trajectory import sinusoid  # noqa: E402
from pm_ros_common.reference_codec import trajectory_to_message  # noqa: E402

from support.node_processes import DT_NS, PARAMS, Process  # noqa: E402

pytestmark = pytest.mark.ros


# --- process and graph helpers ------------------------------------------------------------

@pytest.fixture
def launch(tmp_path):
    procs: list[Process] = []

    def start(module: str, *args: str) -> Process:
        p = Process(module, list(args), tmp_path)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


def sim_args(*overrides: str) -> list[str]:
    args = ["--ros-args", "--params-file", str(PARAMS)]
    for o in overrides:
        args += ["-p", o]
    return args


@pytest.fixture
def graph(context):
    """(node, spin_until) for one test; the node is destroyed afterwards."""
    node = Node("pm_sim_test", context=context)
    # the executor run_node uses: several times cheaper per message than
    # SingleThreadedExecutor, so this process keeps up with a 1 kHz realtime sim
    executor = EventsExecutor(context=context)
    executor.add_node(node)

    def spin_until(cond: Callable[[], bool], timeout: float, what: str,
                   procs: tuple[Process, ...] = ()) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            for p in procs:
                if p.proc.poll() is not None:
                    pytest.fail(f"{what}: node exited with {p.proc.returncode}:\n{p.output()}")
            if time.monotonic() > deadline:
                logs = "\n".join(p.output() for p in procs)
                pytest.fail(f"timed out after {timeout} s waiting for {what}\n{logs}")
            executor.spin_once(timeout_sec=0.02)

    yield node, spin_until
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()


def status_values(msg) -> dict[str, str]:
    (status,) = msg.status
    assert status.name == "pm_sim" and status.hardware_id == "pm_sim"
    values = {kv.key: kv.value for kv in status.values}
    values["level"] = status.level[0]    # a byte: b'\x00' OK, b'\x01' WARN
    return values


def offline(scenario, commands_kpa: list[float], held_before_first_command: int = 0
            ) -> tuple[np.ndarray, np.ndarray]:
    """Return the true states x[0..K] of the offline plant under the given held commands.

    The first ``held_before_first_command`` samples the plant waits, clamped, for the
    controller (a realtime sim before its first command): time runs, nothing moves.
    """
    ref = scenario.reference()
    x1_0, x2_0 = scenario.initial_state(ref)
    sim = PlantSimulator(scenario.plant(), ref.dt, x1_0, x2_0, substeps=scenario.substeps)
    x1, x2 = [sim.x1], [sim.x2]
    for j, u in enumerate(commands_kpa):
        if j < held_before_first_command:
            sim.hold()
        else:
            sim.step(u)
        x1.append(sim.x1)
        x2.append(sim.x2)
    return np.array(x1), np.array(x2)


def command_sequence(k: int) -> float:
    """u_k in kPa: both K branches (switch at u = -8.536 kPa), held-equal triplets."""
    return 10.0 * math.sin(2.0 * math.pi * (k // 3) / 250.0) - 3.0


# --- lockstep -------------------------------------------------------------------------------

# Parameters the params file sets in its pm_sim section take a node prefix on the command
# line: a plain `-p name:=value` is a "/**" override, and the node's own section wins.
NOISE = ("pm_sim:plant.noise.position_std:=0.0001", "pm_sim:plant.noise.velocity_std:=0.001",
         "pm_sim:plant.noise.seed:=7", "pm_sim:plant.substeps:=2")


def test_lockstep_reproduces_the_offline_plant(launch, graph):
    node, spin_until = graph
    answered = 1500
    sim = launch("pm_sim_node.sim_node",
                 *sim_args("clock_mode:=lockstep", "start.min_subscribers:=2", *NOISE))
    scenario = load_scenario(PARAMS).with_values(
        plant__noise__position_std=0.0001, plant__noise__velocity_std=0.001,
        plant__noise__seed=7, plant__substeps=2)
    p0_kpa = scenario.nominal_pressure / 1000.0

    events: list[tuple[str, int]] = []
    states: list[tuple[int, float, float]] = []
    pressures: list[tuple[int, float, str]] = []
    statuses: list[dict[str, str]] = []
    sent_kpa: list[float] = []
    cmd_type = msg_type(PRESSURE_COMMAND)
    pub = node.create_publisher(cmd_type, PRESSURE_COMMAND.name, qos_profile(PRESSURE_COMMAND))
    cmd = cmd_type()
    stale_sent = 0

    def on_clock(msg) -> None:
        events.append(("clock", stamp_ns(msg.clock)))

    def on_pressure(msg) -> None:
        pressures.append((stamp_ns(msg.header.stamp), msg.fluid_pressure, msg.header.frame_id))

    def on_state(msg) -> None:
        nonlocal stale_sent
        t = stamp_ns(msg.header.stamp)
        events.append(("state", t))
        assert list(msg.name) == [JOINT_NAME]
        states.append((t, msg.position[0], msg.velocity[0]))
        k = len(states) - 1
        if k >= answered:
            return
        if k == 5:       # two commands with wrong stamps: counted stale, ignored
            for wrong in (t + 1, t - DT_NS):
                set_stamp(cmd.header.stamp, wrong)
                cmd.fluid_pressure = command_to_pressure(50.0, p0_kpa)
                pub.publish(cmd)
                stale_sent += 1
        if k == 7:       # bytes that are no FluidPressure: counted malformed, never applied
            for garbage in (b"\x00\x01\x00\x00", serialize_message(cmd)[:20]):
                pub.publish(garbage)
        pressure = command_to_pressure(command_sequence(k), p0_kpa)
        sent_kpa.append(pressure_to_command(pressure, p0_kpa))   # what the sim will apply
        set_stamp(cmd.header.stamp, t)
        cmd.fluid_pressure = pressure
        pub.publish(cmd)

    # events are recorded in arrival order (EventsExecutor dispatches first come, first served)
    node.create_subscription(msg_type(CLOCK), CLOCK.name, on_clock, qos_profile(CLOCK))
    node.create_subscription(msg_type(PRESSURE), PRESSURE.name, on_pressure,
                             qos_profile(PRESSURE))
    node.create_subscription(msg_type(SIM_STATUS), SIM_STATUS.name,
                             lambda m: statuses.append(status_values(m)), qos_profile(SIM_STATUS))
    state_sub = node.create_subscription(msg_type(STATE), STATE.name, on_state,
                                         qos_profile(STATE))

    # start.min_subscribers = 2: one subscriber is not enough for sample 0
    spin_until(lambda: state_sub.get_publisher_count() >= 1 and pub.get_subscription_count() >= 1,
               10.0, "the sim's joint_states publisher", (sim,))
    spin_until(lambda: bool(statuses), 5.0, "a sim_status", (sim,))
    assert not states and statuses[-1]["samples_published"] == "0"
    node.create_subscription(msg_type(STATE), STATE.name, lambda m: None, qos_profile(STATE))
    spin_until(lambda: len(states) >= 1, 10.0, "sample 0 after the second subscriber", (sim,))
    started = time.perf_counter()
    spin_until(lambda: len(states) >= answered + 1, 20.0, f"{answered + 1} states", (sim,))
    elapsed = time.perf_counter() - started
    statuses.clear()
    spin_until(lambda: bool(statuses) and statuses[-1]["samples_published"] == str(answered + 1),
               3.0, "a sim_status after the last sample", (sim,))
    spin_until(lambda: len(pressures) >= answered + 1, 2.0, "every pressure sample", (sim,))
    print(f"lockstep: {answered} samples in {elapsed:.2f} s = {answered / elapsed:.0f} Hz")

    # exactly one state per answered command (plus sample 0), stamps epoch + k dt: the epoch
    # the wall clock at sample 0 on the grid (a lockstep trial carries the time it ran)
    assert len(states) == answered + 1
    stamps = [s[0] for s in states]
    epoch = stamps[0]
    assert stamps == [epoch + k * DT_NS for k in range(answered + 1)]
    assert epoch % DT_NS == 0 and abs(epoch - time.time_ns()) < 600 * 10**9

    # the states are the offline plant under the same commands, plus the same noise draws
    x1, x2 = offline(scenario, sent_kpa)
    noise = scenario.noise().source()
    draws = np.array([noise() for _ in range(answered + 1)])
    y1, y2 = x1 + draws[:, 0], x2 + draws[:, 1]
    got1, got2 = np.array([s[1] for s in states]), np.array([s[2] for s in states])
    assert np.max(np.abs(got1 - y1)) <= 1e-12 and np.max(np.abs(got2 - y2)) <= 1e-12
    assert np.array_equal(got1, y1) and np.array_equal(got2, y2)   # in fact bit-exact

    # pressure: the held command (P0 before the first), same stamps, the muscle frame
    assert [p[0] for p in pressures] == stamps
    assert {p[2] for p in pressures} == {PRESSURE_FRAME}
    assert pressures[0][1] == scenario.nominal_pressure
    expected_p = [command_to_pressure(u, p0_kpa) for u in sent_kpa]
    assert [p[1] for p in pressures[1:]] == expected_p

    # /clock leads each state
    clock_at = {t: i for i, (kind, t) in enumerate(events) if kind == "clock"}
    for i, (kind, t) in enumerate(events):
        if kind == "state":
            assert t in clock_at and clock_at[t] < i, f"/clock {t} did not lead its state"
    assert sorted(clock_at) == stamps

    status = statuses[-1]
    assert status["clock_mode"] == "lockstep" and status["trial_complete"] == "false"
    assert status["stale_commands"] == str(stale_sent) == "2"
    assert status["commands_received"] == str(answered + stale_sent)
    assert status["malformed_commands"] == "2"
    assert sim.proc.poll() is None
    assert status["late_commands"] == status["missing_commands"] == "0"
    assert status["level"] == 0
    assert float(status["sim_time"]) == answered * scenario.reference().dt


def test_lockstep_trial_iterations_ends_at_t_end(launch, graph):
    node, spin_until = graph
    sim = launch("pm_sim_node.sim_node",
                 *sim_args("clock_mode:=lockstep", "trial.iterations:=2"))
    p0_kpa = 338.536
    # The test plays pm_reference: planned from the first state (t_first, the plant's epoch),
    # t0 = t_first + 300 ms, T = 0.1 s  ->  t_end = t_first + 500 ms.
    traj_pub = node.create_publisher(msg_type(REFERENCE_TRAJECTORY), REFERENCE_TRAJECTORY.name,
                                     qos_profile(REFERENCE_TRAJECTORY))
    cmd_type = msg_type(PRESSURE_COMMAND)
    pub = node.create_publisher(cmd_type, PRESSURE_COMMAND.name, qos_profile(PRESSURE_COMMAND))
    cmd = cmd_type()
    states: list[int] = []
    statuses: list[dict[str, str]] = []

    def answer(t: int) -> None:
        set_stamp(cmd.header.stamp, t)
        cmd.fluid_pressure = command_to_pressure(command_sequence(len(states)), p0_kpa)
        pub.publish(cmd)

    def on_state(msg) -> None:
        t = stamp_ns(msg.header.stamp)
        states.append(t)
        if len(states) == 1:   # plan from it; answered once the sim has read the trajectory
            # (0.002 m: a 0.1 s period stays inside the constraints, as the plant checks)
            traj_pub.publish(trajectory_to_message(None, sinusoid(0.002, 0.1, 1000.0),
                                                   t + 300 * DT_NS))
            return
        answer(t)

    node.create_subscription(msg_type(SIM_STATUS), SIM_STATUS.name,
                             lambda m: statuses.append(status_values(m)), qos_profile(SIM_STATUS))
    node.create_subscription(msg_type(STATE), STATE.name, on_state, qos_profile(STATE))
    spin_until(lambda: bool(states), 15.0, "sample 0", (sim,))
    # Matched is not delivered: the latched trajectory can reach the sim after the first
    # samples (then the trial ends late); sample 0 is answered once the sim has t_end.
    spin_until(lambda: "trial ends at t_end" in sim.output(), 15.0,
               "the sim's reading of reference_trajectory", (sim,))
    answer(states[0])
    spin_until(lambda: any(s["trial_complete"] == "true" for s in statuses), 15.0,
               "sim_status trial_complete", (sim,))
    final = next(s for s in statuses if s["trial_complete"] == "true")
    assert final["samples_published"] == "500"
    # the answer to the last sample (t_first + 499 ms) is received; nothing at or after t_end
    assert states == [states[0] + k * DT_NS for k in range(500)]
    assert final["commands_received"] == "500" and final["stale_commands"] == "0"
    assert "trial complete after 500 samples" in sim.output()


def test_bad_clock_mode_is_refused(launch, graph):
    _node, _spin = graph
    sim = launch("pm_sim_node.sim_node", *sim_args("clock_mode:=fast"))
    assert sim.proc.wait(15.0) == 2
    out = sim.output()
    assert "clock_mode = 'fast'" in out and "lockstep, realtime" in out


# --- realtime -------------------------------------------------------------------------------

def test_realtime_counts_late_and_missing_commands(launch, graph):
    node, spin_until = graph
    sim = launch("pm_sim_node.sim_node",
                 *sim_args("clock_mode:=realtime", "trial.iterations:=1"))
    p0_kpa = 338.536
    n = 1000   # paper_case1: T = 1 s at 1 kHz -> one iteration is ~1 s of wall time

    traj_pub = node.create_publisher(msg_type(REFERENCE_TRAJECTORY), REFERENCE_TRAJECTORY.name,
                                     qos_profile(REFERENCE_TRAJECTORY))
    cmd_type = msg_type(PRESSURE_COMMAND)
    pub = node.create_publisher(cmd_type, PRESSURE_COMMAND.name, qos_profile(PRESSURE_COMMAND))
    cmd = cmd_type()
    states: dict[int, tuple[float, float, float]] = {}    # sample index -> (x1, x2, wall)
    pressures: dict[int, float] = {}
    statuses: list[dict[str, str]] = []
    deferred: list[int] = []
    answered: list[int] = []
    epoch: list[int] = []
    skipped: set[int] = set()
    late_sent: set[int] = set()
    # built beforehand: the callback must stay short
    traj = trajectory_to_message(None, sinusoid(0.015, 1.0, 1000.0), 0)

    def answer(k: int) -> None:
        set_stamp(cmd.header.stamp, epoch[0] + k * DT_NS)
        cmd.fluid_pressure = command_to_pressure(command_sequence(k), p0_kpa)
        pub.publish(cmd)
        answered.append(k)

    def on_state(msg) -> None:
        t = stamp_ns(msg.header.stamp)
        if not epoch:   # play pm_reference: t0 = the first stamp, one 1 s iteration
            epoch.append(t)
            set_stamp(traj.header.stamp, t)
            traj_pub.publish(traj)
        k, rem = divmod(t - epoch[0], DT_NS)
        assert rem == 0
        states[k] = (msg.position[0], msg.velocity[0], time.monotonic())
        while deferred:          # the late answer, after a later state arrived
            j = deferred.pop()
            answer(j)
            late_sent.add(j)
        if k % 10 == 3:
            skipped.add(k)                 # never answered: missing
        elif k % 10 == 6:
            deferred.append(k)             # answered after the next state: late
        else:
            answer(k)

    node.create_subscription(msg_type(PRESSURE), PRESSURE.name,
                             lambda m: pressures.__setitem__(stamp_ns(m.header.stamp),
                                                             m.fluid_pressure),
                             qos_profile(PRESSURE))
    node.create_subscription(msg_type(SIM_STATUS), SIM_STATUS.name,
                             lambda m: statuses.append(status_values(m)), qos_profile(SIM_STATUS))
    node.create_subscription(msg_type(STATE), STATE.name, on_state, qos_profile(STATE))
    spin_until(lambda: any(s["trial_complete"] == "true" for s in statuses), 15.0,
               "sim_status trial_complete", (sim,))
    spin_until(lambda: len(pressures) >= n and len(states) >= n, 3.0,
               "every state and pressure sample", (sim,))
    final = next(s for s in statuses if s["trial_complete"] == "true")

    # every sample of the iteration, on the grid, about 1 ms apart in wall time
    assert final["samples_published"] == str(n) and final["clock_mode"] == "realtime"
    assert epoch[0] % DT_NS == 0
    lost = sorted(set(range(n)) - set(states))
    assert not lost and len(states) == n, \
        f"the test lost samples {lost[:20]} ({len(lost)}); got {len(states)}"
    # (how closely the plant keeps 1 kHz is bench/realtime.py's figure: received times in
    # a starved test process say nothing about it)

    # Every skipped or deliberately late sample missed its deadline.  Each sample is either
    # answered by a command the sim received before the end, or missing: the skipped ones,
    # and answers still in flight at the end (one may land between the two counts).
    missing, late = int(final["missing_commands"]), int(final["late_commands"])
    received = int(final["commands_received"])
    assert len(skipped) == 100 and len(late_sent) == 100
    assert len(skipped) + len(late_sent) <= late < n, final
    assert missing >= len(skipped), final
    assert n <= missing + received <= n + 1, final
    assert received <= len(answered)
    assert final["stale_commands"] == "0"
    assert final["level"] == 1   # WARN

    # the states are the plant under the zero-order hold the sim reports on `pressure`
    scenario = load_scenario(PARAMS)
    held = [pressure_to_command(pressures[epoch[0] + k * DT_NS], p0_kpa) for k in range(1, n)]
    waited = int(final["samples_before_first_command"])
    assert 0 < waited < n and all(u == 0.0 for u in held[:waited]), final
    x1, x2 = offline(scenario, held, waited)
    # the plant did not move before the controller's first command
    assert all(states[k][:2] == states[0][:2] for k in range(waited + 1))
    got1 = np.array([states[k][0] for k in range(n)])
    got2 = np.array([states[k][1] for k in range(n)])
    assert np.max(np.abs(got1 - x1)) < 1e-12 and np.max(np.abs(got2 - x2)) < 1e-10
    # the held pressure is P0 until the first answer arrives, then commands the test sent
    sent_p = {command_to_pressure(command_sequence(k), p0_kpa) for k in answered}
    assert pressures[epoch[0]] == scenario.nominal_pressure
    assert set(pressures.values()) <= sent_p | {scenario.nominal_pressure}
    print(f"realtime: late {late}, missing {missing}, tick_overruns {final['tick_overruns']}, "
          f"received over {states[n - 1][2] - states[0][2]:.3f} s of wall time")
