"""Bags written by rosbag2 itself (tests/fixtures/rosbag2), and QoS stored as rosbag2 Jazzy does.

The reader takes metadata versions 4 and 7 (numeric QoS enums), a data file
not named ``<folder>_0.mcap``, Foxy-era infinite durations and types this
install has no classes for; the analysis refuses them clearly; a profile
given to the writer is stored as rmw reports an offered one.  Replaying them
is tests/ros/test_rosbag2_mcap.py.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from pm_bag import QosProfile, Rosbag2Writer, bag_info, iter_decoded, read_bag
from pm_bag.qos import INFINITE_DURATION_NS
from pm_ilc_tools.analysis import BagAnalysisError, load_trial
from support.analysis import run_cli

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "rosbag2"
INFINITE = {"sec": 9223372036, "nsec": 854775807}


def _upstream_counts(folder: Path) -> dict[str, int]:
    """Topic -> message count, as the bag's own metadata.yaml (written by rosbag2) says."""
    meta = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: t["message_count"]
            for t in meta["topics_with_message_count"]}


@pytest.mark.parametrize("name", ["talker", "cdr_test"])
def test_the_reader_takes_a_ros2_bag_record_bag(name):
    folder = FIXTURES / name
    info = bag_info(folder)
    assert info["complete"] and info["profile"] == "ros2"
    assert {t: v["message_count"] for t, v in info["topics"].items()} == _upstream_counts(folder)
    assert sum(1 for _ in read_bag(folder)) == info["message_count"]


def test_the_talker_bags_messages_decode_to_what_the_talker_sent():
    messages = [m.message.data for m in iter_decoded(FIXTURES / "talker", ["/topic"],
                                                     backend="rosbags")]
    assert messages == [f"Hello, world! {k}" for k in range(10)]


def test_types_this_install_lacks_decode_from_the_schemas_the_bag_carries():
    arrays = [m.message for m in iter_decoded(FIXTURES / "cdr_test", ["/array_topic"],
                                              backend="rosbags")]
    assert len(arrays) == 4
    assert arrays[0].bool_values.tolist() == [True, False, True]
    basic = [m.message for m in iter_decoded(FIXTURES / "cdr_test", ["/test_topic"],
                                             backend="rosbags")]
    assert len(basic) == 3 and basic[0].__msgtype__ == "test_msgs/msg/BasicTypes"


def test_foxy_era_infinite_durations_read_as_rosbag2_reads_them():
    # Fast DDS of that time wrote {2147483647, 4294967295}; rosbag2's qos.cpp reads it as
    # RMW_DURATION_INFINITE, and so does pm_bag.
    profile = bag_info(FIXTURES / "talker")["topics"]["/topic"]["offered_qos_profiles"][0]
    assert profile["deadline"] == profile["lifespan"] == INFINITE
    assert profile["liveliness_lease_duration"] == INFINITE
    assert profile["liveliness"] == "automatic" and profile["reliability"] == "reliable"
    rosout = bag_info(FIXTURES / "talker")["topics"]["/rosout"]["offered_qos_profiles"][0]
    assert rosout["lifespan"] == {"sec": 10, "nsec": 0}  # a real duration stays
    for foxy in ({"sec": 2147483647, "nsec": 4294967295}, {"sec": 2147483647,
                                                           "nsec": 2147483647},
                 INFINITE_DURATION_NS):
        assert QosProfile.from_any({"deadline": foxy}).deadline_ns == INFINITE_DURATION_NS


def test_the_analysis_refuses_a_bag_that_is_no_trial_naming_what_it_lacks(tmp_path, capsys):
    with pytest.raises(BagAnalysisError, match="not a pm-ilc trial bag"):
        load_trial(FIXTURES / "talker")
    code, _out, err = run_cli(capsys, FIXTURES / "cdr_test", "--out", tmp_path)
    assert code == 2
    assert "/array_topic (test_msgs/msg/Arrays, 4)" in err and "/controller_state" in err


def _rclpy_like(**overrides):
    """Return an object pm_bag reads as it reads an rclpy QoSProfile (by attribute)."""
    zero = SimpleNamespace(nanoseconds=0)
    fields = dict(history=1, depth=10, reliability=1, durability=2, deadline=zero,
                  lifespan=zero, liveliness=0, liveliness_lease_duration=zero,
                  avoid_ros_namespace_conventions=False)
    fields.update(overrides)
    return SimpleNamespace(**fields)


