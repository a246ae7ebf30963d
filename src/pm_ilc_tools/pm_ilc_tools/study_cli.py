r"""``pm_ilc_study``: a Monte-Carlo robustness study, in chunks, on Dask.

Every combination of the ``--grid`` axes (controller settings, as
``pm_ilc_sweep``), the ``--scale`` axes (factors on the plant's coefficients)
and the ``--seeds`` (sensor-noise generators) is one parameter set; the sets run
``--chunk`` at a time through the array form of the law
(:mod:`pm_ilc_tools.study`), on a Dask LocalCluster of ``--workers`` processes
by default, on any running scheduler with ``--scheduler tcp://HOST:PORT``, or in
this process with ``--scheduler serial``; the results are the same::

    pm_ilc_study --case paper_case1 --iterations 20 --grid k2=30:70:5 \
        --scale a=0.5:1.5:5 --scale c=0.8:1.2:5 --out studies/a_c

Printed: progress (chunks done / total, sets per second), then a table of the
final-iteration RMS e1 (the plant's true error) and the minimum barrier margin
``min(1 - max|e1|/kb1, 1 - max|gamma2|/kb2)`` over the sets (percentiles), and
the fractions of sets that reached a barrier, left the constraints
``|x1| < ks1``, ``|x2| < ks2``, or diverged -- per grid point (up to
``--table-rows``) and over all sets.  Written into ``--out``: ``study.csv`` (one
row per set: its inputs and figures, the columns of ``pm_ilc_sweep``'s and
more) and ``study.png`` (:func:`pm_ilc_tools.figures.study_distributions`).

Bad input is refused before anything runs, naming the value and the rule.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from pm_description.scenario import (PAPER_CASES, ScenarioError, load_scenario,
                                     paper_scenario_path, parse_overrides)
from pm_description.trajectory import TrajectoryError

from . import figures
from .study import (STUDY_COLUMNS, SUMMARY, StudyError, StudyPlan, StudyResult,
                    default_workers, parse_scale, parse_scheduler, parse_seeds, run_study,
                    summary_rows)
from .sweep_cli import SweepError, parse_axis

__all__ = ["main", "format_summary", "write_study_csv", "plot_study"]


def format_summary(result: StudyResult, table_rows: int = 20) -> str:
    """Return the summary table (Markdown), per grid point if at most ``table_rows``."""
    per_point = 1 < result.plan.grid_points <= table_rows
    headers = ["sets", "n"] + [h for h, _f in SUMMARY]
    body = []
    for label, count, values in summary_rows(result, per_point):
        cells = [label, str(count)]
        for (header, _f), v in zip(SUMMARY, values):
            if header.startswith(("at ", "constraint", "diverged")):
                cells.append(f"{100.0 * v:.1f}%")
            elif "[m]" in header:
                cells.append(f"{v:.3e}")
            else:
                cells.append(f"{v:.4f}")
        body.append(cells)
    widths = [max(len(h), *(len(c[i]) for c in body)) for i, h in enumerate(headers)]
    lines = ["| " + " | ".join(h.ljust(w) if i == 0 else h.rjust(w)
                               for i, (h, w) in enumerate(zip(headers, widths))) + " |",
             "|" + "|".join(("-" * (w + 2)) if i == 0 else ("-" * (w + 1) + ":")
                            for i, w in enumerate(widths)) + "|"]
    lines += ["| " + " | ".join(c.ljust(w) if i == 0 else c.rjust(w)
                                for i, (c, w) in enumerate(zip(cells, widths))) + " |"
              for cells in body]
    return "\n".join(lines)


def write_study_csv(result: StudyResult, path: Path) -> Path:
    """One row per set: ``set``, the grid settings, ``scale.<name>``, ``seed``, the figures."""
    path.parent.mkdir(parents=True, exist_ok=True)
    plan = result.plan
    inputs = [a.name for a in plan.grid] + [a.column for a in plan.scales] + ["seed"]
    names = inputs + [name for name, _h, _u in STUDY_COLUMNS]
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["set"] + names)
        columns = [result.columns[n].tolist() for n in names]
        for i, row in enumerate(zip(*columns)):
            writer.writerow([i] + [repr(v) if isinstance(v, float) else v for v in row])
    return path


def plot_study(result: StudyResult, path: Path, title: str = "") -> Path:
    """Draw the distributions; a curve per value of the first --scale axis (<= 6)."""
    plan, columns = result.plan, result.columns
    groups = None
    if plan.scales and len(plan.scales[0].values) <= 6:
        axis = plan.scales[0]
        groups = {f"{axis.name} x {v:g}": columns[axis.column] == v for v in axis.values}
    return figures.study_distributions(columns["final_rms_e1_true"], columns["min_margin"],
                                       path, groups=groups, title=title)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pm_ilc_study",
        description="Monte-Carlo robustness study offline: gain grid x plant-parameter "
                    "scalings x noise seeds, in chunks through the array form of the law, on "
                    "Dask (a LocalCluster by default) or serially; same results either way.")
    parser.add_argument("--scenario", type=Path, help="scenario YAML (a ROS 2 params file)")
    parser.add_argument("--case", choices=PAPER_CASES, default="paper_case1",
                        help="shipped scenario when no --scenario (paper_case1)")
    parser.add_argument("--grid", action="append", default=[], metavar="NAME=SPEC",
                        help="controller-setting axis, as pm_ilc_sweep: NAME=START:STOP:COUNT or "
                             "NAME=V1,V2,...; repeatable")
    parser.add_argument("--scale", action="append", default=[], metavar="NAME=SPEC",
                        help="plant-coefficient axis: factors on the scenario's value, "
                             "NAME=START:STOP:COUNT or NAME=F1,F2,... (> 0); repeatable")
    parser.add_argument("--seeds", default=None, metavar="SPEC",
                        help="noise seeds START:STOP or S1,S2,... (default: the scenario's "
                             "plant.noise.seed for every set)")
    parser.add_argument("--iterations", type=int, default=20, help="learning iterations (20)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a scenario parameter for every set; repeatable")
    parser.add_argument("--scheduler", default="local",
                        help="'local' (a Dask LocalCluster, the default), 'serial' (this "
                             "process), or a Dask scheduler address tcp://HOST:PORT")
    parser.add_argument("--workers", type=int, default=None,
                        help=f"LocalCluster worker processes (default: the cores, here "
                             f"{default_workers()})")
    parser.add_argument("--chunk", type=int, default=1000,
                        help="sets per task (1000; docs/studies.md says why)")
    parser.add_argument("--connect-timeout", type=float, default=10.0,
                        help="seconds to wait for a --scheduler address (10)")
    parser.add_argument("--max-sets", type=int, default=1_000_000,
                        help="refuse a larger study (1000000)")
    parser.add_argument("--table-rows", type=int, default=20,
                        help="a row per grid point when there are at most this many (20)")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for study.csv and study.png (default: print only)")
    parser.add_argument("--quiet", action="store_true", help="no per-chunk progress")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    try:
        if args.iterations < 1:
            raise StudyError(f"--iterations {args.iterations} must be >= 1")
        if args.connect_timeout is not None and not args.connect_timeout > 0:
            raise StudyError(f"--connect-timeout {args.connect_timeout} must be > 0 (seconds)")
        scheduler = parse_scheduler(args.scheduler)
        path = args.scenario if args.scenario is not None else paper_scenario_path(args.case)
        scenario = load_scenario(path).with_values(**parse_overrides(args.set))
        model = str(scenario.get("plant.model"))
        grid = tuple(parse_axis(text) for text in args.grid)
        names = [a.name for a in grid]
        if len(set(names)) != len(names):
            raise StudyError(f"--grid names each setting once; got {', '.join(names)}")
        scales = tuple(parse_scale(text, model) for text in args.scale)
        names = [a.name for a in scales]
        if len(set(names)) != len(names):
            raise StudyError(f"--scale names each coefficient once; got {', '.join(names)}")
        seeds = (parse_seeds(args.seeds) if args.seeds is not None
                 else (int(scenario.get("plant.noise.seed")),))
        plan = StudyPlan(scenario, grid, scales, seeds, args.iterations)
        if plan.sets > args.max_sets:
            raise StudyError(f"the study has {plan.sets} sets, more than --max-sets "
                             f"{args.max_sets}")
        print(f"[pm_ilc_study] {scenario.name}: {plan.sets} sets ("
              + " x ".join([f"{len(a.values)} {a.name}" for a in grid]
                           + [f"{len(a.values)} scale.{a.name}" for a in scales]
                           + [f"{len(seeds)} seeds"])
              + f") x {args.iterations} iterations, chunks of {args.chunk}", file=sys.stderr,
              flush=True)
        result = run_study(plan, chunk=args.chunk, scheduler=scheduler, workers=args.workers,
                           connect_timeout=args.connect_timeout,
                           log=None if args.quiet else sys.stderr)
    except (StudyError, SweepError, ScenarioError, TrajectoryError) as exc:
        print(f"pm_ilc_study: error: {exc}", file=sys.stderr)
        return 2
    simulated = plan.sets * args.iterations * scenario.reference().period
    print(f"{scenario.name}: {plan.sets} sets x {args.iterations} iterations in "
          f"{result.chunks} chunks on {result.where}: {result.wall_time:.2f} s wall "
          f"({plan.sets / result.wall_time:,.0f} sets/s, {simulated / result.wall_time:,.0f} "
          f"simulated set-seconds per second)\n")
    print(format_summary(result, args.table_rows))
    if result.errors:
        index, message = result.errors[0]
        print(f"\n{len(result.errors)} sets diverged (NaN in the CSV); the first, set {index}: "
              f"{message}")
    worst = np.nanmin(result.columns["min_margin"]) if plan.sets else math.nan
    print(f"\nsmallest barrier margin over the study: {worst:.4f}"
          + (" (a barrier was reached)" if not worst > 0 else ""))
    if args.out is not None:
        csv_path = write_study_csv(result, args.out / "study.csv")
        png = plot_study(result, args.out / "study.png",
                         title=f"{scenario.name}: {plan.sets} sets x {args.iterations} "
                               "iterations")
        print(f"\ntable: {csv_path}\nplot:  {png}")
    return 0  # diverged sets are a finding of the study, reported above, not a failure


if __name__ == "__main__":
    sys.exit(main())
