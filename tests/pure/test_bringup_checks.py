"""``pm_bringup``'s own checks and process hygiene, without ROS.

* its nodes die with it, SIGKILL included (:func:`~pm_bringup.bringup.die_with_parent`);
* it lists only the trial files that exist.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

from pm_bringup import bringup


def _gone(pid: int) -> bool:
    """Return True once ``pid`` has exited (reaped, or a zombie nobody waits for)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"


_PARENT = """
import os, subprocess, sys, time
from pm_bringup.bringup import die_with_parent
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"],
                         preexec_fn=die_with_parent(os.getpid()))
print(child.pid, flush=True)
time.sleep(120)
"""


def test_a_child_started_by_bringup_dies_when_bringup_is_killed_with_sigkill():
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        assert not _gone(child)
        parent.kill()          # SIGKILL: no handler of the parent runs
        parent.wait(10.0)
        deadline = time.monotonic() + 20.0
        while not _gone(child):
            assert time.monotonic() < deadline, f"child {child} outlived its killed parent"
            time.sleep(0.02)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_a_child_whose_parent_died_before_the_prctl_gets_the_signal_at_once():
    arm = bringup.die_with_parent(parent_pid=1)   # not our parent: as if it had died
    child = subprocess.run([sys.executable, "-c", "import time; time.sleep(120)"],
                           preexec_fn=arm, timeout=20.0)
    assert child.returncode == -signal.SIGTERM


def test_only_the_trial_files_that_exist_are_listed(tmp_path: Path):
    folder = tmp_path / "t"
    (folder / "logs").mkdir(parents=True)
    assert bringup.trial_paths(folder, "t", record=True) == [f"  logs:      {folder / 'logs'}/"]
    (folder / "t_0.mcap").write_bytes(b"")
    lines = bringup.trial_paths(folder, "t", record=True)
    assert "incomplete: no metadata.yaml" in lines[0] and "recover" in lines[0]
    (folder / "metadata.yaml").write_text("")
    (folder / "summary.csv").write_text("")
    (folder / "buffers").mkdir()
    lines = bringup.trial_paths(folder, "t", record=True)
    assert [line.split()[0] for line in lines] == ["bag:", "summary:", "buffers:", "logs:"]
    assert not any("bag:" in line for line in bringup.trial_paths(folder, "t", record=False))


_STUBBORN = """
import signal, sys, time
for name in sys.argv[1:]:
    signal.signal(getattr(signal, name), signal.SIG_IGN)
print("ready", flush=True)
time.sleep(120)
"""


def test_a_node_that_ignores_the_stop_signals_is_escalated_and_named(tmp_path: Path):
    nodes = [bringup.NodeProcess(name, [sys.executable, "-c", _STUBBORN, *ignored],
                                 tmp_path / f"{name}.log")
             for name, ignored in (("polite", ()), ("deaf_to_sigint", ("SIGINT",)),
                                   ("deaf_to_both", ("SIGINT", "SIGTERM")))]
    processes = bringup.TrialProcesses(nodes)
    processes.start({"PATH": "/usr/bin:/bin"})
    try:
        deadline = time.monotonic() + 20.0
        while not all("ready" in (n.log_path.read_text() if n.log_path.exists() else "")
                      for n in nodes):
            assert time.monotonic() < deadline, "the stand-ins did not start"
            time.sleep(0.02)
        codes = processes.stop(plant_grace=0.0, timeout=0.5)
    finally:
        for node in nodes:
            if node.poll() is None and node.process is not None:
                node.process.kill()
    assert codes == {"polite": -signal.SIGINT, "deaf_to_sigint": -signal.SIGTERM,
                     "deaf_to_both": -signal.SIGKILL}
    assert processes.forced == {"deaf_to_sigint": "SIGTERM", "deaf_to_both": "SIGKILL"}
