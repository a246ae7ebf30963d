#!/usr/bin/env python3
"""The safe hold after a latched fault, against the old step to P0, on the plant model.

    .venv/bin/python bench/hold.py

Every latched fault kind is provoked on the simulated benchmark plant (paper case 1,
after 1.5 iterations; tests/support/hold_loop.py, as tests/pure/test_hold.py does),
answered by the hold (``hold.mode = regulate``, the default) or by the step to the
safe pressure (``hold.mode = safe_pressure``); ``reset_fault`` 1.2 s after the fault.
The table is the one in docs/faults.md ("The hold after a latched fault").  No ROS.
"""

from __future__ import annotations

import sys

import common
from common import Section, markdown_table, print_sections

sys.path.insert(0, str(common.ROOT / "tests"))


def run() -> list[Section]:
    import numpy as np
    from support.hold_loop import FAULTS, N, provoke, reset_and_learn

    rows = []
    for kind in FAULTS:
        for mode in ("regulate", "safe_pressure"):
            loop, at = provoke(kind, mode)
            latched = loop.since(at - 1)[0]
            accepted, message, reset_at, first = reset_and_learn(loop, kind)
            held = np.array([row[2:] for row in loop.trace if at - 1 <= row[0] < reset_at])
            end = held[-1]
            rows.append([kind, "hold" if mode == "regulate" else "step to P0",
                         f"({latched[0] * 1e3:.1f} mm, {latched[1] * 1e3:.0f} mm/s)",
                         f"{np.max(np.abs(held[:, 0])) * 1e3:.1f} mm",
                         f"({end[0]:.1e} m, {end[1]:.1e} m/s)",
                         f"{held[:, 2].min() / 1e3:.1f} .. {held[:, 2].max() / 1e3:.1f} kPa",
                         "accepted" if accepted else "refused",
                         f"{(first - reset_at) / N:.2f} periods" if first is not None
                         else "never", loop.sup.faults_latched])
    table = markdown_table(["fault", "answer", "state at the fault", "max \\|x1\\| after",
                            "state at the reset", "pressure", "reset", "back to learning after",
                            "faults latched"], rows)
    return [Section("The hold after a latched fault (benchmark plant, case 1)", table)]


def main() -> int:
    print_sections(run())
    return 0


if __name__ == "__main__":
    sys.exit(main())
