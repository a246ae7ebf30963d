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


def test_floor_bench_measures_both_schedulings():
    out = _run("floor.py", "--quick")
    assert "### Floor: the bare 1 kHz Python loop, 2 s" in out
    rows = {cells[0]: cells for cells in _rows(out)}
    assert set(rows) == {"normal", "SCHED_FIFO 10"}, rows
    # 2 s at 1 kHz; SCHED_FIFO either granted or the refusal said
    assert all(cells[2] == "2000" for cells in rows.values())
    assert rows["SCHED_FIFO 10"][1] == "yes" or rows["SCHED_FIFO 10"][1].startswith("no: ")


def test_floor_bench_refuses_a_bad_priority():
    proc = subprocess.run([sys.executable, str(BENCH / "floor.py"), "--priorities", "0,100"],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2 and "100 must be in 0..99" in proc.stderr


def _rows(markdown: str) -> list[list[str]]:
    """Return the cells of every table row of ``markdown`` (header and rule left out)."""
    rows = []
    for block in markdown.split("\n\n"):
        lines = [line for line in block.splitlines() if line.startswith("|")]
        rows += [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    return rows


@pytest.mark.ros
@pytest.mark.slow
def test_ros_benches_print_their_tables():
    out = _run("pingpong.py", "--quick")
    assert "round trips/s" in out and re.search(r"\|\s+events\s+\|", out)
    out = _run("lockstep.py", "--quick", "--host", "composed")
    assert "### Lockstep ROS" in out and "samples/s" in out
    assert re.search(r"\|\s+composed\s+\|\s+events\s+\|\s+yes\s+\|\s+3\s+\|", out), out
    out = _run("realtime.py", "--quick", "--floor", "--host", "separate")
    assert "### Realtime at 1 kHz" in out and "latency p99 us" in out
    assert "(before the realtime trials)" in out and "(after the realtime trials)" in out
    assert "### Realtime against the floor of the same run" in out
    assert re.search(r"\|\s+separate\s+\|\s+SCHED_FIFO 10\s+\|\s+3\s+\|", out), out
    out = _run("latency.py", "--quick")
    assert "### Latency: a dead peer" in out and "simulator killed" in out
    assert "### Bag writer: 10,000 writes" in out


@pytest.mark.ros
@pytest.mark.slow
def test_robustness_bench_runs_the_docs_command_beside_a_hog_it_kills():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, str(BENCH / "robustness.py"), "--quick", "--case",
                           "paper_case1", "--host", "composed"], capture_output=True, text=True,
                          timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert "### Robustness: 2 realtime iterations, one CPU hog" in proc.stdout
    (row,) = [cells for cells in _rows(proc.stdout) if cells[0] == "paper_case1"]
    # composed: realtime's default host, so the docs' command carries no --host
    assert row[1] == "composed" and re.fullmatch(r"[01] / 1", row[2]), row
    assert row[-1] == ("`PM_ILC_RT_PRIORITY=10 scripts/rosns .venv/bin/pm_bringup --case "
                       "paper_case1 --iterations 2 --clock-mode realtime`")
    pids = [int(p) for p in re.findall(r"CPU hog pid (\d+) killed", proc.stderr)]
    assert len(pids) == 1, proc.stderr
    # gone, or (a reused pid) no longer the hog
    cmdline = Path(f"/proc/{pids[0]}/cmdline")
    assert not cmdline.exists() or b"while 1: pass" not in cmdline.read_bytes()


#: every part's title on the page of a --quick run (none "not measured")
QUICK_TITLES = (
    "### Headline: issue 14's targets", "### Offline: one run, 2 iterations",
    "### Robustness study: 81 sets x 2 iterations", "### Sweep command",
    "### Bag writer alone: 2,000 samples", "### pm_recorder in a lockstep trial",
    "### Floor: bare rclpy ping-pong", "### Lockstep ROS",
    "### Floor: the bare 1 kHz Python loop, 2 s (before the realtime trials)",
    "### Realtime at 1 kHz: 3 s of learning iterations of paper_case1 (SCHED_FIFO 10",
    "### Realtime at 1 kHz: 3 s of learning iterations of paper_case1 (normal scheduling)",
    "### Realtime at 1 kHz: 3 s of learning iterations of paper_case1 (normal, 200 us spin",
    "### Floor: the bare 1 kHz Python loop, 2 s (after the realtime trials)",
    "### Realtime against the floor of the same run",
    "### Robustness: 2 realtime iterations, one CPU hog")


@pytest.mark.ros
@pytest.mark.slow
def test_run_all_quick_writes_every_part_side_by_side(tmp_path):
    out_md = tmp_path / "performance.md"
    _run("run_all.py", "--quick", "--out", str(out_md), timeout=1200)
    text = out_md.read_text()
    for title in QUICK_TITLES:
        assert title in text, title
    assert "not measured" not in text
    rows = _rows(text)
    # both hosts in lockstep and in realtime against the floor
    for host in ("separate", "composed"):
        assert any(r[0] == host and r[1] == "events" and r[2] == "yes" for r in rows), host
        assert any(r[0] == host and r[1] == "SCHED_FIFO 10" for r in rows), host
        assert any(r[0] == host and r[1] == "normal" for r in rows), host
    # robustness: both cases on both hosts; the headline judges nothing in a quick run
    assert {(r[0], r[1]) for r in rows if r[0].startswith("paper_case")} >= {
        (c, h) for c in ("paper_case1", "paper_case2") for h in ("separate", "composed")}
    headline = text[text.index("### Headline"):text.index("## ", text.index("### Headline")
                                                          + 5)]
    judged = [r[-1] for r in _rows(headline)]
    assert len(judged) == 12 and set(judged) == {"n/a"}, judged
    # every table says what made it and under which load
    for section in text.split("\n### ")[1:]:
        if section.startswith(("Headline", "Profile")):
            continue
        assert "bench/" in section or "pm_ilc_sweep" in section, section[:80]
        assert "load" in section.lower(), section[:80]
