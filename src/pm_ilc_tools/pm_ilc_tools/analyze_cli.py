"""``pm_ilc_analyze``: the per-iteration table, figures and a re-run check of recorded trials.

Reads each bag alone (no simulation, no ROS graph; see
:mod:`pm_ilc_tools.analysis`), prints its per-iteration table -- the
offline run's table, computed by the same function -- and writes into
``--out`` (``results/analysis``)::

    iterations.csv          the table (with a leading ``trial`` column for several bags)
    fig_convergence.png     RMS and max |e1| per iteration, every bag in one figure
    <bag>/fig_errors.png    Fig. 3/4: e1 over the period, gamma2 and e2, with the barriers
    <bag>/fig_control_first.png, fig_control_last.png   Fig. 5/6: u, u_ilc, u_r
    <bag>/fig_states.png    x1, x2 of the first and last iteration against the constraints
    <bag>/fig_energy.png    E_i(T) of (9) per iteration, against Theorem 1's bound (26)
    report.html             one self-contained page of every bag: scenario, table, E_i(T),
                            the figures, faults and rejected samples, the bag's metadata
                            (:mod:`pm_ilc_tools.report`; ``--no-report`` skips it)

``--rerun`` also runs the control law on each bag's recorded states and
reference, sample by sample as the controller did, and prints the largest
difference from the recorded u, u_ilc and u_r per iteration; above
``--tolerance`` (1e-9 kPa) the check fails.  The controller's own
``iteration_summary`` in the bag is compared with the table computed from the
bag's samples; a relative difference above :data:`SUMMARY_TOLERANCE` fails too
(the bag does not hold what the controller answered).

Exit codes: 0 every bag analysed (its summary agreeing, and every ``--rerun``
within tolerance; warnings such as a truncated bag or a missing topic do not
change it); 1 something was analysed but a bag was skipped as unusable, its
summary disagreed or a re-run check failed; 2 nothing could be analysed (every
bag unusable) or a bad command line.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any, Sequence

from .analysis import (BagAnalysisError, RecordedTrial, combined_csv, draw_convergence,
                       draw_trial_figures, format_rerun, load_trial, rerun)
from pm_ilc_controller.metrics import format_table, write_csv

__all__ = ["main"]

PROG = "pm_ilc_analyze"
#: The largest relative difference between the controller's iteration_summary and the table
#: computed from the bag's samples that still counts as agreement: both come from the same
#: samples through the same metrics, so only rounding may differ.
SUMMARY_TOLERANCE = 1e-9
EXIT_OK, EXIT_PARTIAL, EXIT_UNUSABLE = 0, 1, 2


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Per-iteration table, figures and an optional re-run check of recorded "
                    "pm-ilc trials (rosbag2 MCAP bags written by pm_recorder / pm_bringup).",
        epilog="Exit codes: 0 all analysed; 1 a bag skipped or a re-run check failed; "
               "2 nothing analysable.")
    parser.add_argument("bags", nargs="+", type=Path, metavar="BAG",
                        help="bag folder (bags/<trial>) or its .mcap file; several side by side")
    parser.add_argument("--out", type=Path, default=Path("results/analysis"),
                        help="output folder (results/analysis)")
    parser.add_argument("--no-figures", action="store_true",
                        help="skip the PNG files (the report still shows the figures)")
    parser.add_argument("--no-report", action="store_true", help="skip report.html")
    parser.add_argument("--rerun", action="store_true",
                        help="re-run the law on the recorded states and compare with the "
                             "recorded u, u_ilc, u_r")
    parser.add_argument("--tolerance", type=float, default=1e-9, metavar="KPA",
                        help="largest re-run difference accepted, kPa (1e-9)")
    return parser


def _unique_labels(trials: Sequence[RecordedTrial]) -> list[str]:
    """Each trial's label, with ``_2``, ``_3`` ... appended where two bags share a name."""
    seen: dict[str, int] = {}
    labels = []
    for trial in trials:
        count = seen.get(trial.label, 0) + 1
        seen[trial.label] = count
        labels.append(trial.label if count == 1 else f"{trial.label}_{count}")
    return labels


def _describe(trial: RecordedTrial) -> str:
    first, last = int(trial.iterations[0]), int(trial.iterations[-1])
    name = trial.trial_metadata.get("trial") or "?"
    return (f"{trial.bag}: trial {name!r}, scenario {trial.scenario.name} "
            f"(kb1 = {trial.limits.kb1:g} m, kb2 = {trial.limits.kb2:g} m/s, "
            f"ks1 = {trial.limits.ks1:g} m, ks2 = {trial.limits.ks2:g} m/s); "
            f"{trial.iteration_count} complete learning iterations ({first}..{last}) of "
            f"{trial.samples} samples; lead-in {trial.lead_in_samples} samples")


def _combined_table(tables: dict[str, list[dict[str, Any]]]) -> str:
    """One fixed-width table of several trials: :func:`format_table` with a trial column."""
    rows = [row for table in tables.values() for row in table]
    labels = [label for label, table in tables.items() for _ in table]
    lines = format_table(rows).split("\n")
    width = max(len("trial"), *(len(label) for label in labels))
    head = ["trial".ljust(width), "".ljust(width)]
    return "\n".join(prefix + "  " + line for prefix, line in
                     zip(head + [label.ljust(width) for label in labels], lines))


