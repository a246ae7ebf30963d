"""PNG figures of a trial: the equivalents of the paper's Fig. 3 to 6, and more.

Everything here takes plain arrays (one iteration per row), so the offline
run and the analysis of a recorded bag draw the same figures.

Made to be read at a glance: iteration axes have integer ticks; e1 has a
log |e1| panel beside the paper's linear one (on +-kb1 the late iterations
are a flat line); legends sit outside the axes, clear of the barrier lines;
the convergence figure can mark the iterations that crossed a barrier or
violated a constraint; :func:`energy` draws the composite energy E_i(T) of
(9) that Theorem 1 bounds; :func:`study_distributions` the spread of a
robustness study's final error and barrier margin over its parameter sets.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

os.environ.setdefault("MPLBACKEND", "Agg")
import matplotlib  # noqa: E402 - after the backend is chosen

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after matplotlib.use
from matplotlib.ticker import MaxNLocator  # noqa: E402 - after matplotlib.use

__all__ = ["error_profiles", "control_profile", "convergence", "states_with_constraints",
           "pick_iterations", "energy", "study_distributions", "VIOLATION_MARKS"]

#: How :func:`convergence` marks an iteration: kind -> (legend text, marker style).
VIOLATION_MARKS: dict[str, tuple[str, dict[str, Any]]] = {
    "constraint": ("$|x_1| \\geq k_{s1}$ or $|x_2| \\geq k_{s2}$ (constraint violated)",
                   {"marker": "x", "color": "red", "s": 28, "linewidths": 1.5, "zorder": 5}),
    "barrier": ("$|e_1| \\geq k_{b1}$ or $|\\gamma_2| \\geq k_{b2}$ (barrier crossed)",
                {"marker": "o", "facecolors": "none", "edgecolors": "black", "s": 200,
                 "linewidths": 0.8, "zorder": 4}),
}


def pick_iterations(count: int) -> list[int]:
    """Pick a readable subset of iterations (1-based): first, a few between, last."""
    wanted = [1, 2, 3, 5, 10, 20, 50, 100]
    picks = [i for i in wanted if i < count] + [count]
    return sorted(set(picks))


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    # bbox "tight": the legends outside the axes are part of the image
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def _legend_outside(ax: plt.Axes, **kwargs: Any) -> None:
    """Put the legend to the right of the axes: never on a barrier line or a curve."""
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
              **kwargs)


def _integer_iterations(ax: plt.Axes) -> None:
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration")


def _fit_y_in_scale(ax: plt.Axes, values: Sequence[np.ndarray], fraction: float = 0.06) -> None:
    """Set the y-limits around ``values`` (and 0) with a margin in the axis' own scale.

    Matplotlib's margins are a share of the data range; on a symlog axis that is a
    sliver of the outermost decade, and the extreme points sit on the frame, their
    markers cut in half.  Here the margin is ``fraction`` of the transformed span.
    """
    finite = np.concatenate([np.ravel(np.asarray(v, dtype=float)) for v in values] + [[0.0]])
    finite = finite[np.isfinite(finite)]
    scale = ax.yaxis.get_transform()
    shown = scale.transform(finite)
    low, high = float(shown.min()), float(shown.max())
    if high <= low:   # nothing but 0 (one iteration: no change): matplotlib's own limits
        return
    pad = fraction * (high - low)
    ax.set_ylim(*scale.inverted().transform(np.array([low - pad, high + pad])))


def _barrier(ax: plt.Axes, t: np.ndarray, bound: float, label: str) -> None:
    ax.plot(t, np.full_like(t, bound), "k--", lw=1, label=label)
    ax.plot(t, np.full_like(t, -bound), "k--", lw=1)


def error_profiles(t: np.ndarray, e1: np.ndarray, e2: np.ndarray, gamma2: np.ndarray,
                   kb1: float, kb2: float, path: Path, title: str) -> Path:
    """Draw Fig. 3 / Fig. 4: the tracking errors inside their barriers.

    (a) e1 over one period for several iterations, with +-kb1 (the paper's view);
    (b) the same |e1| on a log axis with kb1, where the late iterations, a
    hundred times smaller than kb1, can be told apart;
    (c) gamma2 and e2 for the first and last iteration, with +-kb2.
    """
    count = e1.shape[0]
    fig, (ax_a, ax_log, ax_b) = plt.subplots(3, 1, figsize=(9, 9.5), sharex=True)
    cmap = plt.get_cmap("viridis")
    picks = pick_iterations(count)
    for j, i in enumerate(picks):
        color = cmap(j / max(1, len(picks) - 1))
        ax_a.plot(t, e1[i - 1] * 1e3, color=color, lw=1.2, label=f"iteration {i}")
        ax_log.semilogy(t, np.abs(e1[i - 1]) * 1e3, color=color, lw=1.0,
                        label=f"iteration {i}")
    _barrier(ax_a, t, kb1 * 1e3, f"$\\pm k_{{b1}}$ = {kb1 * 1e3:g} mm")
    ax_log.plot(t, np.full_like(t, kb1 * 1e3), "k--", lw=1,
                label=f"$k_{{b1}}$ = {kb1 * 1e3:g} mm")
    ax_a.set_ylabel("$e_1$ [mm]")
    ax_a.set_title(f"(a) position tracking error $e_1$ -- {title}")
    ax_log.set_ylabel("$|e_1|$ [mm], log")
    ax_log.set_title("(b) $|e_1|$ on a log axis: the late iterations apart")
    for ax in (ax_a, ax_log):
        _legend_outside(ax)
        ax.grid(alpha=0.3, which="both" if ax is ax_log else "major")
    for i in (1, count):
        color = "tab:red" if i == 1 else "tab:blue"
        ax_b.plot(t, gamma2[i - 1] * 1e3, "-", color=color, lw=1.2,
                  label=f"$\\gamma_2$, iteration {i}")
        ax_b.plot(t, e2[i - 1] * 1e3, ":", color=color, lw=1.5, label=f"$e_2$, iteration {i}")
    _barrier(ax_b, t, kb2 * 1e3, f"$\\pm k_{{b2}}$ = {kb2 * 1e3:g} mm/s")
    ax_b.set_xlabel("t within the period [s]")
    ax_b.set_ylabel("[mm/s]")
    ax_b.set_title("(c) fictitious error $\\gamma_2$ and velocity error $e_2$")
    _legend_outside(ax_b)
    ax_b.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def control_profile(t: np.ndarray, u: np.ndarray, u_ilc: np.ndarray, u_r: np.ndarray,
                    iteration: int, path: Path, title: str,
                    u_desired: np.ndarray | None = None) -> Path:
    """Fig. 5 / Fig. 6: u, its ILC part u_ilc (5) and robust part u_r (4) over one period."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.plot(t, u, color="0.2", lw=1.0, label="$u = u^{ilc} + u^r$")
    ax.plot(t, u_ilc, color="tab:blue", lw=1.5, label="$u^{ilc}$ (ILC part)")
    ax.plot(t, u_r, color="tab:orange", lw=0.8, alpha=0.8, label="$u^r$ (robust part)")
    if u_desired is not None:
        ax.plot(t, u_desired, "--", color="tab:green", lw=1.2, label="$u_d$ (desired input)")
    ax.set_xlabel("t within the period [s]")
    ax.set_ylabel("u = P - P0 [kPa]")
    ax.set_title(f"control profile, iteration {iteration} -- {title}")
    _legend_outside(ax)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def convergence(series: Mapping[str, Mapping[str, Sequence[float]]], path: Path,
                title: str = "learning convergence",
                columns: Sequence[str] = ("rms_e1", "max_e1"),
                styles: Mapping[str, Mapping[str, Any]] | None = None,
                marks: Mapping[str, Mapping[str, Sequence[int]]] | None = None) -> Path:
    """RMS and max |e1| per iteration (log axis), one line pair per trial/controller.

    ``columns`` picks which of ``rms_e1`` / ``max_e1`` are drawn (both by
    default); ``styles`` maps a series label to matplotlib line properties
    (``color``, ``linestyle``, ``marker``, ...) that replace the defaults
    (colour ``C<j>``, RMS ``o-``, max ``s--``); ``marks`` maps a series label
    to ``{kind: iterations}`` (kinds of :data:`VIOLATION_MARKS`), drawn over
    the series' first column at those iterations.
    """
    names = {"rms_e1": ("RMS $e_1$", "o", "-"), "max_e1": ("max $|e_1|$", "s", "--")}
    fig, ax = plt.subplots(figsize=(9, 4.8))
    marked: set[str] = set()
    for j, (label, cols) in enumerate(series.items()):
        it = np.asarray(cols["iteration"])
        for column in columns:
            what, marker, line = names[column]
            style: dict[str, Any] = {"color": f"C{j}", "marker": marker, "linestyle": line,
                                     "ms": 3}
            style.update((styles or {}).get(label, {}))
            ax.semilogy(it, np.asarray(cols[column]) * 1e3, label=f"{label}: {what}", **style)
        values = np.asarray(cols[columns[0]]) * 1e3
        for kind, iterations in ((marks or {}).get(label) or {}).items():
            where = np.isin(it, np.asarray(iterations, dtype=int))
            if not where.any():
                continue
            text, mark_style = VIOLATION_MARKS[kind]
            ax.scatter(it[where], values[where], label=None if kind in marked else text,
                       **mark_style)
            marked.add(kind)
    _integer_iterations(ax)
    ax.set_ylabel("$e_1$ [mm]")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    handles, labels = ax.get_legend_handles_labels()
    texts = [text for text, _ in VIOLATION_MARKS.values()]
    order = sorted(range(len(labels)), key=lambda k: labels[k] in texts)  # marks last
    ax.legend([handles[k] for k in order], [labels[k] for k in order], fontsize=8,
              loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return _save(fig, path)


def energy(series: Mapping[str, Any], path: Path, title: str = "composite energy") -> Path:
    """E_i(T) of (9) per iteration (a), and its change against the bound of (26) (b).

    ``series`` maps a label to a :class:`pm_ilc_tools.energy.CompositeEnergy`.
    (a) log axis; with one trial the four parts are drawn beside E_i(T).
    (b) ``E_i(T) - E_{i-1}(T)`` and Theorem 1's bound ``-int (k1 e1^2 + k2 gamma2^2)``
    (26): where the change is above the bound the proof's inequality does not
    hold on these samples, and the iteration is marked in both panels.
    Values that are not finite (a part unknown, a barrier crossed) are left out.
    """
    from .energy import ENERGY_PARTS

    fig, (ax, ax_d) = plt.subplots(2, 1, figsize=(9, 7.5), sharex=True)
    ax_d.set_yscale("symlog", linthresh=1e-6)
    drawn_changes: list[np.ndarray] = []
    for j, (label, values) in enumerate(series.items()):
        it = np.asarray(values.iterations)
        total = np.asarray(values.total, dtype=float)
        name = "$E_i(T)$" if len(series) == 1 else f"{label}: $E_i(T)$"
        ax.semilogy(it, np.where(np.isfinite(total), total, np.nan), "o-", color=f"C{j}",
                    ms=4, lw=1.8, label=name)
        if len(series) == 1:
            for k, (attribute, text) in enumerate(ENERGY_PARTS):
                part = np.asarray(getattr(values, attribute), dtype=float)
                if np.isfinite(part).any():
                    ax.semilogy(it, np.where(part > 0.0, part, np.nan), linestyle="--",
                                marker=".", lw=1.0, color=f"C{k + 1}", label=text)
        change = np.diff(total)
        bound = -np.asarray(values.dissipation, dtype=float)[1:]
        drawn_changes += [change, bound]
        ax_d.plot(it[1:], change, "o-", color=f"C{j}", ms=4,
                  label="$E_i(T) - E_{i-1}(T)$" if len(series) == 1 else f"{label}: change")
        ax_d.plot(it[1:], bound, "k--", lw=1.0,
                  label="bound of (26): $-\\int_0^T k_1 e_1^2 + k_2 \\gamma_2^2\\,d\\tau$"
                  if j == 0 else None)
        above = np.flatnonzero(change > bound)
        if above.size:
            text = "(26) does not hold" if j == 0 else None
            ax.scatter(it[1:][above], total[1:][above], marker="^", color="red", s=40,
                       zorder=5, label=text)
            ax_d.scatter(it[1:][above], change[above], marker="^", color="red", s=40,
                         zorder=5, label=text)
    ax.set_ylabel("(9) [mixed units]")
    ax.set_title(f"(a) {title}")
    ax.grid(alpha=0.3, which="both")
    ax_d.axhline(0.0, color="0.5", lw=0.8)
    _fit_y_in_scale(ax_d, drawn_changes)
    ax_d.set_ylabel("change per iteration")
    ax_d.set_title("(b) change of $E_i(T)$ against Theorem 1's bound (26)")
    ax_d.grid(alpha=0.3)
    for a in (ax, ax_d):
        _legend_outside(a)
    _integer_iterations(ax_d)
    fig.tight_layout()
    return _save(fig, path)


def states_with_constraints(t: np.ndarray, x1: np.ndarray, x2: np.ndarray, x1r: np.ndarray,
                            x2r: np.ndarray, ks1: float, ks2: float, path: Path,
                            title: str) -> Path:
    """x1 and x2 of the first and last iteration against the reference and the constraints."""
    count = x1.shape[0]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, x, xr, ks, name, unit in ((ax1, x1, x1r, ks1, "x_1", "mm"),
                                      (ax2, x2, x2r, ks2, "x_2", "mm/s")):
        ax.plot(t, xr[0] * 1e3, "k:", lw=1.5, label=f"${name}^r$")
        ax.plot(t, x[0] * 1e3, color="tab:red", lw=1, label=f"${name}$, iteration 1")
        ax.plot(t, x[count - 1] * 1e3, color="tab:blue", lw=1,
                label=f"${name}$, iteration {count}")
        _barrier(ax, t, ks * 1e3, f"constraint $\\pm k_s$ = {ks * 1e3:g} {unit}")
        ax.set_ylabel(f"${name}$ [{unit}]")
        ax.grid(alpha=0.3)
        _legend_outside(ax)
    ax1.set_title(f"states and constraints -- {title}")
    ax2.set_xlabel("t within the period [s]")
    fig.tight_layout()
    return _save(fig, path)


def study_distributions(final_rms_e1: np.ndarray, min_margin: np.ndarray, path: Path,
                        groups: Mapping[str, np.ndarray] | None = None,
                        title: str = "") -> Path:
    """Histogram of the final RMS e1 and ECDF of the minimum barrier margin over a study.

    One value per parameter set; ``groups`` (label -> boolean mask over the sets)
    draws one curve per group, otherwise one for all sets.  Sets with a non-finite
    value (diverged) are left out and counted in the panel titles.  The margin
    ``min(1 - max|e1|/kb1, 1 - max|gamma2|/kb2)`` is > 0 inside the barriers (8):
    the ECDF's height at 0 is the fraction of sets that reached one.
    """
    rms = np.asarray(final_rms_e1, dtype=float)
    margin = np.asarray(min_margin, dtype=float)
    chosen = dict(groups) if groups else {"all sets": np.ones(rms.shape, dtype=bool)}
    fig, (ax_rms, ax_margin) = plt.subplots(1, 2, figsize=(12, 4.4))
    finite_rms = rms[np.isfinite(rms) & (rms > 0)]
    if finite_rms.size:
        lo, hi = np.min(finite_rms), np.max(finite_rms)
        edges = np.geomspace(lo, hi if hi > lo else lo * 1.01, 41)
    else:
        edges = np.geomspace(1e-6, 1e-2, 41)
    for label, mask in chosen.items():
        values = rms[mask & np.isfinite(rms) & (rms > 0)]
        ax_rms.hist(values, bins=edges, histtype="step", linewidth=1.3,
                    label=f"{label} ({values.size})")
        values = np.sort(margin[mask & np.isfinite(margin)])
        if values.size:
            ecdf = np.arange(1, values.size + 1) / values.size
            ax_margin.step(values, ecdf, where="post", label=f"{label} ({values.size})")
    ax_rms.set_xscale("log")
    ax_rms.set_xlabel("final-iteration RMS $e_1$ (true) [m]")
    ax_rms.set_ylabel("parameter sets")
    ax_margin.axvline(0.0, color="k", lw=1.0, ls="--", label="barrier (margin 0)")
    ax_margin.set_xlabel(r"min barrier margin  min$(1-\max|e_1|/k_{b1},\ "
                         r"1-\max|\gamma_2|/k_{b2})$")
    ax_margin.set_ylabel("fraction of sets with margin <= x")
    ax_margin.set_ylim(0.0, 1.02)
    left_out = int(np.count_nonzero(~np.isfinite(rms)))
    note = f" ({left_out} diverged, left out)" if left_out else ""
    ax_rms.set_title("final error" + note)
    ax_margin.set_title("barrier margin (ECDF)" + note)
    for ax in (ax_rms, ax_margin):
        ax.grid(True, alpha=0.3)
    _legend_outside(ax_margin)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
