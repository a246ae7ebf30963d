"""``pm_bringup`` keeps DDS discovery on this machine unless the user chose otherwise."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import pytest

from pm_bringup import bringup
from pm_bringup.bringup import DISCOVERY_RANGE, discovery_report, trial_environment
from pm_description.scenario import load_scenario, paper_scenario_path


def test_an_unset_discovery_range_becomes_localhost_and_the_caller_s_mapping_is_untouched():
    environ = {"PATH": "/usr/bin", "ROS_DOMAIN_ID": "7"}
    env = trial_environment(environ)
    assert env == {"PATH": "/usr/bin", "ROS_DOMAIN_ID": "7", DISCOVERY_RANGE: "LOCALHOST"}
    assert DISCOVERY_RANGE not in environ


def test_an_empty_discovery_range_is_read_as_unset():
    assert trial_environment({DISCOVERY_RANGE: ""})[DISCOVERY_RANGE] == "LOCALHOST"


@pytest.mark.parametrize("chosen", ["SUBNET", "LOCALHOST", "OFF", "SYSTEM_DEFAULT"])
def test_a_discovery_range_the_user_set_is_kept(chosen: str):
    environ = {DISCOVERY_RANGE: chosen, "ROS_STATIC_PEERS": "192.168.1.20"}
    assert trial_environment(environ) == environ


def test_the_report_says_which_range_and_whether_it_is_the_default():
    unset: dict[str, str] = {}
    line = discovery_report(unset, trial_environment(unset))
    assert "LOCALHOST" in line and "default" in line and "unset" in line
    chosen = {DISCOVERY_RANGE: "SUBNET"}
    line = discovery_report(chosen, trial_environment(chosen))
    assert "SUBNET" in line and "default" not in line
    peers = {DISCOVERY_RANGE: "LOCALHOST", "ROS_STATIC_PEERS": "10.0.0.2"}
    assert "10.0.0.2" in discovery_report(peers, trial_environment(peers))


class _QuietListener:
    """Stand-in for the bring-up's rclpy listener: no summaries, no plant status."""

    def __init__(self) -> None:
        self.rows: dict[int, dict[str, Any]] = {}
        self.sim_status: dict[str, str] = {}
        seen_by_listener.append(os.environ.get(DISCOVERY_RANGE))

    def spin_once(self, timeout: float) -> None:
        pass

    def close(self) -> None:
        pass


seen_by_listener: list[str | None] = []


def test_run_trial_starts_every_node_and_its_own_listener_with_local_discovery(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """Driven through run_trial with its processes and listener replaced: no ROS graph."""
    monkeypatch.delenv(DISCOVERY_RANGE, raising=False)
    started: list[dict[str, str]] = []

    def start(self: bringup.TrialProcesses, env: dict[str, str], rt_priority: int = 0) -> None:
        started.append(env)
        raise KeyboardInterrupt   # as if Ctrl-C right after the start: run_trial stops cleanly

    monkeypatch.setattr(bringup.TrialProcesses, "start", start)
    monkeypatch.setattr(bringup.TrialProcesses, "stop", lambda self, *a, **k: {})
    monkeypatch.setattr(bringup, "_SummaryListener", _QuietListener)
    seen_by_listener.clear()
    path = paper_scenario_path("paper_case1")
    log = io.StringIO()
    bringup.run_trial(load_scenario(path), Path(path), 1, "lockstep", tmp_path, "env_check",
                      record=True, timeout=5.0, log=log)
    assert [env[DISCOVERY_RANGE] for env in started] == ["LOCALHOST"]
    assert seen_by_listener == ["LOCALHOST"]
    lines = [line for line in log.getvalue().splitlines() if "discovery range" in line]
    assert len(lines) == 1 and "LOCALHOST" in lines[0], log.getvalue()
