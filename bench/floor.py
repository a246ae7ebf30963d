#!/usr/bin/env python3
"""The machine's floor at 1 kHz: a bare Python loop sleeping to monotonic deadlines.

    .venv/bin/python bench/floor.py [--duration 30] [--priorities 0,10] [--quick]

What no stack on this machine can beat: a loop that does nothing but sleep to
``start + k * 1 ms`` (``time.monotonic_ns``, ``time.sleep``, 1 us timer slack:
how pm_sim's realtime tick thread waits, :mod:`pm_sim_node.sim_node`) and
notes how late it woke.  A tick more than one period (1 ms) late is the
counterpart of a late command of the realtime trial (a command not in by the
next tick, ``late_commands_in_window`` in ``sim_status``), so the issue's
target compares the two measured in the same run.

Each scheduling runs in a fresh process: normal, and SCHED_FIFO N (``--priorities``)
as the loop's nodes get it (``PM_ILC_RT_PRIORITY``,
:func:`pm_ros_common.realtime.apply_realtime_priority`); the table says whether
SCHED_FIFO was granted (it needs CAP_SYS_NICE or an rtprio limit).  No ROS.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from typing import Any

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections

PERIOD_NS = 1_000_000


def _loop(duration_s: float, priority: int) -> dict:
    """Tick for ``duration_s`` s at 1 kHz in this process; return the lateness statistics."""
    import time

    import numpy as np

    try:
        from pm_ros_common.realtime import (PRIORITY_ENV, apply_realtime_priority,
                                            set_thread_timer_slack)
    except ImportError:   # a --before tree from before pm_ros_common.realtime: the same calls
        PRIORITY_ENV, apply_realtime_priority, set_thread_timer_slack = _own_realtime()

    os.environ[PRIORITY_ENV] = str(priority)
    message = apply_realtime_priority() or "normal scheduling"
    granted = os.sched_getscheduler(0) == os.SCHED_FIFO
    set_thread_timer_slack()
    ticks = int(round(duration_s * 1e9 / PERIOD_NS))
    late = np.zeros(ticks, dtype=np.int64)
    monotonic_ns, sleep = time.monotonic_ns, time.sleep
    start = monotonic_ns() + 10 * PERIOD_NS
    for k in range(ticks):
        deadline = start + k * PERIOD_NS
        remaining = deadline - monotonic_ns()
        if remaining > 0:
            sleep(remaining * 1e-9)
        late[k] = monotonic_ns() - deadline
    p50, p99 = np.percentile(late, [50.0, 99.0])
    return {"ticks": ticks, "late_ticks": int(np.count_nonzero(late > PERIOD_NS)),
            "overruns_2ms": int(np.count_nonzero(late > 2 * PERIOD_NS)),
            "late_p50_us": float(p50) / 1e3, "late_p99_us": float(p99) / 1e3,
            "late_max_us": float(late.max()) / 1e3, "priority": priority,
            "fifo_granted": granted, "scheduling_message": message}


def _own_realtime() -> tuple[str, Any, Any]:
    """Return what :mod:`pm_ros_common.realtime` gives the loop, for a tree without it."""
    import ctypes

    def apply() -> str | None:
        priority = int(os.environ.get("PM_ILC_RT_PRIORITY", "0") or 0)
        if not priority:
            return None
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as exc:
            return f"SCHED_FIFO refused ({exc}); normal scheduling"
        return f"running under SCHED_FIFO priority {priority}"

    def slack(ns: int = 1_000) -> bool:
        return ctypes.CDLL(None).prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0  # TIMERSLACK

    return "PM_ILC_RT_PRIORITY", apply, slack


def scheduling_label(priority: int) -> str:
    """Return the table's name of a scheduling: 'normal' or 'SCHED_FIFO N'."""
    return f"SCHED_FIFO {priority}" if priority else "normal"


def measure(duration_s: float, priority: int) -> dict:
    """Run :func:`_loop` in a fresh process (a SCHED_FIFO must not leak into this one)."""
    out = subprocess.run([sys.executable, __file__, "--child", str(duration_s), str(priority)],
                         capture_output=True, text=True, timeout=duration_s + 120)
    try:
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        raise RuntimeError(f"floor loop ({scheduling_label(priority)}) failed:\n{out.stdout}\n"
                           f"{out.stderr[-2000:]}") from None


def run(duration_s: float = 30.0, priorities: tuple[int, ...] = (0, 10), when: str = "",
        log=sys.stderr) -> list[Section]:
    """Measure the floor at each of ``priorities``; ``when`` names the place in a run."""
    rows = []
    data = {}
    for priority in priorities:
        label = scheduling_label(priority)
        print(f"[bench/floor] {duration_s:g} s bare 1 kHz loop, {label} "
              f"(load {load_average()})", file=log, flush=True)
        before = load_average()
        r = measure(duration_s, priority)
        granted = ("-" if not priority else "yes" if r["fifo_granted"]
                   else f"no: {r['scheduling_message']}")
        rows.append([label, granted, r["ticks"], r["late_ticks"], r["overruns_2ms"],
                     f"{r['late_p50_us']:.0f}", f"{r['late_p99_us']:.0f}",
                     f"{r['late_max_us']:,.0f}", before, load_average()])
        data[label] = r
    title = f"Floor: the bare 1 kHz Python loop, {duration_s:g} s"
    if when:
        title += f" ({when} the realtime trials)"
    return [Section(
        title,
        markdown_table(["scheduling", "SCHED_FIFO granted", "ticks", "ticks > 1 ms late",
                        "ticks > 2 ms late", "lateness p50 us", "lateness p99 us",
                        "lateness max us", "load before", "load after"], rows),
        [f"`.venv/bin/python bench/floor.py --duration {duration_s:g} --priorities "
         f"{','.join(str(p) for p in priorities)}`: sleep to "
         "`start + k * 1 ms` (monotonic, 1 us timer slack, as pm_sim's tick thread), each "
         "scheduling in a fresh process; lateness = wake-up - deadline.  A tick > 1 ms "
         "late is what a late command is to the realtime trial."], data)]


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--child"]:
        print(json.dumps(_loop(float(argv[1]), int(argv[2]))))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per scheduling")
    parser.add_argument("--priorities", default="0,10",
                        help="the schedulings, comma-separated: 0 = normal, N = SCHED_FIFO N "
                             "(0,10)")
    parser.add_argument("--quick", action="store_true", help="2 s per scheduling")
    args = parser.parse_args(argv)
    try:
        priorities = tuple(int(p) for p in args.priorities.split(","))
    except ValueError:
        parser.error(f"--priorities {args.priorities!r} must be integers separated by commas")
    bad = [p for p in priorities if not 0 <= p <= 99]
    if bad:
        parser.error(f"--priorities: {bad[0]} must be in 0..99 (0 = normal scheduling)")
    if args.quick:
        args.duration = 2.0
    print_sections(run(args.duration, priorities))
    return 0


if __name__ == "__main__":
    sys.exit(main())
