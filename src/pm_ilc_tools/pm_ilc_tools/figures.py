"""PNG figures of a trial: the equivalents of the paper's Fig. 3 to 6, and more.

Everything here takes plain arrays (one iteration per row), so the offline
run and the analysis of a recorded bag draw the same figures.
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

__all__ = ["error_profiles", "control_profile", "convergence", "states_with_constraints",
           "pick_iterations"]


def pick_iterations(count: int) -> list[int]:
    """Pick a readable subset of iterations (1-based): first, a few between, last."""
    wanted = [1, 2, 3, 5, 10, 20, 50, 100]
    picks = [i for i in wanted if i < count] + [count]
    return sorted(set(picks))


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _barrier(ax: plt.Axes, t: np.ndarray, bound: float, label: str) -> None:
    ax.plot(t, np.full_like(t, bound), "k--", lw=1, label=label)
    ax.plot(t, np.full_like(t, -bound), "k--", lw=1)


def error_profiles(t: np.ndarray, e1: np.ndarray, e2: np.ndarray, gamma2: np.ndarray,
                   kb1: float, kb2: float, path: Path, title: str) -> Path:
    """Draw Fig. 3 / Fig. 4: the tracking errors inside their barriers.

    (a) e1 over one period for several iterations, with +-kb1;
    (b) gamma2 and e2 for the first and last iteration, with +-kb2.
    """
    count = e1.shape[0]
    fig, (ax_a, ax_b) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    cmap = plt.get_cmap("viridis")
    picks = pick_iterations(count)
    for j, i in enumerate(picks):
        ax_a.plot(t, e1[i - 1] * 1e3, color=cmap(j / max(1, len(picks) - 1)), lw=1.2,
                  label=f"iteration {i}")
    _barrier(ax_a, t, kb1 * 1e3, f"$\\pm k_{{b1}}$ = {kb1 * 1e3:g} mm")
    ax_a.set_ylabel("$e_1$ [mm]")
    ax_a.set_title(f"(a) position tracking error $e_1$ -- {title}")
    ax_a.legend(fontsize=8, ncol=3, loc="upper right")
    ax_a.grid(alpha=0.3)
    for i, style in ((1, "-"), (count, "-")):
        color = "tab:red" if i == 1 else "tab:blue"
        ax_b.plot(t, gamma2[i - 1] * 1e3, style, color=color, lw=1.2,
                  label=f"$\\gamma_2$, iteration {i}")
        ax_b.plot(t, e2[i - 1] * 1e3, ":", color=color, lw=1.5, label=f"$e_2$, iteration {i}")
    _barrier(ax_b, t, kb2 * 1e3, f"$\\pm k_{{b2}}$ = {kb2 * 1e3:g} mm/s")
    ax_b.set_xlabel("t within the period [s]")
    ax_b.set_ylabel("[mm/s]")
    ax_b.set_title("(b) fictitious error $\\gamma_2$ and velocity error $e_2$")
    ax_b.legend(fontsize=8, ncol=2, loc="upper right")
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
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def convergence(series: Mapping[str, Mapping[str, Sequence[float]]], path: Path,
                title: str = "learning convergence",
                columns: Sequence[str] = ("rms_e1", "max_e1"),
                styles: Mapping[str, Mapping[str, Any]] | None = None) -> Path:
    """RMS and max |e1| per iteration (log axis), one line pair per trial/controller.

    ``columns`` picks which of ``rms_e1`` / ``max_e1`` are drawn (both by
    default); ``styles`` maps a series label to matplotlib line properties
    (``color``, ``linestyle``, ``marker``, ...) that replace the defaults
    (colour ``C<j>``, RMS ``o-``, max ``s--``).
    """
    names = {"rms_e1": ("RMS $e_1$", "o", "-"), "max_e1": ("max $|e_1|$", "s", "--")}
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j, (label, cols) in enumerate(series.items()):
        it = np.asarray(cols["iteration"])
        for column in columns:
            what, marker, line = names[column]
            style: dict[str, Any] = {"color": f"C{j}", "marker": marker, "linestyle": line,
                                     "ms": 3}
            style.update((styles or {}).get(label, {}))
            ax.semilogy(it, np.asarray(cols[column]) * 1e3, label=f"{label}: {what}", **style)
    ax.set_xlabel("iteration")
    ax.set_ylabel("$e_1$ [mm]")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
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
        ax.legend(fontsize=8, loc="upper right")
    ax1.set_title(f"states and constraints -- {title}")
    ax2.set_xlabel("t within the period [s]")
    fig.tight_layout()
    return _save(fig, path)
