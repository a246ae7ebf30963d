"""Helpers of the bag-analysis tests: table comparison and the pm_ilc_analyze command."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from pm_ilc_controller.metrics import COLUMNS
from pm_ilc_tools import analyze_cli


def assert_rows_close(rows: Sequence[Mapping[str, Any]], expected: Sequence[Mapping[str, Any]],
                      rtol: float = 1e-9, columns: Sequence[str] | None = None) -> None:
    """Assert two per-iteration tables hold the same iterations and values (to ``rtol``).

    ``columns``: the columns compared (default: every column of metrics.COLUMNS after
    ``iteration``; NaN equals NaN).
    """
    assert [r["iteration"] for r in rows] == [r["iteration"] for r in expected]
    names = list(columns) if columns is not None else [name for name, *_ in COLUMNS[1:]]
    for row, want in zip(rows, expected):
        for name in names:
            np.testing.assert_allclose(row[name], want[name], rtol=rtol, atol=0.0,
                                       err_msg=f"iteration {row['iteration']}, {name}")


def run_cli(capsys: Any, *args: Any) -> tuple[int, str, str]:
    """Run pm_ilc_analyze in this process; return (exit code, stdout, stderr)."""
    code = analyze_cli.main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err
