"""pm_reference as a real process over DDS: lead-in decision, reference_trajectory, reference.

The test side publishes ``joint_states`` (playing the plant) and reads what the
node publishes.  Run inside a loopback-only network namespace:
``scripts/rosns .venv/bin/python -m pytest tests/ros/test_reference_node.py``.
"""

from __future__ import annotations

import math
import time
from array import array
from typing import Any, Callable

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
# The imports below need rclpy, so they follow the skip (E402).

from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from pm_description.interface import (JOINT_NAME, REFERENCE, REFERENCE_TRAJECTORY,  # noqa: E402
                                      STATE)
from pm_ros_common.qos import msg_type, qos_profile  # noqa: E402
from pm_ros_common.stamps import set_stamp, stamp_ns  # noqa: E402
from pm_description.scenario import load_scenario  # noqa: E402
from pm_ros_common.reference_codec import message_to_trajectory  # noqa: E402

from support.node_processes import DT_NS, PARAMS, Process  # noqa: E402

pytestmark = pytest.mark.ros

T_FIRST = 5 * 1_000_000_000 + 7 * DT_NS     # an arbitrary first stamp on the grid


# --- graph helpers (processes: tests/node_processes.py) ------------------------------------

@pytest.fixture
def launch(tmp_path):
    procs: list[Process] = []

    def start(*overrides: str) -> Process:
        args: list[str] = []
        for o in overrides:
            args += ["-p", o]
        p = Process("pm_reference.reference_node",
                    ["--ros-args", "--params-file", str(PARAMS), *args], tmp_path)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


class Plant:
    """The test side: publishes states, collects reference_trajectory and reference."""

    def __init__(self, context: Any, proc: Process) -> None:
        self.node = Node("pm_reference_test", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        self.proc = proc
        self.trajectories: list = []
        self.references: list[tuple[int, int, float, float, float, list[str]]] = []
        self.state_pub = self.node.create_publisher(msg_type(STATE), STATE.name,
                                                    qos_profile(STATE))
        self.traj_sub = self.node.create_subscription(
            msg_type(REFERENCE_TRAJECTORY), REFERENCE_TRAJECTORY.name, self.trajectories.append,
            qos_profile(REFERENCE_TRAJECTORY))
        self.ref_sub = self.node.create_subscription(
            msg_type(REFERENCE), REFERENCE.name, self._on_reference, qos_profile(REFERENCE))

    def _on_reference(self, msg) -> None:
        (point,) = msg.points
        self.references.append((stamp_ns(msg.header.stamp), stamp_ns(point.time_from_start),
                                point.positions[0], point.velocities[0], point.accelerations[0],
                                list(msg.joint_names)))

    def spin_until(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if self.proc.proc.poll() is not None:
                pytest.fail(f"{what}: pm_reference exited with {self.proc.proc.returncode}:\n"
                            f"{self.proc.output()}")
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout} s waiting for {what}\n{self.proc.output()}")
            self.executor.spin_once(timeout_sec=0.02)

    def connect(self) -> None:
        self.spin_until(lambda: self.state_pub.get_subscription_count() >= 1
                        and self.ref_sub.get_publisher_count() >= 1
                        and self.traj_sub.get_publisher_count() >= 1, 10.0,
                        "pm_reference's topics")

    def publish_state(self, t_ns: int, x1: float, x2: float) -> None:
        msg = msg_type(STATE)()
        set_stamp(msg.header.stamp, t_ns)
        msg.name = [JOINT_NAME]
        msg.position = array("d", [x1])
        msg.velocity = array("d", [x2])
        self.state_pub.publish(msg)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


@pytest.fixture
def plant_for(context):
    made: list[Plant] = []

    def make(proc: Process) -> Plant:
        p = Plant(context, proc)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float))


# --- tests -------------------------------------------------------------------------------

