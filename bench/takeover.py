#!/usr/bin/env python3
"""The controller's take-over: decoding the latched reference, and samples before the first command.

    scripts/rosns .venv/bin/python bench/takeover.py [--trials 5] [--repeats 50]

Two tables:

1. In this process (no ROS graph), paper_case1's ``reference_trajectory`` without
   and with the lead-in from rest of a realtime trial (1000 and 4000 points),
   ``--repeats`` times each: the
   milliseconds from its CDR bytes to the decoded trajectory, by rclpy's
   deserializer and :func:`~pm_ros_common.reference_codec.message_to_trajectory`
   (the old path) and by :func:`pm_ros_common.serialization.decode_reference` (what
   the controller calls), and the supervisor's
   :meth:`~pm_ilc_controller.supervisor.ControllerSupervisor.offer_reference`
   (validation and making the law).  Median and max.
2. ``--trials`` realtime trials of paper_case1 (every node its own process, as
   :func:`common.run_ros_trial` starts them; from rest, 1 s lead-in, 2 iterations):
   the plant's ``samples_before_first_command`` (``sim_status``: its samples
   before the controller's first command), and from the nodes' logs the wall time
   from the first state's stamp to pm_reference's "published" line and to the
   controller's "reference:" line (the reference taken).
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections, run_ros_trial

_LOG_TIME = re.compile(r"\[(\d+)\.(\d{9})\]")


class _QuietLog:
    def info(self, message: str) -> None:
        pass

    warning = error = info


def _timed(function: Callable[[], Any], repeats: int) -> tuple[list[float], Any]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append((time.perf_counter() - start) * 1e3)
    return times, result


def _cell(times: list[float]) -> str:
    return f"{statistics.median(times):.2f} / {max(times):.2f}"


def decode_table(repeats: int) -> Section:
    from rclpy.serialization import deserialize_message, serialize_message

    from pm_description import interface as api
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_controller.safety import SafetyConfig, safety_parameters
    from pm_ilc_controller.supervisor import ControllerSupervisor
    from pm_ros_common.qos import msg_type
    from pm_ros_common.reference_codec import message_to_trajectory, trajectory_to_message
    from pm_ros_common.serialization import decode_reference

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    reference = scenario.reference()
    lead = scenario.with_values(initial_state__mode="rest").lead_in(reference)   # realtime
    safety = SafetyConfig.from_values(
        scenario, {name: default for name, default, _ in safety_parameters(scenario)})
    kind = msg_type(api.REFERENCE_TRAJECTORY)
    t0_ns = 100 * api.NANOSECONDS_PER_SECOND
    rows = []
    for lead_in in (None, lead):
        data = serialize_message(trajectory_to_message(lead_in, reference, t0_ns))
        rclpy_ms, _ = _timed(lambda: message_to_trajectory(deserialize_message(data, kind)),
                             repeats)
        fast_ms, decoded = _timed(lambda: decode_reference(data, kind), repeats)
        assert not isinstance(decoded, str), decoded
        offer_ms = []
        for _ in range(repeats):
            supervisor = ControllerSupervisor(scenario, safety, _QuietLog(), lambda: None,
                                              lambda summary: None)
            start = time.perf_counter()
            taken = supervisor.offer_reference(decoded, t0_ns, t0_ns)
            offer_ms.append((time.perf_counter() - start) * 1e3)
            assert taken
        points = reference.samples + (lead_in.samples if lead_in is not None else 0)
        rows.append([points, len(data), _cell(rclpy_ms), _cell(fast_ms), _cell(offer_ms),
                     f"{statistics.median(fast_ms) + statistics.median(offer_ms):.2f}"])
    return Section(
        f"Decoding reference_trajectory in the controller ({repeats} repeats, load "
        f"{load_average()})",
        markdown_table(["points", "CDR bytes", "rclpy + message_to_trajectory ms (median / max)",
                        "decode_reference ms", "offer_reference ms (validation, law)",
                        "ready after receipt ms (medians)"], rows),
        ["The controller's `_on_reference` is `decode_reference` then `offer_reference`; "
         "the first column is what `decode_reference` did before it read the CDR bytes "
         "itself."])


def _log_ns(line: str) -> int | None:
    match = _LOG_TIME.search(line)
    return int(match.group(1)) * 1_000_000_000 + int(match.group(2)) if match else None


def _timeline(logs: Path) -> tuple[float, float]:
    """Return (ms from the first state stamp to the reference published, to it taken)."""
    published = taken = first = None
    for line in (logs / "pm_reference.log").read_text(errors="replace").splitlines():
        found = re.search(r"first state at (\d+) ns", line)
        if found and "published" in line:
            first, published = int(found.group(1)), _log_ns(line)
    for line in (logs / "pm_ilc_controller.log").read_text(errors="replace").splitlines():
        if "]: reference: " in line:
            taken = _log_ns(line)
    if first is None or published is None or taken is None:
        return float("nan"), float("nan")
    return (published - first) * 1e-6, (taken - first) * 1e-6


def takeover_table(trials: int, priority: int) -> Section:
    rows, held = [], []
    loop_nodes = ("pm_sim", "pm_ilc_controller", "pm_reference")
    prefix = ({name: ["env", f"PM_ILC_RT_PRIORITY={priority}"] for name in loop_nodes}
              if priority else None)
    for trial in range(1, trials + 1):
        with tempfile.TemporaryDirectory(prefix="pm_takeover_") as folder:
            load = load_average()
            result = run_ros_trial(2, "realtime", record=False, workdir=Path(folder),
                                   prefix=prefix)
            published_ms, taken_ms = _timeline(Path(folder) / "logs")
        samples = result.sim_status.get("samples_before_first_command", "?")
        if samples.isdigit():
            held.append(int(samples))
        rows.append([trial, samples, f"{published_ms:.1f}", f"{taken_ms:.1f}",
                     result.fault.split(":")[0] if result.fault else "none", load])
    summary = (f"median {statistics.median(held)}, max {max(held)} samples" if held
               else "no trial reported")
    return Section(
        f"Take-over in realtime trials of paper_case1 ({trials} trials, "
        f"{'SCHED_FIFO ' + str(priority) if priority else 'normal'} scheduling): {summary}",
        markdown_table(["trial", "samples before the first command",
                        "first state -> reference published ms",
                        "first state -> controller has the reference ms", "fault",
                        "load before"], rows),
        ["Samples: the plant's `samples_before_first_command` (`sim_status`). The times are "
         "wall-clock differences from the first state's stamp (pm_reference's log line) to "
         "the log lines' own stamps: pm_reference's after it built and published the "
         "trajectory, the controller's `reference:` line after `offer_reference` took it."])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5, help="realtime trials (5; 0 = none)")
    parser.add_argument("--repeats", type=int, default=50, help="decode repeats (50)")
    parser.add_argument("--priority", type=int, default=0,
                        help="SCHED_FIFO priority of the loop's nodes (0 = normal)")
    args = parser.parse_args(argv)
    sections = [decode_table(args.repeats)]
    if args.trials:
        sections.append(takeover_table(args.trials, args.priority))
    print_sections(sections)
    return 0


if __name__ == "__main__":
    sys.exit(main())
