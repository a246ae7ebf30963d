#!/usr/bin/env python3
"""The live view's cost to the 1 kHz loop: a realtime trial without and with the bridge.

    scripts/rosns .venv/bin/python bench/live_view.py [--duration 60] [--decimation 10]

Two realtime trials of paper_case1 (recording, EventsExecutor, the loop's nodes under
SCHED_FIFO ``--priority``, as bench/realtime.py runs them), the second with
pm_foxglove_bridge (normal scheduling) and a Foxglove WebSocket client subscribed to
every channel it serves (tests/support/foxglove_client.py), so the bridge does all it
does when Foxglove is open.  The loop's figures are the simulator's (``sim_status``,
over the learning iterations): late commands (a command not in by the next tick),
state-to-command latency, tick lateness; CPU % per node process; the load average
before and after each trial; the messages the client received per channel.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import common  # noqa: F401 - sets up the import path
from common import ROOT, Section, load_average, markdown_table, print_sections, run_ros_trial

sys.path.insert(0, str(ROOT / "tests"))

LOOP_NODES = ("pm_sim", "pm_ilc_controller", "pm_reference")
NODES = (*LOOP_NODES, "pm_recorder", "pm_foxglove_bridge")
PORT = 8771


def _client(port_holder: dict) -> object:
    """Return an ``after_start`` hook that connects a client once the bridge serves."""
    from support.foxglove_client import collect

    def hook(nodes, folder: Path) -> None:
        log = folder / "logs" / "pm_foxglove_bridge.log"
        deadline = time.monotonic() + 60
        while "on ws://" not in (log.read_text() if log.is_file() else ""):
            if time.monotonic() > deadline:
                raise RuntimeError(f"the bridge did not start serving: {log}")
            time.sleep(0.1)
        session, stop, thread = collect(f"ws://127.0.0.1:{PORT}", None, set())
        port_holder.update(session=session, stop=stop, thread=thread)
    return hook


def run(duration: int = 60, decimation: int = 10, priority: int = 10,
        log=sys.stderr) -> list[Section]:
    rows = []
    prefix = ({name: ["env", f"PM_ILC_RT_PRIORITY={priority}"] for name in LOOP_NODES}
              if priority else None)
    for bridge in (False, True):
        before = load_average()
        print(f"[bench/live_view] {duration} s realtime, bridge {'on' if bridge else 'off'} "
              f"(load {before})", file=log, flush=True)
        client: dict = {}
        r = run_ros_trial(duration, "realtime", True, "events", prefix=prefix,
                          controller_params={"faults.barrier": False,
                                             "faults.valve_range": False,
                                             "faults.constraint": False},
                          foxglove={"port": PORT, "decimation": decimation} if bridge else None,
                          after_start=_client(client) if bridge else None)
        received = "-"
        if bridge:
            client["stop"].set()
            client["thread"].join(10)
            session = client["session"]
            received = ", ".join(f"{t} {len(m)}" for t, m in sorted(session.messages.items())
                                 if m) + (f" (client error: {session.error})"
                                          if session.error else "")
        f = r.status_float
        cpu = [f"{r.cpu_percent[n]:.0f}" if n in r.cpu_percent else "-" for n in NODES]
        rows.append(["on" if bridge else "off", r.sim_status.get("late_commands_in_window", "?"),
                     f"{r.sim_status.get('late_commands', '?')} / "
                     f"{r.sim_status.get('samples_before_first_command', '?')}",
                     f"{f('latency_samples'):.0f}", f"{f('latency_p50_us'):.0f}",
                     f"{f('latency_p99_us'):.0f}", f"{f('tick_late_p99_us'):.0f}",
                     f"{r.iterations_seen}/{duration}",
                     r.fault.split(":")[0] if r.fault else "none", *cpu, before,
                     r.load_after, received])
    return [Section(
        f"Realtime at 1 kHz without and with the Foxglove bridge: {duration} s of learning "
        f"iterations of paper_case1 (decimation {decimation}, loop SCHED_FIFO {priority})",
        markdown_table(["bridge + client", "late commands (in window)",
                        "late total / held before take-over", "samples in window",
                        "latency p50 us", "latency p99 us", "tick late p99 us", "iterations",
                        "fault", *[f"CPU % {n}" for n in NODES], "load before",
                        "load after", "client received (messages per channel)"], rows),
        ["Late commands, latency and tick lateness are the simulator's (`sim_status`) over "
         "the learning iterations.  With the bridge, a client subscribed to every channel "
         "(tests/support/foxglove_client.py) received what is listed.  CPU % per node "
         "process over the learning iterations (100 % = one core)."], {})]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=int, default=60,
                        help="seconds of learning iterations per trial (60)")
    parser.add_argument("--decimation", type=int, default=10,
                        help="the bridge's decimation of the 1 kHz topics (10)")
    parser.add_argument("--priority", type=int, default=10,
                        help="SCHED_FIFO priority of the loop's nodes (10; 0 = normal)")
    args = parser.parse_args(argv)
    print_sections(run(args.duration, args.decimation, args.priority))
    return 0


if __name__ == "__main__":
    sys.exit(main())
