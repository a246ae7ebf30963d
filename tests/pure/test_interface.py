"""The interface contract: one source of truth, and its page generated from it."""

from __future__ import annotations

from pathlib import Path

from pm_description import interface as api
from pm_description.scenario import CONTROLLER_NODE, REFERENCE_NODE, SIM_NODE

ROOT = Path(__file__).resolve().parents[2]


def test_docs_interface_page_is_the_generated_contract():
    page = (ROOT / "docs" / "interface.md").read_text()
    assert page == api.markdown(), (
        "docs/interface.md is stale: regenerate it with "
        "`.venv/bin/python -m pm_description.interface > docs/interface.md`")


def test_every_topic_is_relative_except_clock_and_uses_common_interfaces():
    common = {"sensor_msgs", "trajectory_msgs", "diagnostic_msgs", "rosgraph_msgs"}
    for spec in api.TOPICS:
        package, kind, name = spec.type_name.split("/")
        assert package in common and kind == "msg" and name
        assert spec.name.startswith("/") == (spec is api.CLOCK), spec.name
        assert spec.name == spec.name.lower(), f"REP 144: {spec.name}"


def test_loop_topics_are_stamped_message_types():
    import importlib
    for spec in api.LOOP_TOPICS:
        package, _, name = spec.type_name.split("/")
        cls = getattr(importlib.import_module(f"{package}.msg"), name)
        assert "header" in cls.get_fields_and_field_types(), spec.name


def test_pressure_conversion_round_trips_and_uses_pascal():
    p0 = 338.536
    for u in (-30.0, -8.536, 0.0, 1e-9, 12.25):
        pa = api.command_to_pressure(u, p0)
        assert abs(pa - (p0 + u) * 1000.0) < 1e-9
        assert abs(api.pressure_to_command(pa, p0) - u) < 1e-10


def test_sample_period_must_be_whole_nanoseconds():
    import pytest
    assert api.sample_period_ns(1000.0) == 1_000_000
    assert api.sample_period_ns(500.0) == 2_000_000
    with pytest.raises(ValueError, match="whole number of nanoseconds"):
        api.sample_period_ns(3.0)


def test_controller_state_labels_are_unique_and_node_names_follow_rep144():
    labels = [f[0] for f in api.CONTROLLER_STATE_FIELDS]
    assert len(labels) == len(set(labels))
    for node in (SIM_NODE, REFERENCE_NODE, CONTROLLER_NODE):
        assert node == node.lower() and node.replace("_", "").isalnum()


def test_services_are_private_to_their_node_and_clients_name_the_node():
    # ``~/`` would expand to the caller's own node name: a client must name the server.
    for spec in api.SERVICES:
        assert spec.name.startswith("~/") and "/" not in spec.name[2:], spec.name
        assert spec.client_name() == f"{spec.server}/{spec.name[2:]}"
    assert api.RESET_FAULT.server == CONTROLLER_NODE
    assert api.RESET_FAULT.client_name() == "pm_ilc_controller/reset_fault"
    assert api.RESET_FAULT.client_name("second_controller") == "second_controller/reset_fault"
