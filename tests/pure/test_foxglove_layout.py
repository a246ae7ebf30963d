"""The live view's layout and channel plan, against the interface contract (no rclpy).

* docs/foxglove/pm_ilc.json (the import file) and pm_ilc.sdk.json (the SDK form) are
  what ``pm_foxglove_layout`` writes (a changed layout is written again, not edited
  by hand), and the import file is the SDK form's panels in the app's saved state;
* every message path of it names a channel the bridge serves, and every
  ``controller_state`` index is the index of the label its series names, in
  :data:`pm_description.interface.CONTROLLER_STATE_FIELDS`;
* the plots the issue asks for are there: e1 and gamma2 against +-kb1, +-kb2; u,
  u_ilc, u_r; x1 and x2 against +-ks1, +-ks2; log10 RMS e1 against the iteration;
* the channel plan: every contract topic but /clock, the 1 kHz ones decimated, the
  schemas ros2msg with their dependencies; the derived messages' values.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from pm_description import interface as api
from pm_foxglove_bridge import layout as fl_layout
from pm_foxglove_bridge.channels import RMS_E1_CHANNEL, \
    RMS_E1_SCHEMA, RMS_HISTORY_CHANNEL, RMS_HISTORY_SCHEMA, SAMPLE_RATE_TOPICS, RmsHistory, \
    bridged_topics, check_decimation, derived_channels, limits_message, rms_e1_messages

ROOT = Path(__file__).resolve().parents[2]
LAYOUT = ROOT / fl_layout.LAYOUT_FILE
SDK_LAYOUT = fl_layout.sdk_path(LAYOUT)
LABELS = [name for name, _unit, _meaning in api.CONTROLLER_STATE_FIELDS]
_PATH = re.compile(r"^(/[A-Za-z0-9_/]+?)\.([a-z0-9_]+)(?:\[(\d+|:)\])?$")


def _series() -> list[dict]:
    return fl_layout.series_paths(json.loads(LAYOUT.read_text()))


def test_the_layout_files_are_what_pm_foxglove_layout_writes(tmp_path):
    assert LAYOUT.read_text() == fl_layout.import_json()
    assert SDK_LAYOUT.read_text() == fl_layout.layout_json()
    out = tmp_path / "layout.json"
    assert fl_layout.main([str(out)]) == 0
    assert out.read_text() == LAYOUT.read_text()
    assert (tmp_path / "layout.sdk.json").read_text() == SDK_LAYOUT.read_text()


def _leaves(tree) -> list[str]:
    if isinstance(tree, str):
        return [tree]
    assert set(tree) == {"direction", "first", "second", "splitPercentage"}, tree
    assert tree["direction"] in ("row", "column") and 0 < tree["splitPercentage"] < 100
    return _leaves(tree["first"]) + _leaves(tree["second"])


def _sdk_panels(node) -> list[dict]:
    if node["type"] == "panel":
        return [node]
    return [p for item in node["items"] for p in _sdk_panels(item["content"])]


def test_the_import_file_is_the_sdk_panels_in_the_apps_saved_state():
    """The form Foxglove exports and *Import from file* reads (docs/live_view.md)."""
    state = json.loads(LAYOUT.read_text())
    assert set(state) == {"configById", "globalVariables", "userNodes", "playbackConfig",
                          "layout"}
    leaves = _leaves(state["layout"])
    assert sorted(leaves) == sorted(state["configById"]) and len(set(leaves)) == 6
    sdk = json.loads(SDK_LAYOUT.read_text())
    assert sdk["version"] == 1
    panels = _sdk_panels(sdk["content"])
    assert [p["panelType"] for p in panels] == ["Plot"] * 6
    # reading order: the left column top to bottom, then the right one
    assert leaves == [f"Plot!{p['config']['paths'][0]['id']}" for p in panels]
    for name, panel in zip(leaves, panels):
        assert state["configById"][name] == {**panel["config"],
                                             "foxglovePanelTitle": panel["title"]}
    # the app's plot draws only a series whose `enabled` is true
    for config in state["configById"].values():
        assert all(series["enabled"] is True for series in config["paths"]), config
        if config["xAxisVal"] == "timestamp":
            assert {s["timestampMethod"] for s in config["paths"]} == {"receiveTime"}
            assert config["followingViewWidth"] > 0
        else:
            # x and y: the arrays of the latest message, paired by index
            assert config["xAxisVal"] == "currentCustom" and config["xAxisPath"]["enabled"]


def test_every_path_names_a_served_channel_and_a_field_of_its_message():
    channels = {t.channel: t for t in bridged_topics()}
    schemas = derived_channels()
    series = _series()
    assert len(series) >= 15
    for item in series:
        match = _PATH.match(item["value"])
        assert match, f"{item['value']!r} is not a /topic.field[index] path"
        topic, fieldname, index = match.groups()
        if topic in schemas:
            field = schemas[topic]["properties"][fieldname]
            # an array is plotted whole ([:]), a number as it is
            assert (field["type"] == "array") == (index == ":"), item
            continue
        assert topic in channels, f"{item['value']}: no channel {topic}"
        assert re.search(rf"^\S+\s+{fieldname}\s*$", channels[topic].schema_text, re.M), item
        if topic == "/" + api.CONTROLLER_STATE.name:
            assert fieldname == "position" and index is not None, item
            assert LABELS[int(index)] == item["id"], \
                f"{item['value']} reads {LABELS[int(index)]!r}, its series is {item['id']!r}"


def test_the_plots_the_live_view_needs_are_there():
    ids = {item.get("id") for item in _series()}
    assert {"e1_m", "gamma2_m_per_s", "u_kpa", "u_ilc_kpa", "u_r_kpa", "x1", "x2",
            "log10_rms_e1"} <= ids
    for key in ("kb1", "kb2", "ks1", "ks2"):
        assert {key, f"minus_{key}"} <= ids
    values = {item["value"] for item in _series()}
    assert {"/joint_states.position[0]", "/joint_states.velocity[0]",
            f"{RMS_HISTORY_CHANNEL}.iteration[:]", f"{RMS_HISTORY_CHANNEL}.log10_rms_e1[:]"} \
        <= values


def test_a_label_that_is_not_in_the_interface_is_refused():
    assert fl_layout.controller_state_path("e1_m") == \
        f"/controller_state.position[{LABELS.index('e1_m')}]"
    with pytest.raises(ValueError, match="'e3_m' is not a controller_state label"):
        fl_layout.controller_state_path("e3_m")


def test_the_channel_plan_serves_the_contract_decimating_the_1_khz_topics():
    topics = bridged_topics(decimation=4)
    assert {t.spec for t in topics} == set(api.TOPICS) - {api.CLOCK}
    assert api.CLOCK in {t.spec for t in bridged_topics(clock=True)}
    for t in topics:
        assert t.keep_every == (4 if t.spec in SAMPLE_RATE_TOPICS else 1), t.channel
        assert t.channel == "/" + t.spec.name and t.schema_name == t.spec.type_name
    state = next(t for t in topics if t.spec is api.STATE)
    assert state.schema_text.startswith("# This is a message that holds data to describe")
    assert "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" in state.schema_text
    assert "\nMSG: builtin_interfaces/Time\n" in state.schema_text
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="must be an integer >= 1"):
            check_decimation(bad)


def test_the_derived_messages():
    limits = json.loads(limits_message(0.0048, 0.006, 0.02, 0.15))
    assert limits == {"kb1": 0.0048, "kb2": 0.006, "ks1": 0.02, "ks2": 0.15,
                      "minus_kb1": -0.0048, "minus_kb2": -0.006, "minus_ks1": -0.02,
                      "minus_ks2": -0.15}
    with pytest.raises(ValueError, match="kb2 = 0.0 must be a finite value > 0"):
        limits_message(0.0048, 0.0, 0.02, 0.15)
    rows = [{"iteration": 1.0, "rms_e1": 1e-4}, {"iteration": 2.0, "rms_e1": 0.0},
            {"iteration": 3.0, "rms_e1": math.nan}, {"rms_e1": 1e-5},
            {"iteration": 4.0, "rms_e1": 2e-5}]
    out = [json.loads(m) for m in rms_e1_messages(rows)]
    assert [m["iteration"] for m in out] == [1, 4]
    assert math.isclose(out[0]["log10_rms_e1"], -4.0) and out[1]["rms_e1"] == 2e-5


def test_the_rms_history_holds_every_iteration_so_far_in_order():
    history = RmsHistory()
    assert history.add([]) is None
    first = json.loads(history.add(rms_e1_messages([{"iteration": 2.0, "rms_e1": 1e-5}])))
    assert first == {"iteration": [2], "rms_e1": [1e-5], "log10_rms_e1": [-5.0]}
    # a latched summary seen again replaces its iteration; an earlier one goes before it
    both = json.loads(history.add(rms_e1_messages([{"iteration": 1.0, "rms_e1": 1e-4},
                                                   {"iteration": 2.0, "rms_e1": 2e-5}])))
    assert both["iteration"] == [1, 2] and both["rms_e1"] == [1e-4, 2e-5]
    assert both["log10_rms_e1"] == [math.log10(1e-4), math.log10(2e-5)]
    assert set(both) == set(RMS_HISTORY_SCHEMA["properties"]) == set(RMS_E1_SCHEMA["properties"])
    assert RMS_HISTORY_CHANNEL in derived_channels() and RMS_E1_CHANNEL in derived_channels()
