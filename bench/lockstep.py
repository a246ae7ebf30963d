#!/usr/bin/env python3
"""Lockstep ROS throughput: samples per second end to end, with and without recording.

    scripts/rosns .venv/bin/python bench/lockstep.py [--iterations 20] [--host both]
                                                    [--executor events] [--quick]

Each configuration is a full trial of paper_case1 as ``pm_bringup --host``
starts it: ``separate`` (recorder, controller, reference, simulator each its own
process) or ``composed`` (the simulator and the controller as two nodes of one
process, ``pm_bringup.loop_host``); lockstep means the simulator steps on each
command, so the rate is the loop's own speed.  Samples per second are the
simulator's own (``loop_samples_per_s``, from iteration 2 on) and each
process's CPU share is measured from the end of iteration 1 to the end of the
last iteration.  ``--executor`` is ``PM_ILC_EXECUTOR`` of every node (rclpy's
EventsExecutor, the default, or SingleThreadedExecutor; the composed host spins
a SingleThreadedExecutor whatever it says, ``pm_bringup.loop_host``).
"""

from __future__ import annotations

import argparse
import sys

import common  # noqa: F401 - sets up the import path
from common import (LOOP_HOST, Section, hosts_argument, load_average, markdown_table,
                    print_sections, run_ros_trial)

NODES = ("pm_sim", "pm_ilc_controller", "pm_reference", "pm_recorder")


def cpu_cells(cpu: dict[str, float], nodes: tuple[str, ...] = NODES) -> list[str]:
    """CPU % per node column; the composed host's one process fills the sim column."""
    cells = []
    for name in nodes:
        if name == "pm_sim" and LOOP_HOST in cpu:
            cells.append(f"{cpu[LOOP_HOST]:.0f} (+ controller)")
        elif name in cpu:
            cells.append(f"{cpu[name]:.0f}")
        else:
            cells.append("-")
    return cells


def key(host: str, executor: str, record: bool) -> str:
    """Return the data key of one configuration, e.g. 'composed_events_rec'."""
    return f"{host}_{executor}_{'rec' if record else 'norec'}"


def run(iterations: int = 20, executors: tuple[str, ...] = ("events",),
        hosts: tuple[str, ...] = ("separate", "composed"),
        records: tuple[bool, ...] = (True, False), log=sys.stderr) -> list[Section]:
    rows = []
    data = {}
    for host in hosts:
        for executor in executors:
            for record in records:
                print(f"[bench/lockstep] {iterations} iterations, {host} host, {executor} "
                      f"executor, {'recording' if record else 'not recording'} "
                      f"(load {load_average()})", file=log, flush=True)
                try:
                    r = run_ros_trial(iterations, "lockstep", record, executor, host=host)
                except (RuntimeError, TimeoutError) as exc:
                    # Reported in the table: the other configurations still run.
                    print(f"[bench/lockstep] {host}: {exc}", file=log, flush=True)
                    rows.append([host, executor, "yes" if record else "no", 0, "n/a",
                                 *cpu_cells({}), f"failed: {str(exc).splitlines()[0][:80]}",
                                 "n/a", load_average()])
                    data[key(host, executor, record)] = float("nan")
                    continue
                rows.append([host, executor, "yes" if record else "no", r.iterations_seen,
                             f"{r.samples_per_second:,.0f}", *cpu_cells(r.cpu_percent),
                             r.fault.split(":")[0] if r.fault else "none",
                             f"{r.steal_percent:.0f}", r.load_after])
                data[key(host, executor, record)] = r.samples_per_second
    command = (f"scripts/rosns .venv/bin/python bench/lockstep.py --iterations {iterations} "
               f"--host {hosts[0] if len(hosts) == 1 else 'both'} --executor "
               f"{executors[0] if len(executors) == 1 else 'both'}")
    section = Section(
        f"Lockstep ROS: end-to-end samples per second ({iterations} iterations of paper_case1)",
        markdown_table(["host", "executor", "recording", "iterations", "samples/s",
                        "CPU % sim", "CPU % controller", "CPU % reference", "CPU % recorder",
                        "fault", "CPU steal %", "load after"], rows),
        [f"`{command}`.  Samples/s: the simulator's own rate from iteration 2 on; CPU % is "
         "utime+stime of each process from the end of iteration 1 to the end of the last "
         "(100 % = one core; composed: the one process of the simulator and the "
         "controller); CPU steal % is the hypervisor's share of all CPU time then."], data)
    return [section]


def executors_argument(value: str) -> tuple[str, ...]:
    """Return the executors an ``--executor events|single|both`` option names."""
    return ("events", "single") if value == "both" else (value,)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--host", choices=("separate", "composed", "both"), default="both")
    parser.add_argument("--executor", choices=("events", "single", "both"), default="events")
    parser.add_argument("--record", choices=("yes", "no", "both"), default="both")
    parser.add_argument("--quick", action="store_true", help="3 iterations, recording only")
    args = parser.parse_args(argv)
    records = {"yes": (True,), "no": (False,), "both": (True, False)}[args.record]
    if args.quick:
        args.iterations, records = 3, (True,)
    print_sections(run(args.iterations, executors_argument(args.executor),
                       hosts_argument(args.host), records))
    return 0


if __name__ == "__main__":
    sys.exit(main())
