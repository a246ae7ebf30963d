#!/usr/bin/env python3
"""Realtime at 1 kHz: state-to-command latency, tick jitter, late commands, CPU per node.

    scripts/rosns .venv/bin/python bench/realtime.py [--duration 30] [--host both]
        [--priority 10] [--record yes] [--executor events] [--floor] [--quick]

Trials of paper_case1 with the simulator on the wall clock (``clock_mode
realtime``, started from rest with the 1 s lead-in, as ``pm_bringup --clock-mode
realtime`` runs it), for each ``--host`` (``pm_bringup --host``: ``separate``,
every node its own process; ``composed``, the simulator and the controller in
one), recording on and/or off, with ``--executor`` in every node
(``PM_ILC_EXECUTOR``).  ``--duration`` seconds of learning iterations (T = 1 s
each) are measured.

The numbers are the simulator's own (``sim_status`` after the trial, see
:mod:`pm_sim_node.plant_loop`), over the samples stamped at or after t0 -- the
learning iterations; the lead-in and the controller's take-over before it are
excluded:

* late commands: samples whose command was not in by the next tick, i.e. a
  command applied more than one period after its sample's tick
  (``late_commands_in_window``, :meth:`~pm_sim_node.plant_loop.RealtimeLoop.tick`);
* latency: from publishing the state of sample k to the callback that receives
  the command answering it, both in the simulator process (2 us bins);
* tick lateness: how late after its deadline the tick of a sample ran;
* period jitter: |tick-to-tick period - 1 ms|.

``--floor`` measures the machine's floor (:mod:`floor`, the bare 1 kHz loop at
the same scheduling, as long as a trial) before and after the trials and adds
the table of late commands against it (the issue's target: at most 1.2 x).

``--priority N`` (default 10; 0 = off) starts the loop's processes (pm_sim,
pm_ilc_controller or the composed host, pm_reference) with
``PM_ILC_RT_PRIORITY=N``: SCHED_FIFO N for every thread of those processes
(:func:`pm_ros_common.realtime.apply_realtime_priority`); the recorder stays on
the normal scheduler.  The controller's barrier fault is off
(``faults.barrier:=false``) so that a loop that misses samples still runs its
whole duration and is measured; samples at a barrier are counted instead.
"""

from __future__ import annotations

import argparse
import sys

import common  # noqa: F401 - sets up the import path
import floor
from common import (LOOP_HOST, Section, hosts_argument, load_average, markdown_table,
                    print_sections, run_ros_trial)
from lockstep import cpu_cells, executors_argument, key

LOOP_NODES = ("pm_sim", "pm_ilc_controller", "pm_reference", LOOP_HOST)
#: the issue's targets: late commands at most this times the floor's late ticks; p99 [us]
LATE_OVER_FLOOR_TARGET = 1.2
P99_TARGET_US = 250.0