def _write_report(trials: Sequence[RecordedTrial], labels: Sequence[str],
                  tables: dict[str, list[dict[str, Any]]], out: Path,
                  figures_dir: Path | None) -> Path:
    """Write ``out/report.html``, drawing the figures into a scratch folder if not drawn."""
    from .report import FIGURE_TITLES, TrialSection, read_status, render_report

    with tempfile.TemporaryDirectory(prefix="pm_ilc_report_") as scratch:
        where = figures_dir if figures_dir is not None else Path(scratch)
        if figures_dir is None:
            draw_convergence(tables, where / "fig_convergence.png")
            for label, trial in zip(labels, trials):
                draw_trial_figures(trial, where / label)
        sections = []
        for label, trial in zip(labels, trials):
            pngs = {name: (where / label / name).read_bytes() for name, _ in FIGURE_TITLES
                    if (where / label / name).is_file()}
            sections.append(TrialSection(trial, label, tables[label], trial.energy(),
                                         read_status(trial.bag), pngs))
        convergence = (where / "fig_convergence.png").read_bytes()
        path = out / "report.html"
        render_report(sections, convergence, path=path)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    if not args.tolerance >= 0.0:
        print(f"{PROG}: error: --tolerance {args.tolerance!r} must be >= 0", file=sys.stderr)
        return EXIT_UNUSABLE

    def warn(text: str) -> None:
        print(f"{PROG}: warning: {text}", file=sys.stderr)

    trials: list[RecordedTrial] = []
    skipped: list[Path] = []
    failed_checks: list[str] = []
    for bag in args.bags:
        try:
            trial = load_trial(bag)
        except BagAnalysisError as exc:
            print(f"{PROG}: error: {exc}; skipped", file=sys.stderr)
            skipped.append(bag)
            continue
        trials.append(trial)
        print(_describe(trial))
        for note in trial.notes:
            warn(f"{bag}: {note}")
        agreement = trial.summary_difference()
        if agreement is not None and agreement[0] <= SUMMARY_TOLERANCE:
            worst, compared = agreement
            print(f"  the controller's own iteration_summary agrees on {compared} iterations "
                  f"to a relative difference of {worst:.1e}")
        elif agreement is not None:
            worst, compared = agreement
            print(f"{PROG}: error: {bag}: the controller's own iteration_summary disagrees with "
                  f"the bag's samples: a relative difference of {worst:.1e} over {compared} "
                  f"iterations (the rule: at most {SUMMARY_TOLERANCE:g}, the same samples give "
                  "the same table): the bag does not hold what the controller answered",
                  file=sys.stderr)
            failed_checks.append(f"{bag}: iteration_summary disagrees by {worst:.1e}")
        elif trial.recorded_summary:
            print("  the controller's own iteration_summary is not compared: every iteration "
                  "has samples it never answered, where its summary keeps stale values")
        if args.rerun:
            try:
                report = rerun(trial)
            except BagAnalysisError as exc:
                print(f"{PROG}: error: --rerun: {exc}", file=sys.stderr)
                failed_checks.append(f"{bag}: re-run impossible")
                continue
            print(format_rerun(report, title=f"re-run of the law on {bag} (|re-run - recorded|)"))
            verdict = "within" if report.max_difference <= args.tolerance else "EXCEEDS"
            print(f"  re-run: largest difference {report.max_difference:.3e} kPa, {verdict} "
                  f"the tolerance {args.tolerance:g} kPa")
            if report.max_difference > args.tolerance:
                failed_checks.append(f"{bag}: re-run differs by {report.max_difference:.3e} kPa")
    if not trials:
        print(f"{PROG}: nothing to analyse: {len(skipped)} of {len(args.bags)} bags unusable",
              file=sys.stderr)
        return EXIT_UNUSABLE

    labels = _unique_labels(trials)
    tables = {label: trial.table() for label, trial in zip(labels, trials)}
    csv_path = args.out / "iterations.csv"
    print()
    if len(trials) == 1:
        (label, rows), = tables.items()
        print(format_table(rows, title=f"{label}: {len(rows)} iterations"))
        write_csv(rows, csv_path)
    else:
        print(_combined_table(tables))
        combined_csv(tables, csv_path)
    written = [csv_path]
    if not args.no_figures:
        written.append(draw_convergence(tables, args.out / "fig_convergence.png"))
        for label, trial in zip(labels, trials):
            written += draw_trial_figures(trial, args.out / label)
    if not args.no_report:
        written.append(_write_report(trials, labels, tables, args.out,
                                     None if args.no_figures else args.out))
    print(f"\nwritten to {args.out}/: " + ", ".join(str(p.relative_to(args.out)) for p in written))
    if skipped or failed_checks:
        for problem in [f"{bag}: skipped (unusable)" for bag in skipped] + failed_checks:
            print(f"{PROG}: {problem}", file=sys.stderr)
        return EXIT_PARTIAL
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
