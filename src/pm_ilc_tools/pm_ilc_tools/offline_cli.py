"""``pm_ilc_offline``: reproduce the paper's simulation offline (no ROS needed).

Runs the BLF-ILC law against the scenario's plant at the scenario's sample
rate for N iterations under the alignment condition, then prints the
per-iteration table and writes, per scenario, into ``--out/<scenario>/``:

* ``iterations.csv`` -- the table;
* ``fig_errors.png`` (Fig. 3 / 4), ``fig_control_first.png`` (Fig. 5),
  ``fig_control_last.png`` (Fig. 6), ``fig_convergence.png``, ``fig_states.png``,
  ``fig_energy.png`` (E_i(T) of (9) per iteration, :mod:`pm_ilc_tools.energy`);
* ``learning_buffers.npz`` -- the final u_ilc and theta_hat, with the scenario;
* ``scenario.yaml`` -- the full scenario as run (every parameter explicit).

With no scenario given it runs both of the paper's bound cases.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pm_description.scenario import PAPER_CASES, Scenario, ScenarioError, load_scenario, \
    paper_scenario_path, parse_overrides
from pm_description.trajectory import TrajectoryError

from . import figures
from .energy import trial_energy
from pm_ilc_controller.buffers import BufferFileError
from pm_ilc_controller.preconditions import desired_input_profile
from pm_ilc_controller.metrics import Limits, format_table, iteration_metrics, write_csv
from pm_ilc_controller.simulation import TrialRecord, simulate

__all__ = ["main", "run_scenario"]


def _limits(scenario: Scenario) -> Limits:
    s = scenario.controller()
    return Limits(float(s.kb1), float(s.kb2), scenario.position_limit, scenario.velocity_limit)


def run_scenario(scenario: Scenario, iterations: int, out_dir: Path | None, draw: bool = True,
                 log: Any = sys.stderr) -> tuple[TrialRecord, list[dict[str, Any]]]:
    """Simulate one scenario, report progress on ``log``, write its outputs to ``out_dir``."""
    limits = _limits(scenario)
    rows: list[dict[str, Any]] = []
    started = time.perf_counter()

    def progress(i: int, signals: dict[str, np.ndarray]) -> None:
        row = iteration_metrics(signals, limits, i)
        rows.append(row)
        if log is not None:
            print(f"[{scenario.name}] iteration {i:3d}/{iterations}  "
                  f"rms e1 {row['rms_e1']:.3e} m  max|e1|/kb1 {row['max_e1'] / limits.kb1:.3f}  "
                  f"max|gamma2|/kb2 {row['max_gamma2'] / limits.kb2:.3f}  "
                  f"({time.perf_counter() - started:.2f} s)", file=log, flush=True)

    record = simulate(scenario, iterations, progress=progress)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_csv(rows, out_dir / "iterations.csv")
        (out_dir / "scenario.yaml").write_text(scenario.to_yaml())
        assert record.buffers is not None
        record.buffers.save(out_dir / "learning_buffers.npz")
        if draw:
            draw_trial(record, rows, out_dir)
    return record, rows


def draw_trial(record: TrialRecord, rows: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Draw the figure set of one trial."""
    s = record.signals
    t = record.reference.times
    name = record.scenario.name
    limits = _limits(record.scenario)
    u_d = desired_input_profile(record.scenario.plant(), record.reference)
    last = record.iterations
    paths = [
        figures.error_profiles(t, s["e1"], s["e2"], s["gamma2"], limits.kb1, limits.kb2,
                               out_dir / "fig_errors.png",
                               f"{name} (kb1 = {limits.kb1:g} m, kb2 = {limits.kb2:g} m/s)"),
        figures.control_profile(t, s["u"][0], s["u_ilc"][0], s["u_r"][0], 1,
                                out_dir / "fig_control_first.png", name, u_d),
        figures.control_profile(t, s["u"][last - 1], s["u_ilc"][last - 1], s["u_r"][last - 1],
                                last, out_dir / "fig_control_last.png", name, u_d),
        figures.convergence({name: {k: [r[k] for r in rows] for k in ("iteration", "rms_e1",
                                                                      "max_e1")}},
                            out_dir / "fig_convergence.png", f"learning convergence -- {name}"),
        figures.states_with_constraints(t, s["x1"], s["x2"], s["x1r"], s["x2r"], limits.ks1,
                                        limits.ks2, out_dir / "fig_states.png", name),
        figures.energy({name: trial_energy(record.scenario, [r["iteration"] for r in rows], s,
                                           record.lead_in.get("u"))},
                       out_dir / "fig_energy.png", f"composite energy (9) -- {name}"),
    ]
    return paths


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pm_ilc_offline",
        description="Offline BLF-ILC simulation of a pneumatic muscle (reproduces the paper's "
                    "Section V). With no --scenario/--case, runs both paper bound cases.")
    parser.add_argument("--scenario", action="append", default=[], type=Path,
                        help="scenario YAML (a ROS 2 params file); repeatable")
    parser.add_argument("--case", action="append", default=[], choices=PAPER_CASES,
                        help="a shipped scenario by name; repeatable")
    parser.add_argument("--iterations", type=int, default=20, help="learning iterations (20)")
    parser.add_argument("--out", type=Path, default=Path("results/offline"),
                        help="output folder (results/offline)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a parameter, e.g. --set gains.p=50.0; repeatable")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--quiet", action="store_true", help="no per-iteration progress")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    try:
        if args.iterations < 1:
            raise ScenarioError(f"--iterations {args.iterations} must be >= 1")
        paths = list(args.scenario) + [paper_scenario_path(c) for c in args.case]
        if not paths:
            paths = [paper_scenario_path(c) for c in PAPER_CASES]
        overrides = parse_overrides(args.set)
        scenarios = [load_scenario(p).with_values(**overrides) for p in paths]
        names = [s.name for s in scenarios]
        if len(set(names)) != len(names):
            raise ScenarioError(f"scenario names must differ to get separate outputs: {names}")
        summaries = []
        for scenario in scenarios:
            out_dir = args.out / scenario.name
            record, rows = run_scenario(scenario, args.iterations, out_dir,
                                        draw=not args.no_figures,
                                        log=None if args.quiet else sys.stderr)
            limits = _limits(scenario)
            print(format_table(rows, title=f"\n{scenario.name}: {args.iterations} iterations, "
                                           f"kb1 = {limits.kb1:g} m, kb2 = {limits.kb2:g} m/s"))
            worst = max(r["max_gamma2"] for r in rows) / limits.kb2
            summaries.append(
                f"{scenario.name}: rms e1 it 1 -> {args.iterations}: {rows[0]['rms_e1']:.3e} -> "
                f"{rows[-1]['rms_e1']:.3e} m (true {rows[-1]['rms_e1_true']:.3e} m); "
                f"largest |gamma2|/kb2 = {worst:.3f}; "
                f"{sum(r['barrier_samples'] for r in rows)} samples at the barrier's clamp, "
                f"{int(np.sum(record.signals['barrier_reached']))} at or past the barrier; "
                f"simulated {record.iterations * record.samples * record.dt:g} s in "
                f"{record.wall_time:.2f} s wall; outputs in {out_dir}/")
        print()
        for line in summaries:
            print(line)
        return 0
    except (ScenarioError, TrajectoryError, BufferFileError) as exc:
        print(f"pm_ilc_offline: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
