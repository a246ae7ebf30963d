"""The benchmarks under bench/ run and print their tables.

Tiny configurations; no timing is asserted: the numbers depend on the machine.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "bench"


def _run(script: str, *args: str, timeout: float = 240) -> str:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    return proc.stdout


def test_offline_bench_prints_its_tables():
    out = _run("offline.py", "--quick")
    assert "### Offline: one run, 2 iterations" in out
    assert "| paper_case1 |" in out and "real-time factor" in out
    assert "### Offline: gain sweep, 5 parameter sets x 2 iterations" in out


def test_estimation_bench_prints_its_tables():
    out = _run("estimation.py", "--quick")
    assert "### Estimation: cost per sample" in out and "law step, estimator.kind = kalman" in out
    assert "### Estimation: sensor noise, 2 iterations offline" in out
    assert "| paper_case1_length_sensor |" in out and "refused" in out


def test_run_all_writes_the_document_offline_parts(tmp_path):
    out_md = tmp_path / "performance.md"
    _run("run_all.py", "--quick", "--skip-ros", "--profile", "--out", str(out_md))
    text = out_md.read_text()
    for title in ("## Machine", "### Headline", "### Offline: one run", "### Offline: gain sweep",
                  "### Sweep command", "### Profile: one offline run"):
        assert title in text, title
    assert "load average" in text and "rclpy" in text
    assert (tmp_path / "performance_sweep.png").is_file()


@pytest.mark.ros
@pytest.mark.slow
def test_ros_benches_print_their_tables():
    out = _run("pingpong.py", "--quick")
    assert "round trips/s" in out and re.search(r"\|\s+events\s+\|", out)
    out = _run("lockstep.py", "--quick")
    assert "### Lockstep ROS" in out and "samples/s" in out
    out = _run("realtime.py", "--quick")
    assert "### Realtime at 1 kHz" in out and "latency p99 us" in out
    out = _run("latency.py", "--quick")
    assert "### Latency: a dead peer" in out and "simulator killed" in out
    assert "### Bag writer: 10,000 writes" in out
