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

    def __init__(self, namespace: str = "/") -> None:
        self.rows: dict[int, dict[str, Any]] = {}
        self.sim_status: dict[str, str] = {}
        self.controller_events: list[tuple[str, str, str]] = []
        seen_by_listener.append(os.environ.get(DISCOVERY_RANGE))

    def spin_once(self, timeout: float) -> None:
        pass

    def discovery_state(self) -> str:
        return "no graph"

    def other_publishers(self) -> str:
        return ""

    def nodes_in_namespace(self, listen_s: float, until_found: bool = False) -> list[str]:
        return []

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
    # No summary ever arrived, and the (empty) trial folder holds no bag: both are said.
    assert ("0 of 1 iteration summaries arrived here live (no graph); the trial has 0 of 1"
            in log.getvalue()), log.getvalue()


def _summary_message(iterations: list[int]) -> Any:
    """Return the CDR of an ``iteration_summary`` as the controller publishes it (rosbags)."""
    from rosbags.typesys import Stores, get_typestore

    from pm_ilc_controller.metrics import COLUMNS

    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types

    def status(i: int) -> Any:
        values = [types["diagnostic_msgs/msg/KeyValue"](key="iteration", value=str(i))]
        values += [types["diagnostic_msgs/msg/KeyValue"](key=name, value=f"{i * 1e-4 + k:.6g}")
                   for k, (name, *_) in enumerate(COLUMNS[1:])]
        values.append(types["diagnostic_msgs/msg/KeyValue"](key="barrier_samples", value=str(i)))
        return types["diagnostic_msgs/msg/DiagnosticStatus"](
            level=0, name="pm_ilc_controller: iteration", message="", hardware_id="pm",
            values=values)

    stamp = types["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
    header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="")
    msg = types["diagnostic_msgs/msg/DiagnosticArray"](header=header,
                                                       status=[status(i) for i in iterations])
    return bytes(store.serialize_cdr(msg, msg.__msgtype__))


def test_summaries_the_listener_missed_are_read_from_the_trial_bag(tmp_path: Path):
    """Bring-up's fallback when its own listener discovered the controller too late."""
    from pm_bag import QosProfile, Rosbag2Writer
    from pm_ilc_controller.metrics import COLUMNS

    with Rosbag2Writer(tmp_path / "trial") as writer:
        writer.add_topic("/iteration_summary", "diagnostic_msgs/msg/DiagnosticArray",
                         QosProfile(durability="transient_local", depth=10))
        writer.write("/iteration_summary", _summary_message([1]), 1_000)
        writer.write("/iteration_summary", _summary_message([2, 3]), 2_000)
    rows = bringup.recorded_summaries(tmp_path / "trial")
    assert sorted(rows) == [1, 2, 3]
    for i, row in rows.items():
        assert row["iteration"] == i and row["barrier_samples"] == i
        for k, (name, *_) in enumerate(COLUMNS[1:]):
            assert row[name] == pytest.approx(i * 1e-4 + k, rel=1e-5)


def test_an_unreadable_bag_gives_no_summaries_and_says_why(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert bringup.recorded_summaries(tmp_path / "no_bag_here") == {}
    err = capsys.readouterr().err
    assert "could not read the iteration summaries" in err and "no_bag_here" in err


def test_a_hostile_iteration_summary_is_skipped_not_raised():
    """The listener's parser on what any publisher could send on iteration_summary."""
    from types import SimpleNamespace as NS

    from pm_ilc_controller.metrics import COLUMNS

    def status(**values: str) -> Any:
        return NS(values=[NS(key=k, value=v) for k, v in values.items()])

    complete = {name: "0.5" for name, *_ in COLUMNS}
    statuses = [status(**{**complete, "iteration": "3", "barrier_samples": "2"}),
                status(**{**complete, "iteration": "nan"}),           # no iteration number
                status(**{**complete, "iteration": "4", "rms_e1": "x"}),   # not a number
                status(**{**complete, "iteration": "5", "barrier_samples": "inf"}),
                status(iteration="6", rms_e1="1e-5"),                 # not every column
                status(level="ERROR")]                                # no iteration at all
    rows = list(bringup.summary_rows(NS(status=statuses)))
    assert [r["iteration"] for r in rows] == [3] and rows[0]["barrier_samples"] == 2
    assert rows[0]["rms_e1"] == 0.5
