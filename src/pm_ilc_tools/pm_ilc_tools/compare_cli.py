"""``pm_ilc_compare``: the BLF-ILC law against the baselines -- one table, one figure.

Offline (the default) it runs every law (``controller.law``: ``blf_ilc``, the
paper's; ``p_ilc``, P-type ILC; ``pd``, PD feedback; ``pd_ilc``, PD plus P-type
learning -- see
:mod:`pm_ilc_controller.baselines`) on both of the paper's bound cases, for N
iterations each (20), on the same plant from the same initial condition, and
prints one table, a row per case and law:

* RMS e1 at iterations 1, 5 and N, max |e1| at iteration N;
* max |gamma2|/kb2 over all iterations (gamma2 as the BLF law computes it;
  for the baselines it is reported, nothing keeps it below 1);
* whether the constraints ``|x1| < ks1`` and ``|x2| < ks2`` held at every
  sample, and the number of samples at or past a barrier;
* max |u| over all iterations.

It writes into ``--out`` (``results/comparison``): ``comparison.csv`` (the
table), ``iterations.csv`` (the per-iteration table of every run:
:data:`pm_ilc_controller.metrics.COLUMNS` with ``case`` and ``law`` columns)
and ``fig_comparison.png`` (RMS e1 per iteration, log axis, every law and
case).

``--bags BAG...`` computes the same table and figure from recorded trials
instead (read with :func:`pm_ilc_tools.analysis.load_trial`; case and
law come from the scenario stored in each bag), e.g. the bags of::

    pm_bringup --case paper_case1 --set controller.law=pd --trial case1_pd

The iteration columns are the iteration labels 1, 5 and the last one; a
trial that lacks one shows ``-`` there.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from pm_description.scenario import LAWS, PAPER_CASES, Scenario, ScenarioError, load_scenario, \
    paper_scenario_path, parse_overrides
from pm_description.trajectory import TrajectoryError

from pm_ilc_controller.metrics import Limits, trial_table, write_csv
from pm_ilc_controller.simulation import simulate

__all__ = ["main", "ComparisonRow", "summarize", "run_offline", "load_bags", "format_comparison",
           "comparison_csv", "iterations_csv", "draw_comparison", "violating_iterations",
           "LAW_LABELS"]

#: How each law is named in the table and the figure.
LAW_LABELS = {"blf_ilc": "BLF-ILC", "p_ilc": "P-type ILC", "pd": "PD",
              "pd_ilc": "PD + P-type ILC"}

#: The iterations whose RMS e1 the table shows (the last one is added).
TABLE_ITERATIONS = (1, 5)


@dataclass
class ComparisonRow:
    """One case x law: the per-iteration table and the trial-wide figures of the comparison."""

    case: str
    law: str
    limits: Limits
    rows: list[dict[str, Any]]          # metrics.iteration_metrics per iteration
    max_gamma2_ratio: float             # max |gamma2| / kb2 over all iterations
    constraints_held: bool              # |x1| < ks1 and |x2| < ks2 at every sample
    barrier_samples: int                # samples with barrier_reached
    max_u: float                        # max |u| over all iterations, kPa
    source: str = "offline"

    @property
    def last_iteration(self) -> int:
        return int(self.rows[-1]["iteration"])

    def row_at(self, iteration: int) -> dict[str, Any] | None:
        for row in self.rows:
            if int(row["iteration"]) == iteration:
                return row
        return None


def summarize(case: str, law: str, signals: Mapping[str, np.ndarray], limits: Limits,
              rows: list[dict[str, Any]], present: np.ndarray | None = None,
              source: str = "offline") -> ComparisonRow:
    """Return the comparison row of one trial from its per-sample signals ``[iteration, k]``.

    ``present`` marks the samples that exist (a bag may lack some); every
    trial-wide figure is taken over those only.
    """
    shape = np.asarray(signals["e1"]).shape
    keep = np.ones(shape, dtype=bool) if present is None else np.asarray(present, dtype=bool)

    def values(name: str) -> np.ndarray:
        return np.asarray(signals[name], dtype=float)[keep]

    x1, x2 = values("x1"), values("x2")
    held = bool(np.all(np.abs(x1) < limits.ks1) and np.all(np.abs(x2) < limits.ks2))
    return ComparisonRow(
        case=case, law=law, limits=limits, rows=rows,
        max_gamma2_ratio=float(np.max(np.abs(values("gamma2")))) / limits.kb2,
        constraints_held=held,
        barrier_samples=int(np.count_nonzero(values("barrier_reached"))),
        max_u=float(np.max(np.abs(values("u")))), source=source)


def _limits(scenario: Scenario) -> Limits:
    s = scenario.controller()
    return Limits(float(s.kb1), float(s.kb2), scenario.position_limit, scenario.velocity_limit)


def run_offline(scenarios: Sequence[Scenario], laws: Sequence[str], iterations: int,
                log: Any = sys.stderr) -> list[ComparisonRow]:
    """Simulate every scenario under every law (``controller.law`` overridden)."""
    out = []
    for scenario in scenarios:
        for law in laws:
            run = scenario.with_values(controller__law=law)
            started = time.perf_counter()
            record = simulate(run, iterations)
            limits = _limits(run)
            rows = trial_table(record.signals, limits)
            out.append(summarize(run.name, law, record.signals, limits, rows))
            if log is not None:
                print(f"[pm_ilc_compare] {run.name} / {law}: {iterations} iterations, rms e1 "
                      f"{rows[0]['rms_e1']:.3e} -> {rows[-1]['rms_e1']:.3e} m "
                      f"({time.perf_counter() - started:.2f} s)", file=log, flush=True)
    return out


def load_bags(bags: Sequence[Path], log: Any = sys.stderr) -> list[ComparisonRow]:
    """Return the comparison rows of recorded trials (:func:`pm_ilc_tools.analysis.load_trial`)."""
    from .analysis import load_trial

    out = []
    for bag in bags:
        trial = load_trial(bag)
        if trial.iteration_count == 0:
            raise ScenarioError(f"{bag}: no complete learning iteration recorded")
        law = trial.scenario.controller().law
        out.append(summarize(trial.scenario.name, law, trial.signals, trial.limits,
                             trial.table(), trial.present, source=str(bag)))
        if log is not None:
            print(f"[pm_ilc_compare] {bag}: {trial.scenario.name} / {law}, "
                  f"{trial.iteration_count} iterations", file=log, flush=True)
    return out


def _iterations_shown(results: Sequence[ComparisonRow]) -> list[int]:
    last = max(r.last_iteration for r in results)
    return sorted({i for i in TABLE_ITERATIONS if i <= last} | {last})


def _table_cells(result: ComparisonRow, shown: Sequence[int]) -> list[tuple[str, Any]]:
    """(CSV column, value) of one table row; None where the trial lacks that iteration."""
    cells: list[tuple[str, Any]] = [("case", result.case), ("law", result.law)]
    for i in shown:
        row = result.row_at(i)
        cells.append((f"rms_e1_it{i}_m", None if row is None else float(row["rms_e1"])))
    cells += [
        ("last_iteration", result.last_iteration),
        ("max_e1_last_m", float(result.rows[-1]["max_e1"])),
        ("max_gamma2_over_kb2", result.max_gamma2_ratio),
        ("constraints_held", "yes" if result.constraints_held else "no"),
        ("barrier_samples", result.barrier_samples),
        ("max_u_kPa", result.max_u),
        ("source", result.source),
    ]
    return cells


def format_comparison(results: Sequence[ComparisonRow], title: str = "") -> str:
    """Format the comparison as one fixed-width text table."""
    shown = _iterations_shown(results)
    lasts = {r.last_iteration for r in results}
    last = f"it {lasts.pop()}" if len(lasts) == 1 else "last it"
    headers = (["case", "law"] + [f"rms e1 it {i}" for i in shown]
               + [f"max|e1| {last}", "max|g2|/kb2", "|x|<ks held", "barrier", "max|u|"])
    units = ["", ""] + ["[m]"] * len(shown) + ["[m]", "", "", "[samples]", "[kPa]"]
    body = []
    for r in results:
        cells = dict(_table_cells(r, shown))
        text = [r.case, LAW_LABELS.get(r.law, r.law)]
        text += ["-" if cells[f"rms_e1_it{i}_m"] is None else f"{cells[f'rms_e1_it{i}_m']:.3e}"
                 for i in shown]
        text += [f"{cells['max_e1_last_m']:.3e}", f"{r.max_gamma2_ratio:.3f}",
                 cells["constraints_held"], str(r.barrier_samples), f"{r.max_u:.2f}"]
        body.append(text)
    widths = [max(len(h), len(u), *(len(b[i]) for b in body))
              for i, (h, u) in enumerate(zip(headers, units))]
    align = [str.ljust, str.ljust] + [str.rjust] * (len(headers) - 2)
    lines = [title] if title else []
    lines.append("  ".join(a(h, w) for a, h, w in zip(align, headers, widths)).rstrip())
    lines.append("  ".join(a(u, w) for a, u, w in zip(align, units, widths)).rstrip())
    lines.extend("  ".join(a(v, w) for a, v, w in zip(align, b, widths)) for b in body)
    return "\n".join(lines)


def comparison_csv(results: Sequence[ComparisonRow], path: Path | None = None) -> str:
    """Format the table as CSV, full precision (an empty cell where a trial lacks an iteration)."""
    shown = _iterations_shown(results)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    for j, r in enumerate(results):
        cells = _table_cells(r, shown)
        if j == 0:
            writer.writerow([name for name, _ in cells])
        writer.writerow(["" if v is None else repr(v) if isinstance(v, float) else v
                         for _, v in cells])
    text = buf.getvalue()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return text


def iterations_csv(results: Sequence[ComparisonRow], path: Path | None = None) -> str:
    """Every run's per-iteration table (:func:`metrics.write_csv`) with ``case``, ``law``."""
    blocks = [write_csv(r.rows, extra={"case": r.case, "law": r.law}) for r in results]
    text = blocks[0] + "".join(b.split("\n", 1)[1] for b in blocks[1:]) if blocks else ""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return text


