#!/usr/bin/env python3
"""Lockstep ROS throughput: samples per second end to end, with and without recording.

    scripts/rosns .venv/bin/python bench/lockstep.py [--iterations 20] [--quick]

Each configuration is a full trial of paper_case1 with every node its own
process (recorder, controller, reference, simulator, as ``pm_bringup``
starts them); lockstep means the simulator steps on each command, so the
rate is the loop's own speed.  Samples per second and each node's CPU share
are measured from the end of iteration 1 to the end of the last iteration.
Both executors are run (``PM_ILC_EXECUTOR``: rclpy's EventsExecutor, the
default, and SingleThreadedExecutor).
"""

from __future__ import annotations

import argparse
import sys

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections, run_ros_trial

NODES = ("pm_sim", "pm_ilc_controller", "pm_reference", "pm_recorder")


def run(iterations: int = 20, executors: tuple[str, ...] = ("events", "single"),
        log=sys.stderr) -> list[Section]:
    rows = []
    data = {}
    for executor in executors:
        for record in (True, False):
            print(f"[bench/lockstep] {iterations} iterations, {executor} executor, "
                  f"{'recording' if record else 'not recording'} (load {load_average()})",
                  file=log, flush=True)
            r = run_ros_trial(iterations, "lockstep", record, executor)
            cpu = [f"{r.cpu_percent[n]:.0f}" if n in r.cpu_percent else "-" for n in NODES]
            rows.append([executor, "yes" if record else "no", r.iterations_seen,
                         f"{r.samples_per_second:,.0f}", *cpu,
                         r.fault.split(":")[0] if r.fault else "none",
                         f"{r.steal_percent:.0f}", r.load_after])
            data[f"{executor}_{'rec' if record else 'norec'}"] = r.samples_per_second
    section = Section(
        f"Lockstep ROS: end-to-end samples per second ({iterations} iterations of paper_case1)",
        markdown_table(["executor", "recording", "iterations", "samples/s",
                        "CPU % sim", "CPU % controller", "CPU % reference", "CPU % recorder",
                        "fault", "CPU steal %", "load after"], rows),
        ["Measured from the end of iteration 1 to the end of the last (start-up excluded); "
         "CPU % is utime+stime of each node process over the same span "
         "(100 % = one core); CPU steal % is the hypervisor's share of all CPU time then."], data)
    return [section]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--executor", choices=("events", "single", "both"), default="both")
    parser.add_argument("--quick", action="store_true", help="3 iterations, events only")
    args = parser.parse_args(argv)
    executors = ("events", "single") if args.executor == "both" else (args.executor,)
    if args.quick:
        args.iterations, executors = 3, ("events",)
    print_sections(run(args.iterations, executors))
    return 0


if __name__ == "__main__":
    sys.exit(main())
