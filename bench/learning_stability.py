#!/usr/bin/env python3
"""Long trials: learning over 300 iterations, with and without the Q-filter.

    .venv/bin/python bench/learning_stability.py [--iterations 300] [--cutoff 20.0]
                                                 [--forgetting 0.0] [--quick]

For each paper case, at the shipped gains (p = q = 100), at p = q = 2000 and at
the best gains ``pm_ilc_sweep`` finds (the smallest RMS e1 after 20 iterations
with no barrier sample, over the grid :data:`SWEEP_GRID`; both with
``barrier.clamp_ratio = 0.8`` as the clamp precondition asks for high gains),
the offline run
(:func:`pm_ilc_controller.simulation.simulate`) with the learning filters off
(the paper's law) and with the Q-filter (``learning.q_filter_cutoff_hz``,
docs/learning.md).  The targets (issue 12): RMS e1 never rises more than 10 %
above its running minimum, and max |u| stays within 10 % of iteration 20's.
A second table: what the filter costs, once per iteration (never per sample).
No ROS.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import common  # noqa: F401 - sets up the import path
from common import Section, load_average, markdown_table, print_sections

#: (label, overrides of the shipped controller settings); the sweep's best is added per case
GAINS = (("shipped p=q=100", {}),
         ("p=q=2000", {"p": 2000.0, "q": 2000.0, "barrier_clamp_ratio": 0.8}))

#: The gain grid the sweep searches (pm_ilc_sweep --grid syntax), at clamp 0.8.
SWEEP_GRID = ("p=100,300,1000,2000,5000", "q=100,300,1000,2000,5000")
SWEEP_CLAMP = 0.8


def sweep_best(case: str, iterations: int = 20) -> tuple[str, dict]:
    """Return the label and settings of the grid point pm_ilc_sweep finds best.

    Best: the smallest final RMS e1 among the sets with no barrier sample and a
    positive barrier margin over every iteration (as ``pm_ilc_sweep`` reports it).
    """
    from pm_description.scenario import load_scenario, paper_scenario_path, parse_overrides
    from pm_ilc_tools.sweep_cli import parse_axis, run_sweep

    scenario = load_scenario(paper_scenario_path(case)).with_values(
        **parse_overrides([f"barrier.clamp_ratio={SWEEP_CLAMP}"]))
    axes = [parse_axis(text) for text in SWEEP_GRID]
    rows, _wall = run_sweep(scenario, axes, iterations, log=None)
    inside = [r for r in rows if r["barrier_samples"] == 0 and r["min_margin"] > 0.0]
    if not inside:
        raise SystemExit(f"{case}: no set of the sweep {' x '.join(SWEEP_GRID)} stays inside "
                         "the barriers")
    best = min(inside, key=lambda r: r["final_rms_e1"])
    label = f"sweep best p={best['p']:g} q={best['q']:g}"
    return label, {"p": float(best["p"]), "q": float(best["q"]),
                   "barrier_clamp_ratio": SWEEP_CLAMP}


def history(scenario, settings, iterations):
    """RMS e1 (m) and max |u| (kPa) of every iteration, and barrier samples in all."""
    import numpy as np
    from pm_ilc_controller.simulation import simulate

    rms, peak, barrier = [], [], [0]

    def keep(_i, signals):
        rms.append(float(np.sqrt(np.mean(signals["e1"] ** 2))))
        peak.append(float(np.max(np.abs(signals["u"]))))
        barrier[0] += int(np.count_nonzero(signals["barrier_reached"]))

    simulate(scenario, iterations, settings=settings, progress=keep, keep_signals=False)
    return np.array(rms), np.array(peak), barrier[0]


def run(iterations: int = 300, cutoff: float = 20.0, forgetting: float = 0.0,
        cases: tuple[str, ...] = ("paper_case1", "paper_case2"),
        gains: tuple = GAINS, sweep: bool = True) -> list[Section]:
    import numpy as np
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_controller.buffers import LearningBuffers
    from pm_ilc_controller.learning_filter import LearningFilter

    reference_row = min(20, iterations) - 1
    rows = []
    verdicts = []
    for case in cases:
        scenario = load_scenario(paper_scenario_path(case))
        base = scenario.controller()
        for label, overrides in gains + ((sweep_best(case),) if sweep else ()):
            for filt_label, learning in (("off (paper)", {}),
                                         (f"Q {cutoff:g} Hz, lambda {forgetting:g}",
                                          {"q_filter_cutoff_hz": cutoff,
                                           "forgetting": forgetting})):
                settings = replace(base, **overrides, **learning)
                rms, peak, barrier = history(scenario, settings, iterations)
                rise = float(np.max(rms / np.minimum.accumulate(rms)) - 1.0)
                spread = float(np.max(np.abs(peak[reference_row:] / peak[reference_row] - 1.0)))
                ok = rise <= 0.10 and spread <= 0.10
                verdicts.append(ok)
                rows.append([case, label, filt_label, float(rms[0]), float(rms[reference_row]),
                             float(rms.min()), float(rms[-1]), f"{100 * rise:.1f} %",
                             float(peak[reference_row]), float(peak.max()),
                             f"{100 * spread:.1f} %", barrier, "yes" if ok else "no"])
    table = markdown_table(
        ["case", "gains", "learning filter", "rms e1 it 1 (m)", "it 20", "min", f"it {iterations}",
         "max rise over running min", "max\\|u\\| it 20 (kPa)", "max\\|u\\| all",
         "max\\|u\\| vs it 20",
         "barrier samples", "targets met"], rows)
    first = Section(f"Learning over {iterations} iterations (load {load_average()})", table, [
        "Targets: rise over the running minimum of RMS e1 <= 10 %, max|u| within 10 % of "
        "iteration 20's. The clamp is 0.8 at p = q >= 2000 and at the sweep's best (the clamp "
        "precondition refuses 0.97 there). The sweep's best: `pm_ilc_sweep --case CASE "
        f"--set barrier.clamp_ratio={SWEEP_CLAMP:g} "
        + " ".join(f"--grid {g}" for g in SWEEP_GRID)
        + "` (20 iterations), the smallest final RMS e1 with no barrier sample."],
        {"all_met_with_filter": all(verdicts[1::2])})

    # The filter's cost: one rfft/irfft of the N-sample buffer at each iteration boundary.
    samples = 1000
    buffers = LearningBuffers(np.random.default_rng(0).normal(size=samples),
                              np.zeros((samples, 2)), 1)
    shipped = load_scenario(paper_scenario_path(cases[0])).controller()
    filt = LearningFilter(replace(shipped, q_filter_cutoff_hz=cutoff), samples, 1e-3)
    repeat = 2000
    started = time.perf_counter()
    for _ in range(repeat):
        filt.apply(buffers)
    per_call = (time.perf_counter() - started) / repeat
    cost = Section("Q-filter cost at the iteration boundary", markdown_table(
        ["samples per iteration", "apply() per iteration (us)", "per sample (us, amortised)"],
        [[samples, per_call * 1e6, per_call * 1e6 / samples]]),
        ["Nothing runs per sample: the filter is applied once, in finish_iteration()."])
    return [first, cost]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--cutoff", type=float, default=20.0,
                        help="learning.q_filter_cutoff_hz of the filtered runs (20.0)")
    parser.add_argument("--forgetting", type=float, default=0.0,
                        help="learning.forgetting of the filtered runs (0.0)")
    parser.add_argument("--quick", action="store_true",
                        help="a smoke run: 30 iterations, case 1, shipped and p=q=2000, no sweep")
    args = parser.parse_args(argv)
    if args.quick:
        sections = run(30, args.cutoff, args.forgetting, ("paper_case1",), GAINS, sweep=False)
    else:
        sections = run(args.iterations, args.cutoff, args.forgetting)
    print_sections(sections)
    return 0 if sections[0].data["all_met_with_filter"] else 1


if __name__ == "__main__":
    sys.exit(main())
