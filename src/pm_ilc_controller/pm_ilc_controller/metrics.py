"""Per-iteration summary of a trial: the table the offline run and the analysis print.

Computed from per-sample signals alone (``x1, x2, e1, e2, gamma2, u``), so the
same function serves the offline simulation and recorded bags.

``e1``, ``e2`` and ``gamma2`` are the law's: the errors of the state it was given
(the samples as measured, or the estimator's x_hat, :mod:`.estimator`).  Where the
plant is simulated the offline run also records ``e1_true = x1 - x1r`` of the
plant's own state: ``rms_e1_true``.  A node trial's controller does not know it
(NaN in ``iteration_summary``); bring-up's ``summary.csv`` and the analysis of a
bag fill it from the simulator's recorded true state (:func:`true_error_rms`,
:func:`pm_description.interface.true_state_spec`); NaN where none is known (a rig).
``barrier_samples`` counts the samples whose ``|e1|/kb1`` or
``|gamma2|/kb2`` reached ``barrier.clamp_ratio`` (signal ``barrier_clamped``:
the barrier terms no longer held their own value; a sample past the barrier is
one of them); where only ``barrier_reached`` is recorded (a bag's
controller_state) it counts those.  It is not in :data:`COLUMNS`: the
controller's iteration_summary reports its own count under that name, of the
same samples (the law's ``barrier_clamped``; its barrier fault latches on
``barrier_reached``).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

__all__ = ["Limits", "COLUMNS", "COUNTS", "iteration_metrics", "trial_table", "format_table",
           "write_csv", "table_columns", "summary_rows", "true_error_rms"]


@dataclass(frozen=True)
class Limits:
    """Barriers (kb1, kb2) and constraints (ks1, ks2) the margins are measured against."""

    kb1: float
    kb2: float
    ks1: float
    ks2: float


#: (column, header in printed table, unit, description)
COLUMNS: tuple[tuple[str, str, str, str], ...] = (
    ("iteration", "iter", "", "learning iteration (1-based)"),
    ("rms_e1", "rms e1", "m", "RMS of e1 = x1 - x1r over the period"),
    ("max_e1", "max|e1|", "m", "max |e1|"),
    ("rms_e2", "rms e2", "m/s", "RMS of e2 = x2 - x2r"),
    ("max_e2", "max|e2|", "m/s", "max |e2|"),
    ("rms_gamma2", "rms g2", "m/s", "RMS of gamma2 = x2 - sigma"),
    ("max_gamma2", "max|g2|", "m/s", "max |gamma2|"),
    ("max_x1", "max|x1|", "m", "max |x1|"),
    ("max_x2", "max|x2|", "m/s", "max |x2|"),
    ("max_u", "max|u|", "kPa", "max |u|, u = P - P0"),
    ("margin_kb1", "kb1-|e1|", "m", "smallest barrier margin kb1 - |e1|"),
    ("margin_kb2", "kb2-|g2|", "m/s", "smallest barrier margin kb2 - |gamma2|"),
    ("margin_ks1", "ks1-|x1|", "m", "smallest constraint margin ks1 - |x1|"),
    ("margin_ks2", "ks2-|x2|", "m/s", "smallest constraint margin ks2 - |x2|"),
    ("rms_e1_true", "rms e1 true", "m",
     "RMS of the plant's true x1 - x1r (offline; a simulated trial's bag; NaN where no true "
     "state is known)"),
)

#: Counts a row may carry besides :data:`COLUMNS` (module docstring), printed and written
#: after them when every row has them: (column, header, unit, description).
COUNTS: tuple[tuple[str, str, str, str], ...] = (
    ("barrier_samples", "barrier", "", "samples at the barrier's clamp (or past the barrier)"),
)


def _rms(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.square(a), axis=0))


def _max_abs(a: np.ndarray) -> np.ndarray:
    return np.max(np.abs(a), axis=0)


def iteration_metrics(signals: Mapping[str, Any], limits: Limits,
                      iteration: int) -> dict[str, Any]:
    """Return the table row of one iteration; each signal has shape (N,) or (N, S)."""
    e1 = np.asarray(signals["e1"], dtype=float)
    e2 = np.asarray(signals["e2"], dtype=float)
    g2 = np.asarray(signals["gamma2"], dtype=float)
    x1 = np.asarray(signals["x1"], dtype=float)
    x2 = np.asarray(signals["x2"], dtype=float)
    u = np.asarray(signals["u"], dtype=float)
    row: dict[str, Any] = {
        "iteration": iteration,
        "rms_e1": _rms(e1), "max_e1": _max_abs(e1),
        "rms_e2": _rms(e2), "max_e2": _max_abs(e2),
        "rms_gamma2": _rms(g2), "max_gamma2": _max_abs(g2),
        "max_x1": _max_abs(x1), "max_x2": _max_abs(x2), "max_u": _max_abs(u),
    }
    row["margin_kb1"] = limits.kb1 - row["max_e1"]
    row["margin_kb2"] = limits.kb2 - row["max_gamma2"]
    row["margin_ks1"] = limits.ks1 - row["max_x1"]
    row["margin_ks2"] = limits.ks2 - row["max_x2"]
    true = signals.get("e1_true")
    row["rms_e1_true"] = (_rms(np.asarray(true, dtype=float)) if true is not None
                          else np.full(e1.shape[1:], math.nan))
    flags = signals.get("barrier_clamped", signals.get("barrier_reached"))
    if flags is not None:
        row["barrier_samples"] = np.count_nonzero(np.asarray(flags, dtype=bool), axis=0)
    if e1.ndim == 1:
        row = {k: (float(v) if k not in _INTEGER else int(v)) for k, v in row.items()}
    return row


_INTEGER = ("iteration", "barrier_samples")


def table_columns(rows: Sequence[Mapping[str, Any]]) -> list[tuple[str, str, str, str]]:
    """Return :data:`COLUMNS` and the :data:`COUNTS` every row has."""
    return list(COLUMNS) + [c for c in COUNTS if rows and all(c[0] in r for r in rows)]


def trial_table(signals: Mapping[str, np.ndarray], limits: Limits,
                first_iteration: int = 1) -> list[dict[str, Any]]:
    """Rows for every iteration; ``signals[name]`` has shape (iterations, N[, S])."""
    count = int(np.asarray(signals["e1"]).shape[0])
    return [iteration_metrics({k: np.asarray(v)[i] for k, v in signals.items()}, limits,
                              first_iteration + i) for i in range(count)]


def _fmt(value: Any) -> str:
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    v = float(value)
    if math.isnan(v):
        return "nan"
    return f"{v:.3e}"


def format_table(rows: Sequence[Mapping[str, Any]], title: str = "",
                 columns: Iterable[str] | None = None) -> str:
    """Fixed-width text table with units in the header."""
    wanted = list(columns) if columns is not None else [c[0] for c in table_columns(rows)]
    meta = {c[0]: c for c in COLUMNS + COUNTS}
    headers = [meta[c][1] for c in wanted]
    units = [f"[{meta[c][2]}]" if meta[c][2] else "" for c in wanted]
    body = [[_fmt(r[c]) for c in wanted] for r in rows]
    widths = [max(len(h), len(u), *(len(b[i]) for b in body)) if body else max(len(h), len(u))
              for i, (h, u) in enumerate(zip(headers, units))]
    lines = []
    if title:
        lines.append(title)
    lines.append("  ".join(h.rjust(w) for h, w in zip(headers, widths)))
    lines.append("  ".join(u.rjust(w) for u, w in zip(units, widths)))
    lines.extend("  ".join(v.rjust(w) for v, w in zip(b, widths)) for b in body)
    return "\n".join(lines)


def write_csv(rows: Sequence[Mapping[str, Any]], path: Any = None,
              extra: Mapping[str, Any] | None = None) -> str:
    """CSV with a header of ``column_unit`` names; returns the text, writes it if ``path``."""
    columns = table_columns(rows)
    names = [c[0] for c in columns]
    header = [f"{c[0]}_{c[2].replace('/', 'p')}" if c[2] else c[0] for c in columns]
    extra = dict(extra or {})
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(extra) + header)
    for r in rows:
        writer.writerow(list(extra.values()) + [int(r[n]) if n in _INTEGER else repr(float(r[n]))
                                                for n in names])
    text = buf.getvalue()
    if path is not None:
        from pathlib import Path
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)
    return text


def summary_rows(statuses: Iterable[Any]) -> Iterator[dict[str, float]]:
    """Yield the rows of an ``iteration_summary``'s statuses (key/value pairs of COLUMNS).

    Each row holds the :data:`COLUMNS` and :data:`COUNTS` the status carries.  A
    status without a finite ``iteration``, with a count that is not finite, or with
    a value that is no number, is skipped: the topic is open to any publisher, and
    neither bring-up's listener nor the analysis may fail on what it carries.
    """
    for status in statuses:
        values = {kv.key: kv.value for kv in status.values}
        try:
            row = {name: float(values[name]) for name, *_ in COLUMNS + COUNTS
                   if name in values}
        except (TypeError, ValueError):
            continue
        if math.isfinite(row.get("iteration", math.nan)) and \
                all(math.isfinite(row.get(name, 0.0)) for name, *_ in COUNTS):
            yield row


def true_error_rms(stamps_ns: Sequence[int], x1_true: Sequence[float], t0_ns: int, dt_ns: int,
                   x1r_period: Sequence[float]) -> dict[int, float]:
    """Return ``rms_e1_true`` per learning iteration from true positions at sample stamps.

    ``x1_true[j]`` is the plant's x1 at ``stamps_ns[j]``.  A stamp t is learning
    sample ``n = (t - t0) / dt``: iteration ``n // N + 1``, phase ``k = n % N``
    (the controller's grid, :mod:`pm_description.interface`), and its true error is
    ``x1_true - x1r_period[k]``; ``N = len(x1r_period)``.  The lead-in (n < 0) and
    stamps off the grid are left out.  An iteration gets its RMS over its N phase
    samples only when every one is there and finite (a stamp recorded twice counts
    once, with its first value); otherwise it has none (the caller's NaN).
    """
    x1r = np.asarray(x1r_period, dtype=float)
    samples = int(x1r.size)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    x1 = np.asarray(x1_true, dtype=float)
    if stamps.shape != x1.shape or stamps.ndim != 1:
        raise ValueError(f"stamps ({stamps.shape}) and x1_true ({x1.shape}) must be 1-D arrays "
                         "of one length")
    if samples == 0 or dt_ns <= 0:
        raise ValueError(f"true_error_rms needs a period of samples (N = {samples}) and a "
                         f"positive dt (dt_ns = {dt_ns})")
    n, off_grid = np.divmod(stamps - int(t0_ns), int(dt_ns))
    keep = (off_grid == 0) & (n >= 0)
    n, x1 = n[keep], x1[keep]
    n, first = np.unique(n, return_index=True)
    x1 = x1[first]
    iteration, phase = np.divmod(n, samples)
    errors = np.full((int(iteration.max()) + 1 if iteration.size else 0, samples), np.nan)
    errors[iteration, phase] = x1 - x1r[phase]
    return {i + 1: float(_rms(row)) for i, row in enumerate(errors) if np.isfinite(row).all()}