def violating_iterations(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[int]]:
    """Return the iterations that violated a constraint or crossed a barrier (table margins).

    ``constraint``: ``|x1| >= ks1`` or ``|x2| >= ks2`` somewhere in the iteration
    (margin_ks1 or margin_ks2 <= 0); ``barrier``: ``|e1| >= kb1`` or
    ``|gamma2| >= kb2`` (margin_kb1 or margin_kb2 <= 0).
    """
    def where(*columns: str) -> list[int]:
        return [int(r["iteration"]) for r in rows if any(r[c] <= 0.0 for c in columns)]

    return {"constraint": where("margin_ks1", "margin_ks2"),
            "barrier": where("margin_kb1", "margin_kb2")}


def draw_comparison(results: Sequence[ComparisonRow], path: Path) -> Path:
    """RMS e1 per iteration (log axis): colour by law, marker fill and line style by case.

    The first case's markers are filled, the others' open and larger, so two
    cases whose curves coincide (a law that does not use kb1, kb2 gives the
    same run in both bound cases) both stay visible; such a curve says so in
    its label.  Iterations that crossed a barrier or violated a constraint are
    marked (:func:`violating_iterations`).
    """
    from . import figures  # matplotlib only when drawing

    cases = list(dict.fromkeys(r.case for r in results))
    laws = list(dict.fromkeys(r.law for r in results))
    markers = ("o", "s", "^", "v", "D")
    lines = ("-", "--", ":", "-.")
    series: dict[str, dict[str, list[float]]] = {}
    styles: dict[str, dict[str, Any]] = {}
    marks: dict[str, dict[str, list[int]]] = {}
    drawn: list[tuple[ComparisonRow, str]] = []
    for r in results:
        label = f"{r.case}, {LAW_LABELS.get(r.law, r.law)}"
        values = {name: [row[name] for row in r.rows] for name in ("iteration", "rms_e1")}
        same = [other.case for other, _ in drawn if other.law == r.law
                and [row["rms_e1"] for row in other.rows] == values["rms_e1"]]
        if same:
            label += f" (identical to {same[0]})"
        series[label] = values
        drawn.append((r, label))
        j, c = laws.index(r.law), cases.index(r.case)
        styles[label] = {"color": f"C{j}", "marker": markers[j % len(markers)],
                         "linestyle": lines[c % len(lines)],
                         "ms": 4 if c == 0 else 8, "lw": 1.6 if c == 0 else 1.0,
                         "markerfacecolor": f"C{j}" if c == 0 else "none"}
        marks[label] = violating_iterations(r.rows)
    return figures.convergence(series, path, "BLF-ILC against the baselines: RMS $e_1$ per "
                               "iteration", columns=("rms_e1",), styles=styles, marks=marks)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pm_ilc_compare",
        description="Compare the paper's BLF-ILC law with the P-type ILC, PD and PD + P-type "
                    "ILC baselines: one "
                    "table (printed, and CSV) and one figure. Offline by default (both paper "
                    "bound cases, every law); --bags computes the same from recorded trials.")
    parser.add_argument("--bags", nargs="+", type=Path, metavar="BAG",
                        help="recorded trials (bags/<trial>/) to compare instead of simulating")
    parser.add_argument("--case", action="append", default=[], choices=PAPER_CASES,
                        help="a shipped scenario by name; repeatable (default: both)")
    parser.add_argument("--scenario", action="append", default=[], type=Path,
                        help="scenario YAML; repeatable")
    parser.add_argument("--law", action="append", default=[], choices=LAWS,
                        help="a law to run; repeatable (default: all)")
    parser.add_argument("--iterations", type=int, default=20, help="learning iterations (20)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a scenario parameter for every run (not controller.law: "
                             "use --law); repeatable")
    parser.add_argument("--out", type=Path, default=Path("results/comparison"),
                        help="output folder (results/comparison)")
    parser.add_argument("--quiet", action="store_true", help="no per-run progress")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    log = None if args.quiet else sys.stderr
    try:
        if args.bags:
            if args.case or args.scenario or args.law or args.set:
                raise ScenarioError("--bags takes the scenario and the law from each bag; "
                                    "--case, --scenario, --law and --set do not apply")
            from .analysis import BagAnalysisError
            try:
                results = load_bags(args.bags, log)
            except BagAnalysisError as exc:
                raise ScenarioError(str(exc)) from None
            title = f"{len(results)} recorded trials"
        else:
            if args.iterations < 1:
                raise ScenarioError(f"--iterations {args.iterations} must be >= 1")
            overrides = parse_overrides(args.set)
            if "controller__law" in overrides:
                raise ScenarioError("--set controller.law: choose the laws with --law")
            paths = list(args.scenario) + [paper_scenario_path(c) for c in args.case]
            if not paths:
                paths = [paper_scenario_path(c) for c in PAPER_CASES]
            scenarios = [load_scenario(p).with_values(**overrides) for p in paths]
            laws = list(dict.fromkeys(args.law)) or list(LAWS)
            results = run_offline(scenarios, laws, args.iterations, log)
            title = (f"offline, {args.iterations} iterations, the same plant and initial "
                     "condition for every law")
    except (ScenarioError, TrajectoryError) as exc:
        print(f"pm_ilc_compare: error: {exc}", file=sys.stderr)
        return 2
    print(format_comparison(results, title=f"BLF-ILC against the baselines ({title})"))
    written = [args.out / "comparison.csv", args.out / "iterations.csv"]
    comparison_csv(results, written[0])
    iterations_csv(results, written[1])
    written.append(draw_comparison(results, args.out / "fig_comparison.png"))
    print("\nwritten: " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
