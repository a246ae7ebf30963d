r"""``pm_ilc_sweep``: run a grid of gains or bounds offline, all at once, and compare.

Every point of the grid is one parameter set; all of them run together
through the array form of the one law (:func:`pm_ilc_controller.simulation.simulate`
with ``batch_shape = (sets,)``) against the scenario's plant, for
``--iterations`` learning iterations::

    pm_ilc_sweep --case paper_case1 --iterations 20 \
        --grid k2=30:70:9 --grid k1=5:15:5 --out sweeps/k1_k2

A grid axis is ``NAME=START:STOP:COUNT`` (COUNT evenly spaced values, ends
included) or ``NAME=V1,V2,...``; NAME is a numeric controller setting, as its
scenario parameter (``gains.k2``) or its short name (``k2``).  One or two
axes; the full product is run.  Printed, and written into ``--out``:

* ``sweep.csv`` / the table -- per set: the grid values, the final
  iteration's RMS e1, the worst margins over all iterations
  ``1 - max|e1|/kb1`` and ``1 - max|gamma2|/kb2`` (> 0 inside the barriers),
  their minimum, the constraint margin ``1 - max|x1|/ks1``, max |u| and the
  samples at a barrier;
* ``sweep.png`` -- final RMS e1 and the minimum barrier margin over the grid
  (lines for one axis, annotated maps for two).

A grid is refused before anything runs, with the reason: an unknown name, a
malformed axis, a value that breaks a precondition (the set named with its
grid values), or more than ``--max-sets`` sets.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pm_description.scenario import (CONTROLLER_PARAMETERS, PAPER_CASES, ControllerSettings,
                                     Scenario, ScenarioError, load_scenario,
                                     paper_scenario_path, parse_overrides)
from pm_description.trajectory import TrajectoryError

from pm_ilc_controller.law import settings_from_arrays
from pm_ilc_controller.simulation import simulate

__all__ = ["main", "GridAxis", "parse_axis", "parse_values", "run_sweep", "SWEEP_COLUMNS",
           "SweepError"]

#: (column, header, unit) of the sweep table after the grid columns.
SWEEP_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("final_rms_e1", "final rms e1", "m"),
    ("margin_e1", "1-max|e1|/kb1", ""),
    ("margin_gamma2", "1-max|g2|/kb2", ""),
    ("min_margin", "min margin", ""),
    ("margin_x1", "1-max|x1|/ks1", ""),
    ("max_u", "max|u|", "kPa"),
    ("barrier_samples", "barrier samples", ""),
)

#: Scenario parameter name -> ControllerSettings field, numeric fields only.
#: (The estimator's settings are one filter for every set, and sample_period is the
#: scenario's: neither is swept.)
_NUMERIC = {f.name for f in fields(ControllerSettings)
            if f.type in ("float", float) and f.name != "law"
            and not f.name.startswith("estimator") and f.name != "sample_period"}
_ALIASES = {name: attr for name, attr, _u, _d in CONTROLLER_PARAMETERS if attr in _NUMERIC}
_UNITS = {attr: unit for _n, attr, unit, _d in CONTROLLER_PARAMETERS}


class SweepError(ValueError):
    """A grid that cannot be run (the message says why)."""


@dataclass(frozen=True)
class GridAxis:
    name: str               # ControllerSettings field
    values: tuple[float, ...]

    @property
    def label(self) -> str:
        unit = _UNITS.get(self.name, "")
        return f"{self.name} [{unit}]" if unit else self.name


def _setting_name(name: str) -> str:
    if name in _NUMERIC:
        return name
    if name in _ALIASES:
        return _ALIASES[name]
    raise SweepError(f"unknown setting {name!r} in --grid; numeric controller settings are "
                     f"{', '.join(sorted(_NUMERIC))} (or as parameters: "
                     f"{', '.join(sorted(_ALIASES))})")


def parse_values(option: str, text: str, spec: str) -> tuple[float, ...]:
    """``START:STOP:COUNT`` or ``V1,V2,...`` -> distinct finite values.

    ``option`` and ``text`` (the whole argument) name the input in the errors.
    """
    try:
        if ":" in spec:
            parts = spec.split(":")
            if len(parts) != 3:
                raise SweepError(f"{option} {text!r}: a range is START:STOP:COUNT")
            start, stop = float(parts[0]), float(parts[1])
            count = int(parts[2])
            if count < 1:
                raise SweepError(f"{option} {text!r}: COUNT = {count} must be >= 1")
            values = tuple(np.linspace(start, stop, count).tolist())
        else:
            values = tuple(float(v) for v in spec.split(",") if v.strip())
    except ValueError as exc:
        if isinstance(exc, SweepError):
            raise
        raise SweepError(f"{option} {text!r}: not numbers ({exc})") from None
    if not values:
        raise SweepError(f"{option} {text!r}: no values")
    if not all(math.isfinite(v) for v in values):
        raise SweepError(f"{option} {text!r}: values must be finite")
    if len(set(values)) != len(values):
        raise SweepError(f"{option} {text!r}: repeated values")
    return values


def parse_axis(text: str) -> GridAxis:
    """``NAME=START:STOP:COUNT`` or ``NAME=V1,V2,...`` -> a :class:`GridAxis`."""
    name, sep, spec = text.partition("=")
    if not sep or not name.strip() or not spec.strip():
        raise SweepError(f"--grid {text!r}: expected NAME=START:STOP:COUNT or NAME=V1,V2,...")
    name = _setting_name(name.strip())
    return GridAxis(name, parse_values("--grid", text, spec))


def _grid_sets(axes: Sequence[GridAxis]) -> list[tuple[float, ...]]:
    return list(itertools.product(*(axis.values for axis in axes)))


def _describe(axes: Sequence[GridAxis], point: Sequence[float]) -> str:
    return ", ".join(f"{a.name} = {v:g}" for a, v in zip(axes, point))


def run_sweep(scenario: Scenario, axes: Sequence[GridAxis], iterations: int,
              log: Any = sys.stderr) -> tuple[list[dict[str, Any]], float]:
    """Run the grid; return one row per set and the wall time of the simulation.

    A row holds the grid values and :data:`SWEEP_COLUMNS`.
    """
    if not axes:
        raise SweepError("give at least one --grid axis")
    names = [a.name for a in axes]
    if len(set(names)) != len(names):
        raise SweepError(f"--grid names each setting once; got {', '.join(names)}")
    points = _grid_sets(axes)
    sets = len(points)
    base = scenario.controller()
    columns = {a.name: np.array([p[i] for p in points]) for i, a in enumerate(axes)}
    settings = settings_from_arrays(base, **columns)
    kb1 = np.broadcast_to(np.asarray(settings.kb1, dtype=float), (sets,))
    kb2 = np.broadcast_to(np.asarray(settings.kb2, dtype=float), (sets,))
    ks1 = scenario.position_limit
    worst_e1 = np.zeros(sets)
    worst_g2 = np.zeros(sets)
    worst_x1 = np.zeros(sets)
    worst_u = np.zeros(sets)
    barrier = np.zeros(sets, dtype=int)
    final_rms = np.full(sets, np.nan)
    started = time.perf_counter()

    def progress(i: int, signals: dict[str, np.ndarray]) -> None:
        nonlocal final_rms
        e1 = signals["e1"]
        np.maximum(worst_e1, np.max(np.abs(e1), axis=0), out=worst_e1)
        np.maximum(worst_g2, np.max(np.abs(signals["gamma2"]), axis=0), out=worst_g2)
        np.maximum(worst_x1, np.max(np.abs(signals["x1"]), axis=0), out=worst_x1)
        np.maximum(worst_u, np.max(np.abs(signals["u"]), axis=0), out=worst_u)
        barrier[:] += np.sum(signals["barrier_reached"], axis=0)
        final_rms = np.sqrt(np.mean(np.square(e1), axis=0))
        if log is not None:
            finite = final_rms[np.isfinite(final_rms)]
            best = f"{np.min(finite):.3e} m" if finite.size else "n/a"
            print(f"[pm_ilc_sweep] iteration {i:3d}/{iterations}: {sets} sets, best rms e1 "
                  f"{best}, sets at a barrier so far {int(np.count_nonzero(barrier))} "
                  f"({time.perf_counter() - started:.1f} s)", file=log, flush=True)

    try:
        record = simulate(scenario, iterations, settings=settings, batch_shape=(sets,),
                          progress=progress, keep_signals=False)
    except ScenarioError as exc:
        text = str(exc)
        # Name the failing set by its grid values, not only by its index.
        for i, point in enumerate(points):
            tag = f"(parameter set {i})"
            if tag in text:
                text = text.replace(tag, f"(grid point {_describe(axes, point)})")
        raise SweepError(f"grid refused: {text}") from None
    rows = []
    with np.errstate(invalid="ignore"):
        margin_e1 = 1.0 - worst_e1 / kb1
        margin_g2 = 1.0 - worst_g2 / kb2
    for i, point in enumerate(points):
        row: dict[str, Any] = {a.name: v for a, v in zip(axes, point)}
        row.update(final_rms_e1=float(final_rms[i]), margin_e1=float(margin_e1[i]),
                   margin_gamma2=float(margin_g2[i]),
                   min_margin=float(min(margin_e1[i], margin_g2[i])),
                   margin_x1=float(1.0 - worst_x1[i] / ks1), max_u=float(worst_u[i]),
                   barrier_samples=int(barrier[i]))
        rows.append(row)
    return rows, record.wall_time


def format_sweep(rows: Sequence[dict[str, Any]], axes: Sequence[GridAxis], title: str = "") -> str:
    headers = [a.name for a in axes] + [h + (f" [{u}]" if u else "") for _c, h, u in SWEEP_COLUMNS]
    body = []
    for r in rows:
        cells = [f"{r[a.name]:.6g}" for a in axes]
        for col, _h, _u in SWEEP_COLUMNS:
            v = r[col]
            cells.append(str(v) if isinstance(v, int) else
                         (f"{v:.3e}" if col in ("final_rms_e1",) else f"{v:.4g}"))
        body.append(cells)
    widths = [max(len(h), *(len(c[i]) for c in body)) for i, h in enumerate(headers)]
    lines = [title] if title else []
    lines.append("| " + " | ".join(h.rjust(w) for h, w in zip(headers, widths)) + " |")
    lines.append("|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|")
    lines += ["| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"
              for cells in body]
    return "\n".join(lines)


def write_sweep_csv(rows: Sequence[dict[str, Any]], axes: Sequence[GridAxis], path: Path) -> Path:
    import csv
    path.parent.mkdir(parents=True, exist_ok=True)
    names = [a.name for a in axes] + [c for c, _h, _u in SWEEP_COLUMNS]
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        for r in rows:
            writer.writerow([repr(r[n]) if isinstance(r[n], float) else r[n] for n in names])
    return path


def plot_sweep(rows: Sequence[dict[str, Any]], axes: Sequence[GridAxis], path: Path,
               title: str = "") -> Path:
    """Plot the final RMS e1 and the minimum barrier margin over a 1-D or 2-D grid."""
    from . import figures  # noqa: F401 - sets the Agg backend
    import matplotlib.pyplot as plt

    rms = np.array([r["final_rms_e1"] for r in rows])
    margin = np.array([r["min_margin"] for r in rows])
    fig, panels = plt.subplots(1, 2, figsize=(11, 4.2))
    if len(axes) == 1:
        x = np.array(axes[0].values)
        panels[0].semilogy(x, rms, "o-")
        panels[0].set_ylabel("final RMS e1 [m]")
        panels[1].plot(x, margin, "o-")
        panels[1].axhline(0.0, color="k", lw=1, ls="--", label="barrier")
        panels[1].set_ylabel("min(1 - max|e1|/kb1, 1 - max|gamma2|/kb2)")
        panels[1].legend(loc="best")
        for ax in panels:
            ax.set_xlabel(axes[0].label)
            ax.grid(True, alpha=0.3)
    else:
        a0, a1 = axes
        shape = (len(a0.values), len(a1.values))
        for ax, values, name, cmap in ((panels[0], np.log10(rms), "log10 final RMS e1 [m]",
                                        "viridis"),
                                       (panels[1], margin, "min barrier margin", "RdYlGn")):
            grid = values.reshape(shape)
            image = ax.imshow(grid, origin="lower", aspect="auto", cmap=cmap,
                              extent=(-0.5, shape[1] - 0.5, -0.5, shape[0] - 0.5))
            ax.set_xticks(range(shape[1]), [f"{v:g}" for v in a1.values], rotation=45)
            ax.set_yticks(range(shape[0]), [f"{v:g}" for v in a0.values])
            ax.set_xlabel(a1.label)
            ax.set_ylabel(a0.label)
            ax.set_title(name)
            fig.colorbar(image, ax=ax)
            if grid.size <= 100:
                for (i, j), v in np.ndenumerate(grid):
                    ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pm_ilc_sweep",
        description="Run a grid of gains or bounds offline (all sets at once through the array "
                    "form of the law) and tabulate/plot final error and barrier margin.")
    parser.add_argument("--scenario", type=Path, help="scenario YAML (a ROS 2 params file)")
    parser.add_argument("--case", choices=PAPER_CASES, default="paper_case1",
                        help="shipped scenario when no --scenario (paper_case1)")
    parser.add_argument("--grid", action="append", default=[], metavar="NAME=SPEC",
                        help="a grid axis: NAME=START:STOP:COUNT or NAME=V1,V2,...; one or two")
    parser.add_argument("--iterations", type=int, default=20, help="learning iterations (20)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a scenario parameter for every set; repeatable")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for sweep.csv and sweep.png (default: print only)")
    parser.add_argument("--max-sets", type=int, default=10000,
                        help="refuse a larger grid (10000)")
    parser.add_argument("--quiet", action="store_true", help="no per-iteration progress")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    try:
        if args.iterations < 1:
            raise SweepError(f"--iterations {args.iterations} must be >= 1")
        axes = [parse_axis(text) for text in args.grid]
        if not axes:
            raise SweepError("give one or two --grid axes, e.g. --grid k2=30:70:9")
        if len(axes) > 2:
            raise SweepError(f"{len(axes)} --grid axes: the table and plot take one or two")
        sets = math.prod(len(a.values) for a in axes)
        if sets > args.max_sets:
            raise SweepError(f"the grid has {sets} sets, more than --max-sets {args.max_sets}")
        path = args.scenario if args.scenario is not None else paper_scenario_path(args.case)
        scenario = load_scenario(path).with_values(**parse_overrides(args.set))
        if scenario.controller().law != "blf_ilc":
            print(f"pm_ilc_sweep: note: controller.law = {scenario.controller().law}",
                  file=sys.stderr)
        print(f"[pm_ilc_sweep] {scenario.name}: {sets} sets ("
              + " x ".join(f"{len(a.values)} {a.name}" for a in axes)
              + f") x {args.iterations} iterations", file=sys.stderr, flush=True)
        rows, wall = run_sweep(scenario, axes, args.iterations,
                               log=None if args.quiet else sys.stderr)
    except (SweepError, ScenarioError, TrajectoryError) as exc:
        print(f"pm_ilc_sweep: error: {exc}", file=sys.stderr)
        return 2
    title = (f"{scenario.name}: {len(rows)} sets x {args.iterations} iterations "
             f"({wall:.2f} s wall, "
             f"{len(rows) * args.iterations * scenario.reference().period / wall:,.0f} "
             f"simulated set-seconds per second)")
    print(format_sweep(rows, axes, title))
    best = min(rows, key=lambda r: (r["final_rms_e1"] if r["min_margin"] > 0 else math.inf))
    if best["min_margin"] > 0:
        print(f"\nsmallest final RMS e1 inside the barriers: {best['final_rms_e1']:.3e} m at "
              f"{_describe(axes, [best[a.name] for a in axes])} (min margin "
              f"{best['min_margin']:.3f})")
    else:
        print("\nno set stayed inside the barriers")
    if args.out is not None:
        csv_path = write_sweep_csv(rows, axes, args.out / "sweep.csv")
        png = plot_sweep(rows, axes, args.out / "sweep.png", title=f"{scenario.name}: "
                         f"{args.iterations} iterations")
        print(f"\ntable: {csv_path}\nplot:  {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