def run(duration: int = 30, executors: tuple[str, ...] = ("events",),
        records: tuple[bool, ...] = (True,), priority: int = 10, title: str = "",
        spin_us: float = 0.0, hosts: tuple[str, ...] = ("separate", "composed"),
        log=sys.stderr) -> list[Section]:
    rows = []
    data = {}
    prefix = ({name: ["env", f"PM_ILC_RT_PRIORITY={priority}"] for name in LOOP_NODES}
              if priority else None)
    scheduling = floor.scheduling_label(priority)
    if spin_us:
        scheduling += f", {spin_us:g} us spin"
    for host in hosts:
        for executor in executors:
            for record in records:
                print(f"[bench/realtime] {duration} s, {host} host, {executor} executor, "
                      f"{'recording' if record else 'not recording'}, {scheduling} "
                      f"scheduling (load {load_average()})", file=log, flush=True)
                try:
                    r = run_ros_trial(duration, "realtime", record, executor, prefix=prefix,
                                      controller_params={"faults.barrier": False,
                                                         "faults.valve_range": False,
                                                         "faults.constraint": False},
                                      sim_params={"realtime.spin_window": float(spin_us)},
                                      host=host)
                except (RuntimeError, TimeoutError) as exc:
                    print(f"[bench/realtime] {host}: {exc}", file=log, flush=True)
                    reason = f"failed: {str(exc).splitlines()[0][:80]}"
                    rows.append([host, executor, "yes" if record else "no", scheduling,
                                 *["n/a"] * 11, reason, *cpu_cells({}), "n/a", "n/a",
                                 load_average()])
                    data[key(host, executor, record)] = {"fault": reason}
                    continue
                f = r.status_float
                window = r.sim_status.get("stats_window", "?")
                barrier = sum(int(row.get("barrier_samples", "0")) for row in r.rows)
                rows.append([host, executor, "yes" if record else "no", scheduling,
                             r.sim_status.get("late_commands_in_window", "?"),
                             f"{f('latency_p50_us'):.0f}", f"{f('latency_p99_us'):.0f}",
                             f"{f('latency_max_us'):,.0f}",
                             f"{f('tick_late_p99_us'):.0f}", f"{f('tick_late_max_us'):,.0f}",
                             f"{f('period_jitter_p99_us'):.0f}",
                             f"{r.sim_status.get('late_commands', '?')} / "
                             f"{r.sim_status.get('samples_before_first_command', '?')}",
                             f"{f('latency_samples'):.0f}", f"{r.iterations_seen}/{duration}",
                             barrier, r.fault.split(":")[0] if r.fault else "none",
                             *cpu_cells(r.cpu_percent), f"{r.steal_percent:.0f}", window,
                             r.load_after])
                data[key(host, executor, record)] = dict(
                    r.sim_status, barrier_samples=barrier, fault=r.fault,
                    scheduling=floor.scheduling_label(priority), duration_s=duration)
    command = (f"scripts/rosns .venv/bin/python bench/realtime.py --duration {duration} "
               f"--host {hosts[0] if len(hosts) == 1 else 'both'} --priority {priority} "
               f"--record {_choice(records)} --executor "
               f"{executors[0] if len(executors) == 1 else 'both'}"
               + (f" --spin {spin_us:g}" if spin_us else ""))
    section = Section(
        title or f"Realtime at 1 kHz: {duration} s of learning iterations of paper_case1 "
                 f"({scheduling} scheduling)",
        markdown_table(["host", "executor", "recording", "scheduling",
                        "late commands (in window)", "latency p50 us", "latency p99 us",
                        "latency max us", "tick late p99 us", "tick late max us",
                        "period jitter p99 us", "late total / held before take-over",
                        "samples in window", "iterations", "barrier samples", "fault",
                        "CPU % sim", "CPU % controller", "CPU % reference", "CPU % recorder",
                        "CPU steal %", "window", "load after"], rows),
        [f"`{command}`.  Latency, lateness and jitter are the simulator's (`sim_status`, 2 us "
         "bins, a percentile is its bin's upper edge) over the samples stamped at or after "
         "t0, i.e. the learning iterations; the 1 s lead-in and the take-over are excluded.  "
         "\"late commands\": samples whose command was not in by the next tick (applied "
         "more than one period after its sample's tick).  \"late total\" counts every "
         "sample since the start, including the samples before the controller's first "
         "command (\"held before take-over\").  CPU % is per process over the learning "
         "iterations (100 % = one core; composed: the one process of the simulator and the "
         "controller); \"CPU steal %\" is the share of all CPU time the hypervisor took "
         "from this VM meanwhile (`/proc/stat`).  The controller's barrier, valve-range and "
         "constraint faults are off (`faults.barrier:=false`, `faults.valve_range:=false`, "
         "`faults.constraint:=false`) so that every configuration runs its whole duration; "
         "\"barrier samples\" counts the samples at a barrier."], data)
    return [section]


def _choice(values: tuple[bool, ...]) -> str:
    return "both" if len(values) > 1 else ("yes" if values[0] else "no")


def _int(value: object) -> float:
    try:
        return float(int(str(value)))
    except ValueError:
        return float("nan")


