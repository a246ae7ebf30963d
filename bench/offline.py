#!/usr/bin/env python3
"""Offline speed: simulated seconds per wall second, and a gain sweep's throughput.

    .venv/bin/python bench/offline.py [--iterations 20] [--sets 100] [--repeat 5] [--quick]

1. One run of each paper scenario (:func:`pm_ilc_controller.simulation.simulate`,
   the law on Python floats): the wall time of ``--iterations`` learning
   iterations, best and median of ``--repeat`` runs, as a real-time factor
   (simulated s / wall s).
2. A sweep: ``--sets`` values of ``k2`` (30 .. 70) run at once through the array
   form of the same law (``batch_shape = (sets,)``), ``--iterations`` each.

No ROS.  The wall time is what ``simulate`` measures (the loop, without the
scenario set-up and the precondition check).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections


def run(iterations: int = 20, sets: int = 100, repeat: int = 5,
        cases: tuple[str, ...] = ("paper_case1", "paper_case2")) -> list[Section]:
    import numpy as np
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_controller.law import settings_from_arrays
    from pm_ilc_controller.simulation import simulate

    rows = []
    data = {}
    for case in cases:
        scenario = load_scenario(paper_scenario_path(case))
        simulate(scenario, 1)  # warm-up (imports, caches)
        walls = [simulate(scenario, iterations).wall_time for _ in range(repeat)]
        simulated = iterations * scenario.reference().period
        best, median = min(walls), statistics.median(walls)
        samples = iterations * scenario.reference().samples
        rows.append([case, iterations, f"{simulated:g}", f"{best:.3f}", f"{median:.3f}",
                     f"{simulated / median:.0f}x", f"{1e6 * median / samples:.1f}"])
        data[case] = {"wall_best_s": best, "wall_median_s": median,
                      "realtime_factor": simulated / median}
    single = Section(
        f"Offline: one run, {iterations} iterations (float law)",
        markdown_table(["scenario", "iterations", "simulated s", "wall s (best)",
                        "wall s (median)", "real-time factor (median)", "us per sample"], rows),
        [f"`.venv/bin/python bench/offline.py --iterations {iterations} --sets {sets} "
         f"--repeat {repeat}`.  "
         f"Best and median of {repeat} runs; `simulate(load_scenario(paper_scenario_path(case)), "
         f"{iterations}).wall_time`.  Load average after: {load_average()}."], data)

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    base = scenario.controller()
    settings = settings_from_arrays(base, k2=np.linspace(30.0, 70.0, sets))
    started = time.perf_counter()
    record = simulate(scenario, iterations, settings=settings, batch_shape=(sets,))
    total = time.perf_counter() - started
    simulated = iterations * scenario.reference().period
    samples = iterations * scenario.reference().samples
    sweep_rows = [[sets, iterations, f"{record.wall_time:.2f}", f"{total:.2f}",
                   f"{sets * simulated / record.wall_time:,.0f}",
                   f"{sets * samples / record.wall_time / 1e3:,.0f}",
                   f"{1e6 * record.wall_time / samples:.0f}"]]
    sweep = Section(
        f"Offline: gain sweep, {sets} parameter sets x {iterations} iterations (array law)",
        markdown_table(["sets", "iterations", "wall s (loop)", "wall s (with set-up and checks)",
                        "simulated set-seconds per wall s", "set-samples per wall ms",
                        "us per sample step (all sets)"], sweep_rows),
        [f"`.venv/bin/python bench/offline.py --iterations {iterations} --sets {sets} "
         f"--repeat {repeat}`.  "
         f"k2 = linspace(30, 70, {sets}) on paper_case1: `simulate(scenario, {iterations}, "
         f"settings=settings_from_arrays(base, k2=...), batch_shape=({sets},))`.  "
         f"Load average after: {load_average()}."],
        {"wall_s": record.wall_time, "total_s": total, "sets": sets})
    return [single, sweep]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--sets", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="2 iterations, 5 sets, 1 repeat")
    args = parser.parse_args(argv)
    if args.quick:
        args.iterations, args.sets, args.repeat = 2, 5, 1
    print_sections(run(args.iterations, args.sets, args.repeat))
    return 0


if __name__ == "__main__":
    sys.exit(main())
