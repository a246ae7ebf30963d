"""Shared by the trial tests: run pm_bringup, decode its bag, compare with the offline run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pm_description import interface as api
from pm_bag.rclpy_decode import iter_decoded
from pm_ros_common.stamps import stamp_ns

ROOT = Path(__file__).resolve().parents[2]


def run_bringup(bags: Path, trial: str, *extra: str, timeout: float = 240.0
                ) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "pm_bringup.bringup", "--case", "paper_case1",
           "--bags", str(bags), "--trial", trial, *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                         for p in sorted((bags / trial / "logs").glob("*.log")))
        pytest.fail(f"pm_bringup exited {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\n"
                    f"stderr:\n{proc.stderr[-3000:]}\n{logs}")
    return proc


def decode(bag: Path) -> dict[str, list]:
    """Return every message of a bring-up bag by contract topic (``/joint_states``, ...).

    A trial's topics are recorded under its namespace (``/<trial>/joint_states``);
    here they are keyed by their contract name, ``/clock`` stays ``/clock``.
    """
    out: dict[str, list] = {}
    for m in iter_decoded(bag):
        out.setdefault("/" + m.topic.rsplit("/", 1)[-1], []).append(m.message)
    return out


def by_stamp(messages: list) -> dict[int, object]:
    table = {}
    for msg in messages:
        stamp = stamp_ns(msg.header.stamp)
        assert stamp not in table, f"duplicate sample at stamp {stamp} ns"
        table[stamp] = msg
    return table


def t0_of(topics: dict[str, list]) -> int:
    (trajectory,) = topics["/" + api.REFERENCE_TRAJECTORY.name]
    return stamp_ns(trajectory.header.stamp)


def check_against_offline(topics: dict[str, list], offline, dt_ns: int, p0_kpa: float,
                          lead_samples: int, iterations: int | None = None) -> None:
    """Assert the recorded loop equals the offline run (``iterations``: all of ``offline``'s)."""
    iterations = offline.iterations if iterations is None else iterations
    states = by_stamp(topics["/" + api.STATE.name])
    commands = by_stamp(topics["/" + api.PRESSURE_COMMAND.name])
    references = by_stamp(topics["/" + api.REFERENCE.name])
    t0 = t0_of(topics)
    n = offline.samples
    learning = [t0 + j * dt_ns for j in range(iterations * n)]
    lead = [t0 - (lead_samples - m) * dt_ns for m in range(lead_samples)]
    # Exactly the learning samples plus the lead-in: nothing lost, nothing extra.
    for name, table in (("state", states), ("command", commands), ("reference", references)):
        assert sorted(table) == lead + learning, (
            f"{name}: {len(table)} samples, expected {len(lead)} lead-in + {len(learning)}")
    x1 = np.array([states[t].position[0] for t in learning]).reshape(iterations, n)
    x2 = np.array([states[t].velocity[0] for t in learning]).reshape(iterations, n)
    u = np.array([commands[t].fluid_pressure / 1000.0 - p0_kpa
                  for t in learning]).reshape(iterations, n)
    s = offline.signals
    assert np.max(np.abs(x1 - s["x1"])) < 1e-9
    assert np.max(np.abs(x2 - s["x2"])) < 1e-9
    assert np.max(np.abs(u - s["u"])) < 1e-9
    # The reference stream labels each sample: time since t0, negative in the lead-in.
    for t in lead[:3] + learning[:3] + learning[-3:]:
        point = references[t].points[0]
        tfs = stamp_ns(point.time_from_start)
        assert tfs == t - t0
    if lead_samples:
        lx1 = np.array([states[t].position[0] for t in lead])
        lu = np.array([commands[t].fluid_pressure / 1000.0 - p0_kpa for t in lead])
        assert np.max(np.abs(lx1 - offline.lead_in["x1"])) < 1e-9
        assert np.max(np.abs(lu - offline.lead_in["u"])) < 1e-9
    # controller_state labels iterations: 0 in the lead-in, 1..N after.
    law = by_stamp(topics["/" + api.CONTROLLER_STATE.name])
    labels = [f[0] for f in api.CONTROLLER_STATE_FIELDS]
    it = labels.index("iteration")
    labelled = [int(law[t].position[it]) for t in lead + learning]
    assert labelled == [0] * len(lead) + [i + 1 for i in range(iterations) for _ in range(n)]
    assert list(law[learning[0]].name) == labels
