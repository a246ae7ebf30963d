"""Lockstep is deterministic whatever the load (issue 13, item 5).

A lockstep trial runs beside two CPU hogs (one per core of the CI machine), and
in its second iteration pm_reference and then pm_sim are stopped (SIGSTOP) for
longer than the controller's watchdog and the reference's liveliness lease
(0.1 s here, bring-up's 1 s otherwise): what a loaded machine does to a loop at
random, made certain.  The controller's ``clock_mode: lockstep`` (set by
bring-up) keeps every wall-clock event out of the loop: the bag must hold
exactly one command per sample and equal the offline run to 1e-9 (as
tests/ros/test_trial.py checks it).  Before, the lapsed lease answered samples
with P0 and the watchdog put a second command on a sample's stamp.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pm_description import interface as api
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_ilc_controller.simulation import simulate
from support.trials import check_against_offline, decode

pytestmark = pytest.mark.ros

ITERATIONS = 4
SHORT_S = 0.1       # watchdog.timeout and liveliness.lease
PAUSE_S = 0.5       # each node stopped this long: five deadlines


@pytest.fixture
def cpu_hogs():
    """Two busy loops beside the trial; killed by PID afterwards."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(2)]
    try:
        yield hogs
    finally:
        for hog in hogs:
            hog.kill()
        for hog in hogs:
            hog.wait(timeout=10)


def child_pid(parent: int, module: str) -> int:
    """Return the PID of the child of ``parent`` that runs ``python -m module``."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == parent and module.encode() in cmdline:
            return int(entry.name)
    raise LookupError(f"no child of {parent} runs {module}")


def wait_for_text(path: Path, text: str, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file() and text in path.read_text():
            return
        if proc.poll() is not None:
            pytest.fail(f"pm_bringup ended ({proc.returncode}) before {text!r} in {path.name}")
        time.sleep(0.01)
    pytest.fail(f"no {text!r} in {path} after {timeout} s")


def pause(pid: int) -> None:
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(PAUSE_S)       # the stop itself: longer than every deadline
    finally:
        os.kill(pid, signal.SIGCONT)


def test_a_lockstep_trial_beside_cpu_hogs_and_stalls_equals_the_offline_run(cpu_hogs, tmp_path):
    trial = tmp_path / "loaded"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pm_bringup.bringup", "--case", "paper_case1", "--bags",
         str(tmp_path), "--trial", "loaded", "--iterations", str(ITERATIONS),
         "--param", f"pm_ilc_controller:watchdog.timeout={SHORT_S}",
         "--param", f"pm_reference:liveliness.lease={SHORT_S}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        controller_log = trial / "logs" / "pm_ilc_controller.log"
        wait_for_text(controller_log, "iteration 1: rms e1", 120.0, proc)
        pause(child_pid(proc.pid, "pm_reference.reference_node"))
        pause(child_pid(proc.pid, "pm_sim_node.sim_node"))
        assert "trial complete" not in controller_log.read_text(), "paused after the trial"
        out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)
    assert proc.returncode == 0, out[-3000:]
    assert all(hog.poll() is None for hog in cpu_hogs), "a CPU hog ended during the trial"
    log = controller_log.read_text()
    # the stalls were seen (said on the console) and changed nothing
    assert "lockstep: the plant waits for the answer" in log
    assert "lost its liveliness; lockstep: the trial goes on unchanged" in log
    assert "commanding the safe pressure" not in log
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    offline = simulate(scenario, ITERATIONS)
    topics = decode(trial)
    # one command per sample (a watchdog command would repeat a stamp), each the offline one
    check_against_offline(topics, offline, api.sample_period_ns(scenario.sample_rate),
                          scenario.nominal_pressure / 1000.0, 0)
