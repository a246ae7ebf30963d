#!/usr/bin/env python3
"""How soon the stack notices a dead peer, and what a bag write costs: figures, not tests.

    scripts/rosns .venv/bin/python bench/latency.py [--repeat 3] [--quick]

The ROS tests assert that the watchdog and the liveliness lease trip (never early);
how soon they do depends on the machine's load, so the figures are measured here:

* a lockstep loop (controller, reference, simulator; ``watchdog.timeout`` and
  ``liveliness.lease`` 1 s, as pm_bringup sets in lockstep) runs; one peer is killed
  (SIGKILL); the time from the kill to ``controller_status`` mode ``watchdog`` as this
  process receives it, and the silence the controller itself reports;
* the bag writer: CPU seconds for 10,000 writes of a small message (the recorder's
  budget at 1 kHz on the loop's topics).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import common  # noqa: F401 - sets up the import path
from common import ROOT, Section, load_average, markdown_table, print_sections

PARAMS = ROOT / "src" / "pm_description" / "config" / "paper_case1.yaml"
DEADLINE_S = 1.0


def _loop(folder: Path) -> Any:
    from pm_bringup.bringup import NodeProcess, TrialProcesses, node_command

    settings = {"pm_ilc_controller": {"watchdog.timeout": DEADLINE_S},
                "pm_reference": {"liveliness.lease": DEADLINE_S},
                "pm_sim": {"start.min_subscribers": 2, "start.min_command_publishers": 1}}
    return TrialProcesses([NodeProcess(name, node_command(name, PARAMS, values),
                                       folder / f"{name}.log")
                           for name, values in settings.items()])


def _detection(victim: str, folder: Path) -> tuple[float, float]:
    """Kill ``victim`` mid-loop; return (s from the kill to mode watchdog, reported silence)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.node import Node

    from pm_bringup.bringup import trial_environment
    from pm_description import interface as api
    from pm_ros_common.qos import qos_profile
    from rclpy.executors import SingleThreadedExecutor

    context = Context()
    rclpy.init(context=context)
    node = Node("pm_latency_observer", context=context)
    seen: dict[str, Any] = {"mode": "", "reason": "", "at": 0.0, "since": None}

    def on_status(msg: Any) -> None:
        values = {kv.key: kv.value for kv in msg.status[0].values}
        if values.get("mode") != seen["mode"]:
            seen.update(mode=values.get("mode"), reason=values.get("reason", ""),
                        at=time.monotonic())

    node.create_subscription(DiagnosticArray, api.CONTROLLER_STATUS.name, on_status,
                             qos_profile(api.CONTROLLER_STATUS))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    processes = _loop(folder)
    processes.start(trial_environment(os.environ))

    def spin_until(cond: Any, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} not seen within {timeout} s; logs in {folder}")
            executor.spin_once(timeout_sec=0.02)

    try:
        spin_until(lambda: seen["mode"] == "running", 60.0, "mode running")
        running_at = time.monotonic()
        spin_until(lambda: time.monotonic() > running_at + 2.0, 10.0, "two seconds running")
        target = next(n for n in processes.nodes if n.name == victim)
        assert target.process is not None
        killed = time.monotonic()
        target.process.send_signal(signal.SIGKILL)
        spin_until(lambda: seen["mode"] == "watchdog", 20.0, "mode watchdog")
        reason = str(seen["reason"])
        silence = float(reason.split(" for ")[1].split(" s")[0]) if " for " in reason \
            else float("nan")
        return seen["at"] - killed, silence
    finally:
        processes.stop()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _writes() -> float:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray

    from pm_bag import Rosbag2Writer

    with tempfile.TemporaryDirectory() as tmp:
        with Rosbag2Writer(Path(tmp) / "rate", close_at_exit=False) as writer:
            topics = [f"/t{i}" for i in range(8)]
            for topic in topics:
                writer.add_topic(topic, "std_msgs/msg/Float64MultiArray")
            data = serialize_message(Float64MultiArray(data=[1.0]))
            start = time.process_time()
            for k in range(1250):
                for topic in topics:
                    writer.write(topic, data, k * 1_000_000)
            return time.process_time() - start


def run(repeat: int = 3) -> list[Section]:
    rows = []
    for victim, what in (("pm_sim", "simulator killed: no states (watchdog)"),
                         ("pm_reference", "reference killed: liveliness lost")):
        for i in range(repeat):
            with tempfile.TemporaryDirectory() as tmp:
                noticed, silence = _detection(victim, Path(tmp))
            rows.append([what, i + 1, f"{DEADLINE_S:g}", f"{noticed:.3f}",
                         "" if silence != silence else f"{silence:.3f}", load_average()])
    writes = _writes()
    return [
        Section("Latency: a dead peer, from the kill to controller_status mode watchdog",
                markdown_table(["case", "run", "deadline s", "noticed s (here)",
                                "silence s (controller)", "load after"], rows),
                ["The tests assert only that the watchdog never trips early (silence >= "
                 "deadline); these figures grow with the machine's load."]),
        Section("Bag writer: 10,000 writes (8 topics x 1250)",
                markdown_table(["CPU s", "writes/s of CPU", "load after"],
                               [[f"{writes:.3f}", f"{10_000 / writes:,.0f}", load_average()]]),
                ["The recorder's budget: the loop's topics at 1 kHz are ~6,000 writes/s."])]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="kills per case (3)")
    parser.add_argument("--quick", action="store_true", help="one kill per case")
    args = parser.parse_args(argv)
    print_sections(run(1 if args.quick else args.repeat))
    return 0


if __name__ == "__main__":
    sys.exit(main())