def test_on_orbit_first_state_needs_no_lead_in(launch, plant_for):
    scenario = load_scenario(PARAMS)
    ref = scenario.reference()
    n = ref.samples
    # the node's reference writer must have matched this reader before the first state: the
    # first reference is volatile (the reader side knowing the writer is not enough)
    plant = plant_for(launch("start.min_reference_subscribers:=1"))
    plant.connect()
    x1_0, x2_0 = scenario.initial_state(ref)          # on_orbit: (x1r(0), x2r(0))
    plant.publish_state(T_FIRST, x1_0, x2_0)
    plant.spin_until(lambda: plant.trajectories and plant.references, 10.0,
                     "reference_trajectory and the first reference")
    lead, decoded, t0, dt_ns = message_to_trajectory(plant.trajectories[0])
    assert lead is None and t0 == T_FIRST and dt_ns == DT_NS
    assert _same(decoded.x1, ref.x1) and _same(decoded.x2, ref.x2)
    assert _same(decoded.x2_dot, ref.x2_dot)

    # every later sample gets its period point; an off-grid stamp gets none
    offsets = [1, 2, 250, n - 1, n, n + 1, 2 * n + 499]
    for k in offsets[:3]:
        plant.publish_state(T_FIRST + k * DT_NS, 0.0, 0.0)
    plant.publish_state(T_FIRST + 3 * DT_NS + 500, 0.0, 0.0)    # off the grid
    for k in offsets[3:]:
        plant.publish_state(T_FIRST + k * DT_NS, 0.0, 0.0)
    plant.spin_until(lambda: len(plant.references) >= 1 + len(offsets), 10.0,
                     "one reference per on-grid state")
    got = plant.references
    assert len(got) == 1 + len(offsets)
    for (stamp, tfs, x1r, x2r, acc, joints), k in zip(got, [0] + offsets):
        assert stamp == T_FIRST + k * DT_NS and tfs == k * DT_NS and joints == [JOINT_NAME]
        i = k % n
        assert (x1r, x2r, acc) == (ref.x1[i], ref.x2[i], ref.x2_dot[i])
    assert len(plant.trajectories) == 1     # latched, once


def test_rest_first_state_gets_the_offline_lead_in(launch, plant_for):
    scenario = load_scenario(PARAMS).with_values(initial_state__mode="rest")
    ref, expected = scenario.reference(), scenario.lead_in()
    assert expected is not None
    m, n = expected.samples, ref.samples
    # the node's reference writer must have matched this reader before the first state: the
    # first reference is volatile (the reader side knowing the writer is not enough)
    plant = plant_for(launch("start.min_reference_subscribers:=1"))
    plant.connect()
    plant.publish_state(T_FIRST, *scenario.initial_state(ref))    # at rest: (0, 0)
    plant.spin_until(lambda: plant.trajectories and plant.references, 10.0,
                     "reference_trajectory and the first reference")
    lead, decoded, t0, dt_ns = message_to_trajectory(plant.trajectories[0])
    assert t0 == T_FIRST + m * DT_NS and dt_ns == DT_NS
    assert lead is not None and lead.samples == m
    for name in ("x1", "x2", "x2_dot"):
        assert _same(getattr(lead, name), getattr(expected, name)), name
        assert _same(getattr(decoded, name), getattr(ref, name)), name
    assert lead.end_state == expected.end_state and lead.period == expected.period

    # lead-in samples, the learning samples after it, and one before the first state
    offsets = [1, m - 1, m, m + 1, m + n + 3, -5]
    for k in offsets:
        plant.publish_state(T_FIRST + k * DT_NS, 0.0, 0.0)
    plant.spin_until(lambda: len(plant.references) >= 1 + len(offsets), 10.0,
                     "one reference per state")
    for (stamp, tfs, x1r, x2r, acc, _), k in zip(plant.references, [0] + offsets):
        assert stamp == T_FIRST + k * DT_NS and tfs == (k - m) * DT_NS
        if k < m:
            i = max(k, 0)                    # before the lead-in: its first point
            want = (expected.x1[i], expected.x2[i], expected.x2_dot[i])
        else:
            i = (k - m) % n
            want = (ref.x1[i], ref.x2[i], ref.x2_dot[i])
        assert (x1r, x2r, acc) == want, k
    # negative time_from_start: the first lead-in sample is -m dt
    assert plant.references[0][1] == -m * DT_NS


def test_open_trajectory_file_is_refused_naming_the_gap(launch, tmp_path):
    n, period, amplitude = 200, 0.2, 0.01
    path = tmp_path / "open.csv"
    rows = ["t,x1r,x2r,x2r_dot"]
    w = 2.0 * math.pi / period
    for k in range(n + 1):
        t = k / 1000.0
        x1 = amplitude * math.sin(w * t) + (0.002 if k == n else 0.0)   # x1r(T) != x1r(0)
        rows.append(f"{t!r},{x1!r},{amplitude * w * math.cos(w * t)!r},"
                    f"{-amplitude * w * w * math.sin(w * t)!r}")
    path.write_text("\n".join(rows) + "\n")
    proc = launch("trajectory.kind:=file", f"trajectory.file:={path}")
    assert proc.proc.wait(15.0) == 2
    out = proc.output()
    assert "not spatially closed (Property 1)" in out, out
    assert "x1r(T) = 0.002 m" in out and "gap 0.002 m" in out, out


def test_first_state_off_orbit_without_lead_in_time_is_fatal(launch, plant_for):
    proc = launch("alignment.lead_in_duration:=0.0")
    plant = plant_for(proc)
    plant.connect()
    plant.publish_state(T_FIRST, 0.0, 0.0)
    assert proc.proc.wait(15.0) == 2
    out = proc.output()
    assert "[FATAL]" in out and "alignment.lead_in_duration = 0.0 s" in out, out
