#!/usr/bin/env python3
"""Robustness study speed: a single run's real-time factor, a 10,000-set study's wall time.

    .venv/bin/python bench/study.py [--workers 2] [--chunk 1000] [--no-serial] [--quick]
                                    [--max-load 2.5 --wait 300]

1. One 20-iteration run of paper_case1 (the float law, ``simulate``): wall time,
   best and median of ``--repeat``, as a real-time factor (simulated s / wall s).
   Target (issue 14): >= 100 x real time.
2. A study of 10 k2 x 10 c-scalings x 10 K-scalings x 10 B-scalings = 10,000
   parameter sets x 20 iterations (:func:`pm_ilc_tools.study.run_study`), on a
   Dask LocalCluster of ``--workers`` processes in chunks of ``--chunk`` sets, and
   (unless ``--no-serial``) in this process for comparison; the two must give the
   same rows bit for bit (checked, printed).  Target: <= 60 s with 2 workers.
   The wall time is from the first task submitted to the last result in (the
   cluster's start-up is shown apart).

No ROS.  The machine may be shared: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections, quiet_wait


def single_run(iterations: int, repeat: int) -> Section:
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_controller.simulation import simulate

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    simulate(scenario, 1)  # warm-up (imports, caches)
    before = load_average()
    walls = [simulate(scenario, iterations).wall_time for _ in range(repeat)]
    simulated = iterations * scenario.reference().period
    best, median = min(walls), statistics.median(walls)
    rows = [["paper_case1", iterations, f"{simulated:g}", f"{best:.3f}", f"{median:.3f}",
             f"{simulated / best:.0f}x", f"{simulated / median:.0f}x", ">= 100x"]]
    return Section(
        f"Offline: one run, {iterations} iterations (float law)",
        markdown_table(["scenario", "iterations", "simulated s", "wall s (best)",
                        "wall s (median)", "real-time factor (best)",
                        "real-time factor (median)", "target"], rows),
        [f"{repeat} runs of `simulate(load_scenario(paper_scenario_path('paper_case1')), "
         f"{iterations}).wall_time`.  Load average before: {before}; after: "
         f"{load_average()}."],
        {"wall_best_s": best, "wall_median_s": median, "realtime_factor": simulated / median})


def study_plan(iterations: int, per_axis: int):  # -> StudyPlan
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_tools.study import StudyPlan, parse_scale
    from pm_ilc_tools.sweep_cli import parse_axis

    scenario = load_scenario(paper_scenario_path("paper_case1"))
    n = per_axis
    return StudyPlan(scenario, (parse_axis(f"k2=30:70:{n}"),),
                     (parse_scale(f"c=0.8:1.2:{n}", "benchmark"),
                      parse_scale(f"stiffness_low_pressure_mean=0.8:1.2:{n}", "benchmark"),
                      parse_scale(f"damping_inflation_mean=0.8:1.2:{n}", "benchmark")),
                     (0,), iterations)


def study(iterations: int, per_axis: int, workers: int, chunk: int, serial: bool,
          max_load: float = 0.0, wait: float = 0.0) -> Section:
    import numpy as np
    from pm_ilc_tools.study import run_study

    plan = study_plan(iterations, per_axis)
    rows = []
    data = {}
    runs = [("local", workers)] + ([("serial", 1)] if serial else [])
    results = {}
    for scheduler, count in runs:
        if max_load > 0:
            quiet_wait(max_load, wait)
        before = load_average()
        started = time.perf_counter()
        result = run_study(plan, chunk=chunk, scheduler=scheduler, workers=count, log=None)
        total = time.perf_counter() - started
        results[scheduler] = result
        label = (f"Dask LocalCluster, {count} worker processes" if scheduler == "local"
                 else "serial (one process, no Dask)")
        target = "<= 60 s" if scheduler == "local" and count == 2 else ""
        rows.append([label, plan.sets, iterations, chunk, result.chunks,
                     f"{result.wall_time:.1f}", f"{total:.1f}",
                     f"{plan.sets / result.wall_time:,.0f}", f"{result.cpu_time:.1f}",
                     f"{result.cpu_time / count:.1f}", target, before, load_average()])
        data[scheduler] = {"wall_s": result.wall_time, "total_s": total, "workers": count,
                           "cpu_s": result.cpu_time}
    data["sets"], data["iterations"] = plan.sets, iterations
    n = per_axis
    notes = [f"`.venv/bin/python bench/study.py --iterations {iterations} --per-axis {n} "
             f"--workers {workers} --chunk {chunk}{'' if serial else ' --no-serial'}` (its "
             "study table).  "
             f"paper_case1, {n} k2 (30..70) x {n} c x {n} stiffness_low_pressure_mean x {n} "
             f"damping_inflation_mean scalings (0.8..1.2) = {plan.sets} sets: "
             f"`pm_ilc_study --grid k2=30:70:{per_axis} --scale c=0.8:1.2:{per_axis} "
             f"--scale stiffness_low_pressure_mean=0.8:1.2:{per_axis} --scale "
             f"damping_inflation_mean=0.8:1.2:{per_axis} --iterations {iterations} "
             f"--chunk {chunk} --workers {workers}`.  'wall s' runs from the first task "
             "submitted to the last result in; 'with start-up' adds the precondition check "
             "and the cluster's start and stop.  'CPU s (chunks)' is the CPU time the chunks "
             "took (each its thread's): the work, whatever else the machine runs; divided by "
             "the workers it is the wall time the study would take on that many idle cores "
             "(an estimate, not a measurement)."]
    if "serial" in results:
        a, b = results["local"].columns, results["serial"].columns
        same = all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
        notes.append(f"Rows of the two runs identical bit for bit: {'yes' if same else 'NO'}.")
        data["identical"] = same
    return Section(f"Robustness study: {plan.sets} sets x {iterations} iterations",
                   markdown_table(["run", "sets", "iterations", "chunk", "chunks", "wall s",
                                   "wall s with start-up", "sets per s", "CPU s (chunks)",
                                   "CPU s / workers", "target",
                                   "load before", "load after"], rows), notes, data)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--per-axis", type=int, default=10, help="values per axis (10: 10^4)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--chunk", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--no-serial", action="store_true", help="skip the serial comparison")
    parser.add_argument("--max-load", type=float, default=0.0,
                        help="before each study run wait (at most --wait s) for the 1-minute "
                             "load average to drop below this (0: do not wait)")
    parser.add_argument("--wait", type=float, default=300.0)
    parser.add_argument("--quick", action="store_true",
                        help="2 iterations, 3 values per axis (81 sets), 1 repeat")
    args = parser.parse_args(argv)
    if args.quick:
        args.iterations, args.per_axis, args.repeat = 2, 3, 1
        args.chunk = min(args.chunk, 20)
    print_sections([single_run(20 if not args.quick else 2, args.repeat),
                    study(args.iterations, args.per_axis, args.workers, args.chunk,
                          not args.no_serial, args.max_load, args.wait)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