def test_a_default_publisher_profile_is_stored_as_rmw_reports_it_offered():
    # rclpy's defaults: liveliness SYSTEM_DEFAULT (0), durations unspecified (0)
    stored = QosProfile.from_any(_rclpy_like()).to_rosbag2_dict()
    assert stored == {"history": "keep_last", "depth": 10, "reliability": "reliable",
                      "durability": "volatile", "deadline": INFINITE, "lifespan": INFINITE,
                      "liveliness": "automatic", "liveliness_lease_duration": INFINITE,
                      "avoid_ros_namespace_conventions": False}


def test_an_offered_lease_is_recorded_and_an_endpoint_info_is_read_for_its_profile():
    lease = SimpleNamespace(nanoseconds=1_500_000_000)
    profile = _rclpy_like(liveliness=1, liveliness_lease_duration=lease)
    endpoint = SimpleNamespace(node_name="pm_reference", qos_profile=profile)
    stored = QosProfile.from_any(endpoint).to_rosbag2_dict()
    assert stored["liveliness"] == "automatic"
    assert stored["liveliness_lease_duration"] == {"sec": 1, "nsec": 500_000_000}


def test_a_profile_read_from_a_bag_is_kept_as_written(tmp_path):
    written = {"history": "keep_last", "depth": 1, "reliability": "reliable",
               "durability": "transient_local", "deadline": {"sec": 0, "nsec": 0},
               "lifespan": {"sec": 0, "nsec": 0}, "liveliness": "system_default",
               "liveliness_lease_duration": {"sec": 0, "nsec": 0},
               "avoid_ros_namespace_conventions": False}
    with Rosbag2Writer(tmp_path / "copy") as writer:
        writer.add_topic("/x", "std_msgs/msg/String", [written])
    meta = yaml.safe_load((tmp_path / "copy" / "metadata.yaml").read_text())
    topic = meta["rosbag2_bagfile_information"]["topics_with_message_count"][0]
    assert topic["topic_metadata"]["offered_qos_profiles"] == [written]
    assert bag_info(tmp_path / "copy")["topics"]["/x"]["offered_qos_profiles"] == [written]


def test_a_recorded_profile_is_replayed_with_the_contract_s_nearest_qos():
    """pm_replay's QoS: the policies the contract names are kept, the others fall back."""
    from pm_bag.qos import replay_spec
    from pm_description.interface import QosSpec

    # what ``ros2 bag record`` stored for the latched /rosout: history 'unknown', depth 0
    (rosout,) = bag_info(FIXTURES / "talker")["topics"]["/rosout"]["offered_qos_profiles"]
    assert replay_spec([rosout]) == (
        QosSpec("reliable", "transient_local", "keep_last", 10),
        "history 'unknown' -> keep_last; depth 0 -> 10")
    latched = {"reliability": "reliable", "durability": "transient_local",
               "history": "keep_last", "depth": 1}
    assert replay_spec([latched]) == (QosSpec("reliable", "transient_local", "keep_last", 1), "")
    spec, note = replay_spec([{"reliability": "best_available", "durability": "volatile",
                               "history": "system_default", "depth": 0}])
    assert spec == QosSpec()
    assert note == ("reliability 'best_available' -> reliable; history 'system_default' -> "
                    "keep_last; depth 0 -> 10")
    assert replay_spec([]) == (QosSpec(), "no recorded QoS: reliable, volatile, keep_last 10")


def test_a_contract_topic_recorded_without_history_is_replayed_with_the_contract_s_depth():
    """A publisher's history and depth are not discovered: the loop's topics keep 10 s."""
    from pm_bag.qos import contract_qos, replay_spec
    from pm_description import interface as api

    assert contract_qos("/example/joint_states") == api.STATE.qos
    assert contract_qos("/joint_states") == api.STATE.qos
    assert contract_qos("/example/pm_sim/true_joint_states") == api.TRUE_STATE.qos
    assert contract_qos("/example/reference_trajectory") == api.REFERENCE_TRAJECTORY.qos
    assert contract_qos("/example/xjoint_states") is None
    assert contract_qos("/rosout") is None
    offered = {"reliability": "reliable", "durability": "volatile", "history": "unknown",
               "depth": 0}
    spec, note = replay_spec([offered], contract_qos("/example/joint_states"))
    assert (spec.history, spec.depth) == ("keep_last", api.LOOP_HISTORY_DEPTH)
    assert note == f"history 'unknown' -> keep_last; depth 0 -> {api.LOOP_HISTORY_DEPTH}"
    latched = {**offered, "durability": "transient_local"}
    spec, _ = replay_spec([latched], contract_qos("/t/reference_trajectory"))
    assert (spec.durability, spec.depth) == ("transient_local", 1)
    # a depth the bag knows is the bag's
    assert replay_spec([{**offered, "history": "keep_last", "depth": 7}],
                       api.STATE.qos)[0].depth == 7