def against_floor(trials: list[Section], before: list[Section], after: list[Section]
                  ) -> Section:
    """Late commands and latency of each realtime trial against the floor of the same run.

    ``trials``: :func:`run` sections; ``before``/``after``: :func:`floor.run` sections
    measured around them.  The floor is the mean of its late ticks before and after at
    the trial's scheduling, scaled to the trial's window (both 30 s in the issue).
    """
    floors = {when: {label: r for s in sections for label, r in s.data.items()}
              for when, sections in (("before", before), ("after", after))}
    rows = []
    data = {}
    for section in trials:
        for name, r in section.data.items():
            scheduling = r.get("scheduling", "")
            late = _int(r.get("late_commands_in_window", "x"))
            window_s = float(r.get("duration_s", "nan"))  # iterations of T = 1 s
            values = []
            for when in ("before", "after"):
                f = floors[when].get(scheduling)
                values.append(float("nan") if f is None else
                              f["late_ticks"] * (window_s / (f["ticks"] / 1e3)))
            floor_late = sum(values) / 2.0
            if floor_late > 0:
                ratio = late / floor_late
            else:
                ratio = 1.0 if late == 0 else float("inf")
            p99 = _int(r.get("latency_p99_us", "x"))
            late_met = ("n/a" if ratio != ratio else
                        "yes" if ratio <= LATE_OVER_FLOOR_TARGET else "no")
            p99_met = "n/a" if p99 != p99 else "yes" if p99 <= P99_TARGET_US else "no"
            host = name.split("_")[0]
            rows.append([host, scheduling, r.get("duration_s", "?"), f"{late:.0f}",
                         *(f"{v:.0f}" for v in values),
                         "n/a" if ratio != ratio else f"{ratio:.2f}", late_met,
                         r.get("latency_p50_us", "n/a"), r.get("latency_p99_us", "n/a"),
                         r.get("latency_max_us", "n/a"), p99_met,
                         r.get("fault", "").split(":")[0] or "none"])
            data[f"{name}_{scheduling.replace(' ', '')}"] = {
                "host": host, "scheduling": scheduling, "late": late,
                "floor_before": values[0], "floor_after": values[1], "ratio": ratio,
                "p99_us": p99}
    return Section(
        "Realtime against the floor of the same run: late commands and state-to-command "
        "latency",
        markdown_table(["host", "scheduling", "trial s", "late commands", "floor late before",
                        "floor late after", "late / floor",
                        f"<= {LATE_OVER_FLOOR_TARGET:g} x floor", "latency p50 us",
                        "latency p99 us", "latency max us", f"p99 <= {P99_TARGET_US:g} us",
                        "fault"], rows),
        ["`scripts/rosns .venv/bin/python bench/realtime.py --floor --duration 30 --priority "
         "10` makes this table for one scheduling (bench/run_all.py: both, the floor at both "
         f"before and after all the trials).  Load average now: {load_average()}.  "
         "Late commands: the trial's `late_commands_in_window` (a command not in by the next "
         "tick); floor late: the bare loop's ticks more than 1 ms late at the same scheduling "
         "(bench/floor.py) measured before and after the realtime trials, scaled to the "
         "trial's window; late / floor is against the mean of the two (a floor of 0 late "
         "ticks: 1 if the trial had none either, else inf).  Targets (issue 14): late <= "
         f"{LATE_OVER_FLOOR_TARGET:g} x floor, p99 <= {P99_TARGET_US:g} us."], data)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=int, default=30,
                        help="seconds of learning iterations per configuration (30)")
    parser.add_argument("--host", choices=("separate", "composed", "both"), default="both")
    parser.add_argument("--executor", choices=("events", "single", "both"), default="events")
    parser.add_argument("--record", choices=("yes", "no", "both"), default="yes")
    parser.add_argument("--priority", type=int, default=10,
                        help="SCHED_FIFO priority of the loop's processes (10; 0 = normal)")
    parser.add_argument("--spin", type=float, default=0.0,
                        help="the simulator's realtime.spin_window [us] (0 = sleep to each tick)")
    parser.add_argument("--floor", action="store_true",
                        help="measure the bare loop before and after, and compare")
    parser.add_argument("--quick", action="store_true", help="3 s, recording only")
    args = parser.parse_args(argv)
    records = {"yes": (True,), "no": (False,), "both": (True, False)}[args.record]
    if args.quick:
        args.duration, records = 3, (True,)
    before = floor.run(args.duration, (args.priority,), "before") if args.floor else []
    trials = run(args.duration, executors_argument(args.executor), records, args.priority,
                 spin_us=args.spin, hosts=hosts_argument(args.host))
    sections = before + trials
    if args.floor:
        after = floor.run(args.duration, (args.priority,), "after")
        sections += after + [against_floor(trials, before, after)]
    print_sections(sections)
    return 0


if __name__ == "__main__":
    sys.exit(main())
