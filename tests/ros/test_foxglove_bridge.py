"""The live view: pm_bringup --foxglove serves a lockstep trial over the Foxglove protocol.

A client that speaks the Foxglove WebSocket protocol itself (support/foxglove_client.py;
foxglove-sdk 0.30 names it ``foxglove.sdk.v1``, the renamed ``foxglove.websocket.v1``)
connects to the bridge of a lockstep trial of 20 iterations (decimation 7 through
``--param``): the server's info, every contract topic advertised with ``cdr`` and
its ``ros2msg`` schema (name and text as rosbag2 stores them, the bag's own
schemas), the derived JSON channels; the subscribed 1 kHz channels carry every
7th sample exactly (stamps 7 ms apart, counted on the stamps inside the CDR, not
on the wall clock), each message byte for byte the one the recorder wrote to the
bag; ``/pm_ilc/limits`` carries the scenario's kb1, kb2, ks1, ks2,
``/pm_ilc/rms_e1`` the controller's per-iteration RMS and ``/pm_ilc/rms_e1_history``
all of it so far after each iteration (its last message: every iteration).
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pm_bag.reader import iter_with_schemas
from pm_description.scenario import load_scenario, paper_scenario_path
from pm_foxglove_bridge.channels import LIMITS_CHANNEL, RMS_E1_CHANNEL, RMS_HISTORY_CHANNEL, \
    bridged_topics, derived_channels
from pm_ros_common.cdr import read_stamp
from support.foxglove_client import SUBPROTOCOL, collect
from support.node_processes import DT_NS, child_env

DECIMATION = 7
ITERATIONS = 20
CHECKED = ("/joint_states", "/controller_state", "/pressure_command")


def _wait(condition, timeout: float, what: str, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            pytest.fail(f"pm_bringup exited {proc.returncode} while waiting for {what}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {timeout} s")
        time.sleep(0.05)


def _port(log: Path) -> int | None:
    try:
        text = log.read_text()
    except OSError:
        return None
    marker = "on ws://127.0.0.1:"
    if marker not in text:
        return None
    return int(text.split(marker, 1)[1].split()[0])


def test_a_lockstep_trial_is_served_decimated_as_the_bag_recorded_it(tmp_path):
    trial = "fox"
    log = tmp_path / trial / "logs" / "pm_foxglove_bridge.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pm_bringup.bringup", "--case", "paper_case1", "--bags",
         str(tmp_path), "--trial", trial, "--iterations", str(ITERATIONS), "--foxglove", "0",
         "--param", f"pm_foxglove_bridge:decimation={DECIMATION}"],
        env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stop = None
    try:
        _wait(lambda: _port(log) is not None, 60, "bridge port in its log", proc)
        names = {t.channel for t in bridged_topics()}
        session, stop, thread = collect(f"ws://127.0.0.1:{_port(log)}",
                                        set(CHECKED) | set(derived_channels()),
                                        names | set(derived_channels()))
        _wait(session.subscribed.is_set, 30, "advertisement of every channel", proc)
        out, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, out
        assert session.closed.wait(30), "the bridge did not close the connection at the end"
    finally:
        if stop is not None:
            stop.set()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    assert not session.error, session.error

    # serverInfo and the advertised channels, against the bag's own schemas
    assert session.subprotocol == SUBPROTOCOL
    assert session.server_info["name"] == "pm_ilc /fox", session.server_info
    bag_schemas = {m.topic.removeprefix("/fox"): (s.name, s.encoding, s.data.decode())
                   for m, s in iter_with_schemas(tmp_path / trial)}
    assert set(session.channels) == names | set(derived_channels())
    for topic in bridged_topics():
        channel = session.channels[topic.channel]
        assert channel["encoding"] == "cdr" and channel["schemaEncoding"] == "ros2msg", channel
        assert channel["schemaName"] == topic.spec.type_name
        if topic.channel in bag_schemas:
            assert (channel["schemaName"], "ros2msg", channel["schema"]) == \
                bag_schemas[topic.channel], topic.channel
    assert {"/joint_states", "/controller_state"} <= set(bag_schemas)
    print(f"[foxglove] {len(session.channels)} channels: " + ", ".join(
        f"{c['topic']} ({c['schemaName'] or c['encoding']})"
        for c in sorted(session.channels.values(), key=lambda c: c["topic"])))
    for name in derived_channels():
        assert session.channels[name]["encoding"] == "json"
        assert session.channels[name]["schemaEncoding"] == "jsonschema"

    # decimated: consecutive stamps exactly DECIMATION samples apart, bytes as in the bag
    recorded = {}
    for message, _schema in iter_with_schemas(tmp_path / trial):
        topic = message.topic.removeprefix("/fox")
        if topic in CHECKED:
            recorded.setdefault(topic, {})[read_stamp(message.data)] = message.data
    for topic in CHECKED:
        payloads = session.messages[topic]
        stamps = [read_stamp(p) for p in payloads]
        assert len(stamps) >= 100, (topic, len(stamps))
        steps = {b - a for a, b in zip(stamps, stamps[1:])}
        assert steps == {DECIMATION * DT_NS}, (topic, sorted(steps)[:5])
        span_s = (stamps[-1] - stamps[0]) / 1e9
        print(f"[foxglove] {topic}: {len(stamps)} messages over {span_s:.3f} s of sample time: "
              f"{(len(stamps) - 1) / span_s:.1f} Hz of the trial's 1000 Hz, stamps "
              f"{DECIMATION * DT_NS / 1e6:g} ms apart")
        for stamp, payload in zip(stamps, payloads):
            assert recorded[topic][stamp] == payload, (topic, stamp)

    # the derived channels: the scenario's limits, the controller's per-iteration RMS
    scenario = load_scenario(paper_scenario_path("paper_case1"))
    settings = scenario.controller()
    limits = {json.loads(p)["kb1"] for p in session.messages[LIMITS_CHANNEL]}
    assert limits == {float(settings.kb1)}
    first = json.loads(session.messages[LIMITS_CHANNEL][0])
    assert first["minus_ks2"] == -scenario.velocity_limit and first["kb2"] == float(settings.kb2)
    assert len(session.messages[LIMITS_CHANNEL]) == len(session.messages["/controller_state"])
    summary = {}
    for line in (tmp_path / trial / "summary.csv").read_text().splitlines()[1:]:
        cells = line.split(",")
        summary[int(cells[0])] = float(cells[1])
    rms = {json.loads(p)["iteration"]: json.loads(p) for p in session.messages[RMS_E1_CHANNEL]}
    assert set(rms) and set(rms) <= set(summary)
    for i, row in rms.items():
        assert math.isclose(row["rms_e1"], summary[i], rel_tol=1e-9), (i, row, summary[i])
        assert math.isclose(row["log10_rms_e1"], math.log10(summary[i]), rel_tol=1e-9)
    histories = [json.loads(p) for p in session.messages[RMS_HISTORY_CHANNEL]]
    assert histories, "no /pm_ilc/rms_e1_history"
    last = histories[-1]
    assert last["iteration"] == sorted(summary) == list(range(1, ITERATIONS + 1)), last
    assert all(math.isclose(v, summary[i], rel_tol=1e-9)
               for i, v in zip(last["iteration"], last["rms_e1"])), last
    assert [h["iteration"] for h in histories] == \
        [last["iteration"][:len(h["iteration"])] for h in histories]   # it only grows
    print(f"[foxglove] {LIMITS_CHANNEL}: {len(session.messages[LIMITS_CHANNEL])} messages; "
          f"{RMS_E1_CHANNEL}: iterations {min(rms)}..{max(rms)} of {ITERATIONS}")
