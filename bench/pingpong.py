#!/usr/bin/env python3
"""The floor under the lockstep loop: a bare rclpy ping-pong between two processes.

    scripts/rosns .venv/bin/python bench/pingpong.py [--count 5000] [--quick]

Process A publishes a ``sensor_msgs/JointState`` (one joint, as ``joint_states``),
process B answers each with a ``sensor_msgs/FluidPressure`` (as
``pressure_command``), A sends the next on receipt: two DDS hops per round
trip, as a lockstep sample of the plant and the controller, but with no law,
no plant and no other subscriber.  The contract's loop QoS (reliable, keep
last).  Both executors (``events``, ``single``), each node spun as
:func:`pm_ros_common.node_runner.run_node` spins it.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import common  # noqa: F401 - sets up the import path
from common import Section, cpu_seconds, load_average, markdown_table, print_sections


def _echo(executor_name: str) -> None:
    import rclpy
    from sensor_msgs.msg import FluidPressure, JointState
    from pm_description import interface as api
    from pm_ros_common.node_runner import default_executor
    from pm_ros_common.qos import qos_profile
    os.environ["PM_ILC_EXECUTOR"] = executor_name
    rclpy.init()
    node = rclpy.create_node("pingpong_echo")
    pub = node.create_publisher(FluidPressure, "pp_command", qos_profile(api.PRESSURE_COMMAND))
    answer = FluidPressure()

    def on_state(msg: JointState) -> None:
        answer.header.stamp = msg.header.stamp
        answer.fluid_pressure = msg.position[0]
        pub.publish(answer)
    node.create_subscription(JointState, "pp_state", on_state, qos_profile(api.LOOP_CONSUMER_QOS))
    executor = default_executor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except Exception:  # noqa: BLE001 - stopped by a signal
        pass


def _ping(executor_name: str, count: int) -> tuple[float, float, float]:
    """Round trips per second, and the CPU % of the pinging and the echoing process."""
    import array
    import rclpy
    from sensor_msgs.msg import FluidPressure, JointState
    from pm_description import interface as api
    from pm_ros_common.node_runner import default_executor
    from pm_ros_common.qos import qos_profile
    os.environ["PM_ILC_EXECUTOR"] = executor_name
    echo = subprocess.Popen([sys.executable, __file__, "--echo", executor_name],
                            env=dict(os.environ), stderr=subprocess.DEVNULL)
    rclpy.init()
    node = rclpy.create_node("pingpong_ping")
    pub = node.create_publisher(JointState, "pp_state", qos_profile(api.STATE))
    state = JointState()
    state.name = [api.JOINT_NAME]
    state.position = array.array("d", [0.0])
    state.velocity = array.array("d", [0.0])
    got = [0]
    marks: dict[int, tuple[float, float | None, float | None]] = {}
    warmup = min(500, count // 5)

    def send(i: int) -> None:
        state.header.stamp.nanosec = i % 1_000_000_000
        state.position[0] = float(i)
        pub.publish(state)

    def on_command(msg: FluidPressure) -> None:
        got[0] += 1
        if got[0] in (warmup, warmup + count):
            marks[got[0]] = (time.monotonic(), cpu_seconds(os.getpid()), cpu_seconds(echo.pid))
        send(got[0])
    node.create_subscription(FluidPressure, "pp_command", on_command,
                             qos_profile(api.LOOP_CONSUMER_QOS))
    executor = default_executor()
    executor.add_node(node)
    deadline = time.monotonic() + 60.0
    try:
        while pub.get_subscription_count() < 1 or node.count_publishers("pp_command") < 1:
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise TimeoutError("ping-pong peers did not match")
        time.sleep(0.5)
        send(0)
        while got[0] < warmup + count and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    finally:
        echo.terminate()
        echo.wait(5)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    (t0, a0, b0), (t1, a1, b1) = marks[warmup], marks[warmup + count]
    span = t1 - t0
    return count / span, 100 * (a1 - a0) / span, 100 * ((b1 or 0) - (b0 or 0)) / span


def run(count: int = 5000, executors: tuple[str, ...] = ("events", "single")) -> list[Section]:
    rows = []
    data = {}
    for executor in executors:
        # Each configuration in a fresh process: one rclpy context, one executor kind.
        out = subprocess.run([sys.executable, __file__, "--measure", executor, str(count)],
                             capture_output=True, text=True, timeout=180)
        try:
            rate, cpu_a, cpu_b = (float(v) for v in out.stdout.split())
        except ValueError:
            raise RuntimeError(
                f"ping-pong ({executor}) failed:\n{out.stdout}\n{out.stderr[-2000:]}")
        rows.append([executor, count, f"{rate:,.0f}", f"{1e6 / rate:.0f}",
                     f"{cpu_a:.0f}", f"{cpu_b:.0f}", load_average()])
        data[executor] = rate
    return [Section(
        "Floor: bare rclpy ping-pong between two processes (no law, no plant)",
        markdown_table(["executor", "round trips", "round trips/s", "us per round trip",
                        "CPU % ping", "CPU % echo", "load after"], rows),
        [f"`scripts/rosns .venv/bin/python bench/pingpong.py --count {count}`.  "
         "JointState out, FluidPressure back, contract QoS; the upper bound on lockstep samples/s "
         "for a plant and a controller in two processes with this rclpy and RMW."], data)]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--echo"]:
        _echo(argv[1])
        return 0
    if argv[:1] == ["--measure"]:
        print(*_ping(argv[1], int(argv[2])))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=5000)
    parser.add_argument("--quick", action="store_true", help="500 round trips, events only")
    args = parser.parse_args(argv)
    executors = ("events", "single")
    if args.quick:
        args.count, executors = 500, ("events",)
    print_sections(run(args.count, executors))
    return 0


if __name__ == "__main__":
    sys.exit(main())
