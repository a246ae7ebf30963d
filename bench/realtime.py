#!/usr/bin/env python3
"""Realtime at 1 kHz: state-to-command latency, tick jitter, late commands, CPU per node.

    scripts/rosns .venv/bin/python bench/realtime.py [--duration 60] [--quick]

Four trials of paper_case1 with the simulator on the wall clock (``clock_mode
realtime``, started from rest with the 1 s lead-in, as ``pm_bringup --clock-mode
realtime`` runs it): recording on and off, each with rclpy's EventsExecutor
and SingleThreadedExecutor in every node (``PM_ILC_EXECUTOR``).  ``--duration``
seconds of learning iterations (T = 1 s each) are measured.

The numbers are the simulator's own (``sim_status`` after the trial, see
:mod:`pm_sim_node.sim_node`), over the samples stamped at or after t0 -- the
learning iterations; the lead-in and the controller's take-over before it are
excluded:

* latency: from publishing the state of sample k to the callback that receives
  the command answering it, both in the simulator process (2 us bins);
* tick lateness: how late after its deadline the tick of a sample ran;
* period jitter: |tick-to-tick period - 1 ms|;
* late commands: samples whose command was not in by the next tick.

``--priority N`` (default 10; 0 = off) starts the loop's nodes (pm_sim,
pm_ilc_controller, pm_reference) with ``PM_ILC_RT_PRIORITY=N``: SCHED_FIFO N
for every thread of those processes (:func:`pm_ros_common.realtime.apply_realtime_priority`);
the recorder stays on the normal scheduler.  The controller's barrier fault is
off (``faults.barrier:=false``) so that a loop that misses samples still runs
its whole duration and is measured; samples at a barrier are counted instead.
"""

from __future__ import annotations

import argparse
import sys

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections, run_ros_trial

NODES = ("pm_sim", "pm_ilc_controller", "pm_reference", "pm_recorder")
LOOP_NODES = ("pm_sim", "pm_ilc_controller", "pm_reference")


def run(duration: int = 60, executors: tuple[str, ...] = ("events", "single"),
        records: tuple[bool, ...] = (True, False), priority: int = 10, title: str = "",
        spin_us: float = 0.0, log=sys.stderr) -> list[Section]:
    rows = []
    data = {}
    prefix = ({name: ["env", f"PM_ILC_RT_PRIORITY={priority}"] for name in LOOP_NODES}
              if priority else None)
    scheduling = f"SCHED_FIFO {priority}" if priority else "normal"
    if spin_us:
        scheduling += f", {spin_us:g} us spin"
    for executor in executors:
        for record in records:
            print(f"[bench/realtime] {duration} s, {executor} executor, "
                  f"{'recording' if record else 'not recording'}, {scheduling} scheduling "
                  f"(load {load_average()})", file=log, flush=True)
            r = run_ros_trial(duration, "realtime", record, executor, prefix=prefix,
                              controller_params={"faults.barrier": False,
                                                 "faults.valve_range": False,
                                                 "faults.constraint": False},
                              sim_params={"realtime.spin_window": float(spin_us)})
            f = r.status_float
            cpu = [f"{r.cpu_percent[n]:.0f}" if n in r.cpu_percent else "-" for n in NODES]
            window = r.sim_status.get("stats_window", "?")
            barrier = sum(int(row.get("barrier_samples", "0")) for row in r.rows)
            rows.append([executor, "yes" if record else "no", scheduling,
                         f"{f('latency_p50_us'):.0f}", f"{f('latency_p99_us'):.0f}",
                         f"{f('latency_max_us'):.0f}",
                         f"{f('tick_late_p99_us'):.0f}", f"{f('tick_late_max_us'):.0f}",
                         f"{f('period_jitter_p99_us'):.0f}",
                         r.sim_status.get("late_commands_in_window", "?"),
                         f"{r.sim_status.get('late_commands', '?')} / "
                         f"{r.sim_status.get('samples_before_first_command', '?')}",
                         f"{f('latency_samples'):.0f}", f"{r.iterations_seen}/{duration}",
                         barrier, r.fault.split(":")[0] if r.fault else "none",
                         *cpu, f"{r.steal_percent:.0f}", window, r.load_after])
            data[f"{executor}_{'rec' if record else 'norec'}"] = dict(
                r.sim_status, barrier_samples=barrier, fault=r.fault)
    section = Section(
        title or f"Realtime at 1 kHz: {duration} s of learning iterations of paper_case1 "
                 f"({scheduling} scheduling)",
        markdown_table(["executor", "recording", "scheduling", "latency p50 us", "latency p99 us",
                        "latency max us", "tick late p99 us", "tick late max us",
                        "period jitter p99 us", "late commands (in window)",
                        "late total / held before take-over", "samples in window",
                        "iterations", "barrier samples", "fault",
                        "CPU % sim", "CPU % controller", "CPU % reference", "CPU % recorder",
                        "CPU steal %", "window", "load after"], rows),
        ["Latency, lateness and jitter are the simulator's (`sim_status`, 2 us bins, a "
         "percentile is its bin's upper edge) over the samples stamped at or after t0, i.e. "
         "the learning iterations; the 1 s lead-in and the take-over are excluded.  \"late "
         "total\" counts every sample since the start, including the samples before the "
         "controller's first command (\"held before take-over\").  CPU % is per node "
         "process over the learning iterations (100 % = one core); \"CPU steal %\" is the "
         "share of all CPU time the hypervisor took from this VM meanwhile (`/proc/stat`).  "
         "The controller's barrier, valve-range and constraint faults are off "
         "(`faults.barrier:=false`, `faults.valve_range:=false`, `faults.constraint:=false`) "
         "so that every configuration runs its whole duration; \"barrier samples\" counts "
         "the samples at a barrier."], data)
    return [section]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=int, default=60,
                        help="seconds of learning iterations per configuration (60)")
    parser.add_argument("--executor", choices=("events", "single", "both"), default="both")
    parser.add_argument("--record", choices=("yes", "no", "both"), default="both")
    parser.add_argument("--priority", type=int, default=10,
                        help="SCHED_FIFO priority of the loop's nodes (10; 0 = normal)")
    parser.add_argument("--spin", type=float, default=0.0,
                        help="the simulator's realtime.spin_window [us] (0 = sleep to each tick)")
    parser.add_argument("--quick", action="store_true", help="3 s, events, recording only")
    args = parser.parse_args(argv)
    executors = ("events", "single") if args.executor == "both" else (args.executor,)
    records = {"yes": (True,), "no": (False,), "both": (True, False)}[args.record]
    if args.quick:
        args.duration, executors, records = 3, ("events",), (True,)
    print_sections(run(args.duration, executors, records, args.priority, spin_us=args.spin))
    return 0


if __name__ == "__main__":
    sys.exit(main())
