"""pm_bag without rclpy: bags that mcap, rosbags and (by format) Jazzy's ros2 bag read.

Messages are serialised with rosbags' Jazzy type store (CDR bytes, as a raw
subscription hands them over); the bags are read back with mcap's reader, with
rosbags' rosbag2 Reader, and after truncation or SIGKILL with the streaming
path and recover().  The modules of the split are tested on their own too:
metadata.yaml and QoS round trips, schema texts, the command line.  Decoding
with rclpy is tests/ros/test_rosbag2_mcap.py.
"""

from __future__ import annotations

import ast
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

import pm_bag
from pm_bag import (
    BAG_METADATA_VERSION,
    BagClosedError,
    QosProfile,
    Rosbag2Writer,
    UnknownTopicError,
    bag_info,
    cli,
    iter_decoded,
    message_definition,
    msg_dependencies,
    read_bag,
    read_metadata_yaml,
    recover,
    schema,
)
from pm_bag.metadata import TopicRecord, bag_metadata, stored_bag_metadata, write_metadata_yaml
from pm_bag.qos import INFINITE_DURATION_NS, parse_qos_yaml, qos_profiles, qos_yaml
from support.reference_bag import (SCENARIO_YAML, T0, load_metadata_yaml, topics_with,
                                   write_reference_bag)

PACKAGE_DIR = Path(pm_bag.__file__).parent
#: The modules of pm_bag that may import rclpy (tests/pure/test_packaging.py: ROS_MODULES).
ROS_MODULES = {"rclpy_decode", "recorder_node", "replay_node"}
STORE = get_typestore(Stores.ROS2_JAZZY)


def new(type_name: str, **fields: Any) -> Any:
    """Return a rosbags message of ``type_name`` with the given fields."""
    return STORE.types[type_name](**fields)


def serialize_message(msg: Any) -> bytes:
    """Return the CDR bytes of a rosbags message (the rclpy function's counterpart)."""
    return bytes(STORE.serialize_cdr(msg, msg.__msgtype__))


def header(frame_id: str, sec: int = 0, nanosec: int = 0) -> Any:
    return new("std_msgs/msg/Header", frame_id=frame_id,
               stamp=new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec))


def joint_state(k: int) -> Any:
    return new("sensor_msgs/msg/JointState",
               header=header("base", 1_700_000_000 + k // 1000, (k % 1000) * 1_000_000),
               name=["pm_joint"], position=np.array([0.001 * k]), velocity=np.array([0.5]),
               effort=np.array([float(k)]))


def diagnostics(k: int) -> Any:
    status = new("diagnostic_msgs/msg/DiagnosticStatus", level=1, name="ilc",  # WARN
                 message=f"trial {k}", hardware_id="pm0",
                 values=[new("diagnostic_msgs/msg/KeyValue", key="barrier_margin",
                             value=f"{0.1 * k:.3f}")])
    return new("diagnostic_msgs/msg/DiagnosticArray", header=header("rig"), status=[status])


def multi_array(k: int) -> Any:
    layout = new("std_msgs/msg/MultiArrayLayout", data_offset=0,
                 dim=[new("std_msgs/msg/MultiArrayDimension", label="theta", size=3, stride=3)])
    return new("std_msgs/msg/Float64MultiArray", layout=layout,
               data=np.array([float(k), 2.0 * k, -1.0]))


def wrench(k: int) -> Any:
    vector = "geometry_msgs/msg/Vector3"
    return new("geometry_msgs/msg/WrenchStamped", header=header("load"),
               wrench=new("geometry_msgs/msg/Wrench",
                          force=new(vector, x=0.0, y=0.0, z=10.0 + k),
                          torque=new(vector, x=-0.25 * k, y=0.0, z=0.0)))


TOPICS = topics_with({"/joint_states": joint_state, "/diagnostics": diagnostics,
                     "/ilc/theta": multi_array, "/load/wrench": wrench})


@pytest.fixture
def reference_bag(tmp_path: Path):
    folder = tmp_path / "bags" / "trial_001"
    written = write_reference_bag(folder, TOPICS, serialize_message)
    return folder, written


# ------------------------------------------------------------------------------------
# metadata.yaml
# ------------------------------------------------------------------------------------

def test_metadata_yaml_has_jazzy_structure_and_true_values(reference_bag):
    folder, written = reference_bag
    meta = load_metadata_yaml(folder)
    all_times = [t for msgs in written.values() for t, _ in msgs]

    assert list(meta) == ["version", "storage_identifier", "duration", "starting_time",
                          "message_count", "topics_with_message_count", "compression_format",
                          "compression_mode", "relative_file_paths", "files", "custom_data",
                          "ros_distro"]
    assert meta["version"] == BAG_METADATA_VERSION == 9
    assert meta["storage_identifier"] == "mcap"
    assert meta["ros_distro"] == "jazzy"
    assert meta["compression_format"] == "" and meta["compression_mode"] == ""
    assert meta["custom_data"] is None
    assert meta["message_count"] == sum(len(m) for m in written.values()) == 397
    assert meta["starting_time"] == {"nanoseconds_since_epoch": min(all_times)}
    assert meta["duration"] == {"nanoseconds": max(all_times) - min(all_times)}
    assert meta["relative_file_paths"] == ["trial_001_0.mcap"]
    assert meta["files"] == [{"path": "trial_001_0.mcap",
                              "starting_time": {"nanoseconds_since_epoch": min(all_times)},
                              "duration": {"nanoseconds": max(all_times) - min(all_times)},
                              "message_count": 397}]
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert {name: t["message_count"] for name, t in topics.items()} == {
        name: len(msgs) for name, msgs in written.items()}
    for name, (type_name, *_rest) in TOPICS.items():
        tm = topics[name]["topic_metadata"]
        assert tm["type"] == type_name
        assert tm["serialization_format"] == "cdr"
        assert tm["type_description_hash"].startswith("RIHS01_")
        assert len(tm["type_description_hash"]) == len("RIHS01_") + 64
        # Version 9: a YAML sequence of profiles with policy *names*.
        assert isinstance(tm["offered_qos_profiles"], list)
    joint_qos = topics["/joint_states"]["topic_metadata"]["offered_qos_profiles"]
    assert joint_qos == [{
        "history": "keep_last", "depth": 0, "reliability": "best_effort",
        "durability": "volatile", "deadline": {"sec": 0, "nsec": 0},
        "lifespan": {"sec": 9223372036, "nsec": 854775807}, "liveliness": "automatic",
        "liveliness_lease_duration": {"sec": 9223372036, "nsec": 854775807},
        "avoid_ros_namespace_conventions": False}]
    diag_qos = topics["/diagnostics"]["topic_metadata"]["offered_qos_profiles"]
    assert diag_qos[0]["durability"] == "transient_local" and diag_qos[0]["depth"] == 1


def test_type_description_hash_is_the_installed_one(reference_bag):
    folder, _ = reference_bag
    import json
    share = Path(sys.prefix) / "share" / "sensor_msgs" / "msg" / "JointState.json"
    expected = next(h["hash_string"] for h in json.loads(share.read_text())["type_hashes"]
                    if h["type_name"] == "sensor_msgs/msg/JointState")
    meta = load_metadata_yaml(folder)
    joint = next(t for t in meta["topics_with_message_count"]
                 if t["topic_metadata"]["name"] == "/joint_states")
    assert joint["topic_metadata"]["type_description_hash"] == expected


# ------------------------------------------------------------------------------------
# MCAP structure, read with mcap
# ------------------------------------------------------------------------------------

def test_mcap_profile_schemas_channels_and_metadata(reference_bag):
    folder, written = reference_bag
    with open(folder / "trial_001_0.mcap", "rb") as handle:
        reader = make_reader(handle)
        header = reader.get_header()
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2"
    assert header.library.startswith("pm_bag/")
    assert summary.statistics.message_count == 397
    assert summary.statistics.chunk_count >= 1
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {type_name for type_name, *_ in TOPICS.values()}
    channels = {c.topic: c for c in summary.channels.values()}
    for topic, (type_name, *_rest) in TOPICS.items():
        channel = channels[topic]
        assert channel.message_encoding == "cdr"
        assert summary.schemas[channel.schema_id].name == type_name
        assert summary.schemas[channel.schema_id].encoding == "ros2msg"
        assert summary.statistics.channel_message_counts[channel.id] == len(written[topic])
        profiles = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert isinstance(channel.metadata["offered_qos_profiles"], str)
        assert isinstance(profiles, list) and len(profiles) == 1
        assert set(profiles[0]) == {"history", "depth", "reliability", "durability", "deadline",
                                    "lifespan", "liveliness", "liveliness_lease_duration",
                                    "avoid_ros_namespace_conventions"}
        assert profiles[0]["liveliness"] == "automatic"
        assert channel.metadata["topic_type_hash"].startswith("RIHS01_")
    assert yaml.safe_load(channels["/joint_states"].metadata["offered_qos_profiles"])[0][
        "reliability"] == "best_effort"
    assert metadata["scenario"] == {"yaml": SCENARIO_YAML, "name": "paper_case1"}
    stored = yaml.safe_load(metadata["rosbag2"]["serialized_metadata"])
    assert stored == load_metadata_yaml(folder)


def test_schema_text_is_rosbag2_concatenation_and_parses_in_rosbags():
    encoding, text = message_definition("diagnostic_msgs/msg/DiagnosticArray")
    assert encoding == "ros2msg"
    share = Path(sys.prefix) / "share"
    assert text.startswith((share / "diagnostic_msgs/msg/DiagnosticArray.msg").read_text())
    headers = [line for line in text.splitlines() if line.startswith("MSG: ")]
    # Depth first, each file's dependencies sorted, each dependency once.
    assert headers == ["MSG: diagnostic_msgs/DiagnosticStatus", "MSG: diagnostic_msgs/KeyValue",
                       "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    separator = "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n"
    assert separator in text
    assert text.count("=" * 80) == 4

    types = get_types_from_msg(text, "diagnostic_msgs/msg/DiagnosticArray")
    assert {"diagnostic_msgs/msg/DiagnosticArray", "diagnostic_msgs/msg/DiagnosticStatus",
            "diagnostic_msgs/msg/KeyValue", "std_msgs/msg/Header",
            "builtin_interfaces/msg/Time"} <= set(types)

    _, joint_text = message_definition("sensor_msgs/msg/JointState")
    joint_types = get_types_from_msg(joint_text, "sensor_msgs/msg/JointState")
    fields = [name for name, _ in joint_types["sensor_msgs/msg/JointState"][1]]
    assert fields == ["header", "name", "position", "velocity", "effort"]


def test_msg_dependency_parser_handles_comments_constants_arrays_bounds_and_short_names():
    text = textwrap.dedent("""\
        # A comment mentioning geometry_msgs/Point and Foo bar
        uint8 MODE_A=1  # constant
        string NAME="a # not a comment"
        Header header
        float64[] samples
        float32[3] fixed
        string<=10 label
        string<=8[<=4] labels
        wstring wide
        Gain[<=5] gains   # same package, bounded array
        geometry_msgs/Vector3[] axes
          builtin_interfaces/Duration   period

        """)
    assert msg_dependencies(text, "pm_msgs") == {
        "std_msgs/Header", "pm_msgs/Gain", "geometry_msgs/Vector3",
        "builtin_interfaces/Duration"}


@pytest.fixture
def synthetic_interfaces(tmp_path, monkeypatch):
    """Install package zz_msgs in a prefix found through AMENT_PREFIX_PATH (no ament index)."""
    msg_dir = tmp_path / "prefix" / "share" / "zz_msgs" / "msg"
    msg_dir.mkdir(parents=True)
    files = {
        "Root": "# root\nzz_msgs/Zeta z\nMid m\nEcho[] e\nBravo b\nstd_msgs/Header header\n"
                "Alpha[<=3] a\nDelta d\n",
        "Mid": "Alpha a\nCharlie c\n",
        "Alpha": "int32 x\n",
        "Bravo": "Alpha a\n",
        "Charlie": "float64 y\n",
        "Delta": "string s\n",
        "Echo": "uint8 E=1\n",
        "Zeta": "bool flag\n",
    }
    for name, text in files.items():
        (msg_dir / f"{name}.msg").write_text(text)
    (msg_dir / "OnlyIdl.idl").write_text(
        '#include "zz_msgs/msg/Alpha.idl"\nmodule zz_msgs { module msg {\n'
        "struct OnlyIdl { zz_msgs::msg::Alpha a; }; }; };\n")
    (msg_dir / "Alpha.idl").write_text(
        "module zz_msgs { module msg { struct Alpha { int32 x; }; }; };\n")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "prefix"))
    schema.clear_caches()
    yield files
    schema.clear_caches()


def test_dependencies_are_emitted_depth_first_sorted_once(synthetic_interfaces):
    files = synthetic_interfaces
    share = Path(sys.prefix) / "share"
    header = (share / "std_msgs/msg/Header.msg").read_text()
    time_ = (share / "builtin_interfaces/msg/Time.msg").read_text()

    def section(name: str, text: str) -> str:
        return "\n" + "=" * 80 + "\nMSG: " + name + "\n" + text

    # Sorted: "std_msgs/..." < "zz_msgs/..."; Header's own dependency follows it at once.
    expected = (files["Root"]
                + section("std_msgs/Header", header)
                + section("builtin_interfaces/Time", time_)
                + section("zz_msgs/Alpha", files["Alpha"])
                + section("zz_msgs/Bravo", files["Bravo"])
                + section("zz_msgs/Delta", files["Delta"])
                + section("zz_msgs/Echo", files["Echo"])
                + section("zz_msgs/Mid", files["Mid"])
                + section("zz_msgs/Charlie", files["Charlie"])
                + section("zz_msgs/Zeta", files["Zeta"]))
    assert message_definition("zz_msgs/msg/Root") == ("ros2msg", expected)
    assert "zz_msgs/msg/Root" in get_types_from_msg(expected, "zz_msgs/msg/Root")

    encoding, idl_text = message_definition("zz_msgs/msg/OnlyIdl")
    assert encoding == "ros2idl"
    assert idl_text.startswith("=" * 80 + "\nIDL: zz_msgs/msg/OnlyIdl\n#include")
    assert "\n" + "=" * 80 + "\nIDL: zz_msgs/msg/Alpha\nmodule zz_msgs" in idl_text


def test_missing_message_definition_is_a_clear_error(tmp_path):
    with Rosbag2Writer(tmp_path / "bag", close_at_exit=False) as writer:
        with pytest.raises(LookupError, match="no_such_pkg/msg/Nothing"):
            writer.add_topic("/x", "no_such_pkg/msg/Nothing")
        with pytest.raises(ValueError, match="pkg/msg/Type.*'JointState'"):
            writer.add_topic("/x", "JointState")
        # An explicit definition needs no installed files.
        writer.add_topic("/x", "no_such_pkg/msg/Nothing", message_definition_text="int32 a\n",
                         type_hash="")


# ------------------------------------------------------------------------------------
# rosbags reads the bag and decodes every message
# ------------------------------------------------------------------------------------

def test_rosbags_reader_agrees_with_metadata_and_decodes(reference_bag):
    folder, written = reference_bag
    meta = load_metadata_yaml(folder)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(folder) as reader:
        assert reader.message_count == meta["message_count"]
        assert reader.start_time == meta["starting_time"]["nanoseconds_since_epoch"]
        # rosbags reports the end as exclusive: last log time + 1.
        assert reader.end_time == reader.start_time + meta["duration"]["nanoseconds"] + 1
        by_topic = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in by_topic.items()} == {
            t: spec[0] for t, spec in TOPICS.items()}
        assert {t: c.msgcount for t, c in by_topic.items()} == {
            t: len(m) for t, m in written.items()}
        assert by_topic["/joint_states"].digest.startswith("RIHS01_")
        qos = by_topic["/diagnostics"].ext.offered_qos_profiles[0]
        assert qos.durability.name == "TRANSIENT_LOCAL" and qos.depth == 1
        assert all(c.msgdef.data for c in reader.connections)  # schema found in the mcap

        seen: dict[str, list] = {t: [] for t in TOPICS}
        for connection, timestamp, raw in reader.messages():
            seen[connection.topic].append((timestamp, bytes(raw)))
            message = typestore.deserialize_cdr(raw, connection.msgtype)
            if connection.topic == "/joint_states":
                k = len(seen["/joint_states"]) - 1
                assert message.position[0] == pytest.approx(0.001 * k)
                assert message.effort[0] == float(k)
                assert message.header.frame_id == "base"
            elif connection.topic == "/diagnostics":
                assert message.status[0].values[0].key == "barrier_margin"
            elif connection.topic == "/load/wrench":
                k = len(seen["/load/wrench"]) - 1
                assert message.wrench.force.z == 10.0 + k
    assert seen == written


def test_decoding_with_a_decoder_object_prepares_each_type_once(reference_bag):
    folder, written = reference_bag

    class Recording:
        def __init__(self) -> None:
            self.prepared: list[tuple[str, str]] = []

        def prepare(self, type_name, schema_record):
            self.prepared.append((type_name, schema_record.name))

        def decode(self, data, type_name):
            return (type_name, bytes(data))

    decoder = Recording()
    decoded = list(iter_decoded(folder, ["/ilc/theta", "/load/wrench"], backend=decoder))
    assert sorted(decoder.prepared) == [
        ("geometry_msgs/msg/WrenchStamped", "geometry_msgs/msg/WrenchStamped"),
        ("std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float64MultiArray")]
    theta = [m.message for m in decoded if m.topic == "/ilc/theta"]
    assert theta == [("std_msgs/msg/Float64MultiArray", data)
                     for _t, data in written["/ilc/theta"]]
    rosbags_decoded = list(iter_decoded(folder, ["/diagnostics"]))  # rosbags is the default
    assert rosbags_decoded[3].message.status[0].message == "trial 3"
    assert pm_bag.deserialize_cdr(written["/load/wrench"][7][1],
                                  "geometry_msgs/msg/WrenchStamped").wrench.force.z == 17.0
    with pytest.raises(ValueError, match="pm_bag.rclpy_decode"):
        pm_bag.deserialize_cdr(written["/load/wrench"][7][1], "geometry_msgs/msg/WrenchStamped",
                               backend="rclpy")
    with pytest.raises(ValueError, match="'pickle'"):
        next(iter_decoded(folder, backend="pickle"))


def _pure_modules() -> list[Path]:
    return sorted(p for p in PACKAGE_DIR.glob("*.py") if p.stem not in ROS_MODULES)


def test_pure_modules_import_no_rclpy_not_even_inside_a_function():
    pure = _pure_modules()
    assert {p.stem for p in pure} >= {"__init__", "qos", "schema", "metadata", "writer", "reader",
                                      "recovery", "decode", "cli"}
    for path in pure:
        imported = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                imported.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
        ros = {m for m in imported if m == "rclpy" or m.startswith("rosidl")
               or m.endswith(("_msgs", "_srvs", "_interfaces"))}
        assert not ros, f"{path.name} imports {sorted(ros)}"


def test_module_imports_no_rclpy():
    names = ["pm_bag" if p.stem == "__init__" else f"pm_bag.{p.stem}" for p in _pure_modules()]
    assert "pm_bag.__main__" in names  # importing it must not run the command line
    code = ("import importlib, sys\n"
            f"for name in {names!r}: importlib.import_module(name)\n"
            "assert 'rclpy' not in sys.modules, 'rclpy imported'; print('ok')")
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_DIR.parent))
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


# ------------------------------------------------------------------------------------
# Truncation, SIGKILL, recover()
# ------------------------------------------------------------------------------------

def messages_in_complete_chunks(mcap_path: Path, cut: int) -> list[tuple[int, bytes]]:
    """(log_time, data) of messages in chunks that end at or before byte ``cut``."""
    with open(mcap_path, "rb") as handle:
        summary = make_reader(handle).get_summary()
        found = []
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if index.chunk_start_offset + index.chunk_length > cut:
                break
            handle.seek(index.chunk_start_offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(handle))
            found += [(r.log_time, r.data) for r in breakup_chunk(chunk)
                      if isinstance(r, Message)]
    return found


def test_truncated_file_reads_up_to_last_full_chunk_and_recovers(tmp_path):
    folder = tmp_path / "trial_cut"
    written = write_reference_bag(folder, TOPICS, serialize_message, chunk_size=8 * 1024)
    mcap_path = folder / "trial_cut_0.mcap"
    size = mcap_path.stat().st_size
    cut = int(size * 0.6)
    expected = messages_in_complete_chunks(mcap_path, cut)
    total = sum(len(m) for m in written.values())
    assert 0 < len(expected) < total
    with open(mcap_path, "r+b") as handle:
        handle.truncate(cut)
    (folder / "metadata.yaml").unlink()

    info = bag_info(folder)
    assert info["complete"] is False
    assert info["message_count"] == len(expected)
    assert info["error"]
    assert info["metadata"]["scenario"]["yaml"] == SCENARIO_YAML
    streamed = list(read_bag(folder, log_time_order=False))
    assert [(m.log_time_ns, m.data) for m in streamed] == expected

    report = recover(folder)
    assert report.rewritten is True
    assert report.message_count == len(expected)
    assert report.damaged_copy == folder / "trial_cut_0.mcap.damaged"
    assert report.damaged_copy.stat().st_size == cut
    assert 0 < report.unread_bytes < cut
    assert report.error  # stopped on the truncated record

    meta = load_metadata_yaml(folder)
    assert meta["message_count"] == len(expected)
    times = [t for t, _ in expected]
    assert meta["starting_time"]["nanoseconds_since_epoch"] == min(times)
    assert meta["duration"]["nanoseconds"] == max(times) - min(times)
    assert {t["topic_metadata"]["type"] for t in meta["topics_with_message_count"]} == {
        spec[0] for spec in TOPICS.values()}
    joint = next(t for t in meta["topics_with_message_count"]
                 if t["topic_metadata"]["name"] == "/joint_states")
    assert joint["topic_metadata"]["offered_qos_profiles"][0]["reliability"] == "best_effort"

    with Reader(folder) as reader:
        assert reader.message_count == len(expected)
        got = [(t, bytes(raw)) for _c, t, raw in reader.messages()]
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert sorted(got) == sorted(expected)
    assert sum(counts.values()) == len(expected)
    assert bag_info(folder)["metadata"]["scenario"]["yaml"] == SCENARIO_YAML

    # A second recover() sees a complete file and only rebuilds metadata.yaml.
    (folder / "metadata.yaml").unlink()
    again = recover(folder)
    assert again.rewritten is False and again.message_count == len(expected)
    assert load_metadata_yaml(folder) == meta


def test_truncated_chunk_without_crc_yields_no_partial_message(tmp_path):
    """A chunk cut inside its last message is dropped whole even when it has no CRC."""
    folder = tmp_path / "trial_nocrc"
    write_reference_bag(folder, TOPICS, serialize_message,
                        storage_config={"chunkSize": 8 * 1024, "noChunkCRC": True})
    mcap_path = folder / "trial_nocrc_0.mcap"
    with open(mcap_path, "rb") as handle:
        chunks = sorted(make_reader(handle).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    victim = chunks[len(chunks) // 2]
    cut = victim.chunk_start_offset + victim.chunk_length - 5  # inside the last message's data
    expected = messages_in_complete_chunks(mcap_path, cut)
    with open(mcap_path, "r+b") as handle:
        handle.truncate(cut)
    got = [(m.log_time_ns, m.data) for m in read_bag(folder, log_time_order=False)]
    assert got == expected
    assert recover(folder).message_count == len(expected)


CHILD = textwrap.dedent("""\
    import sys, time
    from pathlib import Path
    from pm_bag import Rosbag2Writer
    writer = Rosbag2Writer(Path(sys.argv[1]), chunk_size=4096)
    writer.add_topic("/counter", "std_msgs/msg/UInt32")
    writer.add_metadata("scenario", {"yaml": "name: killed\\n"})
    count = int(sys.argv[2])
    for k in range(count):
        # CDR: 4-byte encapsulation header + little-endian uint32.
        writer.write("/counter", b"\\x00\\x01\\x00\\x00" + k.to_bytes(4, "little"),
                     1_000_000_000 + k * 1_000)
    print("written", count, flush=True)
    time.sleep(60)
    """)


def test_sigkilled_writer_leaves_a_recoverable_bag(tmp_path):
    folder = tmp_path / "trial_killed"
    count = 2000
    env = dict(os.environ, PYTHONPATH=str(Path(pm_bag.__file__).parents[1]))
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(folder), str(count)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = child.stdout.readline()
        assert line.split() == ["written", str(count)], child.stderr.read()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL
    assert not (folder / "metadata.yaml").exists()  # atexit did not run
    assert bag_info(folder)["complete"] is False

    report = recover(folder)
    record_size = 9 + 22 + 8  # opcode+length, message fields, data
    per_chunk = math.ceil(4096 / record_size) + 1
    assert count - per_chunk <= report.message_count < count
    meta = load_metadata_yaml(folder)
    assert meta["message_count"] == report.message_count
    assert meta["topics_with_message_count"][0]["topic_metadata"]["type"] == "std_msgs/msg/UInt32"
    with Reader(folder) as reader:
        typestore = get_typestore(Stores.ROS2_JAZZY)
        values = [typestore.deserialize_cdr(raw, c.msgtype).data for c, _t, raw in
                  reader.messages()]
    assert values == list(range(report.message_count))  # exactly the first messages
    assert bag_info(folder)["metadata"]["scenario"] == {"yaml": "name: killed\n"}


# ------------------------------------------------------------------------------------
# Writer contract: folders, closing, errors, QoS forms, signals
# ------------------------------------------------------------------------------------

def test_refuses_a_folder_holding_a_bag_but_accepts_other_files(tmp_path):
    for existing in ("metadata.yaml", "occupied_0.mcap"):
        occupied = tmp_path / "occupied"
        occupied.mkdir(exist_ok=True)
        (occupied / existing).write_text("keep me")
        with pytest.raises(FileExistsError, match=f"occupied.*already holds a bag.*{existing}"):
            Rosbag2Writer(occupied)
        assert sorted(p.name for p in occupied.iterdir()) == [existing]
        (occupied / existing).unlink()
    shared = tmp_path / "trial"
    shared.mkdir()
    (shared / "params.yaml").write_text("a: 1\n")
    with Rosbag2Writer(shared) as writer:
        writer.add_topic("/x", "std_msgs/msg/String")
    assert sorted(p.name for p in shared.iterdir()) == ["metadata.yaml", "params.yaml",
                                                        "trial_0.mcap"]
    assert (shared / "params.yaml").read_text() == "a: 1\n"
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    with pytest.raises(FileExistsError, match="a_file"):
        Rosbag2Writer(a_file)
    empty = tmp_path / "empty"
    empty.mkdir()
    with Rosbag2Writer(empty):
        pass
    assert (empty / "empty_0.mcap").is_file() and (empty / "metadata.yaml").is_file()


def test_close_is_idempotent_and_writes_after_close_fail(tmp_path):
    folder = tmp_path / "twice"
    writer = Rosbag2Writer(folder)
    writer.add_topic("/j", "sensor_msgs/msg/JointState")
    writer.write("/j", serialize_message(joint_state(1)), T0)
    assert writer.close() is True
    first = (folder / "metadata.yaml").read_text()
    mcap_bytes = (folder / "twice_0.mcap").read_bytes()
    assert writer.close() is True
    assert writer.closed
    assert (folder / "metadata.yaml").read_text() == first
    assert (folder / "twice_0.mcap").read_bytes() == mcap_bytes
    assert not (folder / "metadata.yaml.tmp").exists()
    with pytest.raises(BagClosedError, match="twice"):
        writer.write("/j", b"\x00\x01\x00\x00", T0 + 1)
    with pytest.raises(BagClosedError):
        writer.add_topic("/k", "sensor_msgs/msg/JointState")
    assert load_metadata_yaml(folder)["message_count"] == 1


def test_empty_bag_is_valid(tmp_path):
    folder = tmp_path / "empty_bag"
    with Rosbag2Writer(folder) as writer:
        writer.add_topic("/j", "sensor_msgs/msg/JointState")
    meta = load_metadata_yaml(folder)
    assert meta["message_count"] == 0
    assert meta["starting_time"]["nanoseconds_since_epoch"] == 2**63 - 1  # as rosbag2
    assert meta["duration"]["nanoseconds"] == 0
    with Reader(folder) as reader:
        assert reader.message_count == 0
        assert [c.topic for c in reader.connections] == ["/j"]


def test_write_errors_name_the_offending_value(tmp_path):
    with Rosbag2Writer(tmp_path / "errors", close_at_exit=False) as writer:
        writer.add_topic("/j", "sensor_msgs/msg/JointState")
        with pytest.raises(UnknownTopicError, match="'/nope'.*known topics: \\['/j'\\]"):
            writer.write("/nope", b"", T0)
        with pytest.raises(ValueError, match="'/j' was already added"):
            writer.add_topic("/j", "sensor_msgs/msg/JointState")
        with pytest.raises(ValueError, match="absolute ROS name.*'joint_states'"):
            writer.add_topic("joint_states", "sensor_msgs/msg/JointState")
        with pytest.raises(ValueError, match="reliability 'sometimes'"):
            writer.add_topic("/k", "sensor_msgs/msg/JointState", {"reliability": "sometimes"})
        with pytest.raises(ValueError, match="unknown keys \\['priority'\\]"):
            writer.add_topic("/k", "sensor_msgs/msg/JointState", {"priority": 3})
        with pytest.raises(ValueError, match="durability integer 9"):
            writer.add_topic("/k", "sensor_msgs/msg/JointState", {"durability": 9})
        with pytest.raises(ValueError, match="reserved"):
            writer.add_metadata("rosbag2", {"a": "b"})
        with pytest.raises(TypeError, match="'trials': 30"):
            writer.add_metadata("scenario", {"trials": 30})
    with pytest.raises(ValueError, match="compression 'brotli'"):
        Rosbag2Writer(tmp_path / "bad_compression", compression="brotli")
    with pytest.raises(ValueError, match="storage_config keys \\['chunk'\\]"):
        Rosbag2Writer(tmp_path / "bad_config", storage_config={"chunk": 1})


def test_close_from_a_signal_handler_during_writes(tmp_path):
    """SIGALRM fires mid-stream; the handler's close() (deferred or immediate) finishes the bag."""
    folder = tmp_path / "signalled"
    writer = Rosbag2Writer(folder, chunk_size=4096)
    writer.add_topic("/j", "sensor_msgs/msg/JointState")
    data = serialize_message(joint_state(3))
    results: list[bool] = []
    previous = signal.signal(signal.SIGALRM, lambda *_: results.append(writer.close()))
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.2)
        written = 0
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                writer.write("/j", data, T0 + written)
            except BagClosedError:
                break
            written += 1
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert results, "the alarm never fired"
    assert writer.closed
    assert written > 0
    assert load_metadata_yaml(folder)["message_count"] == written
    with Reader(folder) as reader:
        assert reader.message_count == written
        assert len(list(reader.messages())) == written


def test_close_defers_when_reentered_inside_a_write(tmp_path):
    """A close() that interrupts this thread's own write is finished by that write."""
    folder = tmp_path / "reentrant"
    writer = Rosbag2Writer(folder)
    writer.add_topic("/j", "sensor_msgs/msg/JointState")
    data = serialize_message(joint_state(0))
    real_add_message = writer._mcap.add_message
    outcomes = []

    def interrupted_add_message(*args, **kwargs):
        real_add_message(*args, **kwargs)
        outcomes.append(writer.close())  # as a signal handler would, mid-write
        outcomes.append(writer.closed)

    writer._mcap.add_message = interrupted_add_message
    writer.write("/j", data, T0)
    assert outcomes == [False, False]  # deferred, not closed inside the write
    assert writer.closed  # ...but closed when the write returned
    assert load_metadata_yaml(folder)["message_count"] == 1
    with Reader(folder) as reader:
        assert reader.message_count == 1


def test_sigint_inside_a_write_closes_the_bag_after_that_write(tmp_path):
    """With install_signal_handlers, Ctrl-C mid-write cannot corrupt the chunk."""
    folder = tmp_path / "ctrl_c"
    writer = Rosbag2Writer(folder)
    writer.add_topic("/j", "sensor_msgs/msg/JointState")
    data = serialize_message(joint_state(0))
    writer.write("/j", data, T0)
    real_add_message = writer._mcap.add_message
    handled_inside = []

    def add_message_hit_by_sigint(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)  # the Python handler runs at the next bytecode
        handled_inside.append(writer._close_requested)
        real_add_message(*args, **kwargs)

    # Python's own SIGINT handler as the one to pass the signal on to (a process started
    # as a background job inherits SIGINT ignored, and then nothing would raise).
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    previous = signal.getsignal(signal.SIGINT)
    writer.install_signal_handlers([signal.SIGINT])
    try:
        writer._mcap.add_message = add_message_hit_by_sigint
        with pytest.raises(KeyboardInterrupt):
            writer.write("/j", data, T0 + 1)
        assert handled_inside == [True]  # deferred while inside the write
        assert signal.getsignal(signal.SIGINT) is previous  # restored, then passed on
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert writer.closed
    assert load_metadata_yaml(folder)["message_count"] == 2
    with Reader(folder) as reader:
        assert [t for _c, t, _raw in reader.messages()] == [T0, T0 + 1]


SIGTERM_CHILD = textwrap.dedent("""\
    import sys
    from pathlib import Path
    from pm_bag import Rosbag2Writer
    writer = Rosbag2Writer(Path(sys.argv[1]), chunk_size=4096)
    writer.install_signal_handlers()
    writer.add_topic("/counter", "std_msgs/msg/UInt32")
    k = 0
    while True:
        writer.write("/counter", b"\\x00\\x01\\x00\\x00" + (k % 2**32).to_bytes(4, "little"),
                     1_000_000_000 + k)
        k += 1
        if k == 5000:
            print("running", flush=True)
    """)


def test_sigterm_with_installed_handlers_leaves_a_complete_bag(tmp_path):
    folder = tmp_path / "trial_term"
    env = dict(os.environ, PYTHONPATH=str(Path(pm_bag.__file__).parents[1]))
    child = subprocess.Popen([sys.executable, "-c", SIGTERM_CHILD, str(folder)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "running", child.stderr.read()
        child.send_signal(signal.SIGTERM)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == -signal.SIGTERM  # the default action ran after closing
    meta = load_metadata_yaml(folder)
    info = bag_info(folder)
    assert info["complete"] is True
    assert meta["message_count"] == info["message_count"] >= 5000
    with Reader(folder) as reader:
        typestore = get_typestore(Stores.ROS2_JAZZY)
        values = [typestore.deserialize_cdr(raw, c.msgtype).data
                  for c, _t, raw in reader.messages()]
    assert values == list(range(meta["message_count"]))


def test_bad_write_arguments_are_refused_before_touching_the_chunk(tmp_path):
    import numpy as np

    folder = tmp_path / "args"
    with Rosbag2Writer(folder) as writer:
        writer.add_topic("/j", "sensor_msgs/msg/JointState")
        data = serialize_message(joint_state(0))
        writer.write("/j", data, T0)
        with pytest.raises(TypeError, match="log_time_ns must be an integer.*float 1.7e"):
            writer.write("/j", data, 1.7e18)
        with pytest.raises(ValueError, match="log_time_ns -5"):
            writer.write("/j", data, -5)
        with pytest.raises(ValueError, match="sequence 4294967296"):
            writer.write("/j", data, T0, sequence=2**32)
        with pytest.raises(TypeError, match="serialized_cdr must be bytes, got str"):
            writer.write("/j", "not bytes", T0)
        with pytest.raises(UnknownTopicError, match="channel id 7"):
            writer.write_channel(7, data, T0)
        writer.write("/j", bytearray(data), np.int64(T0 + 2), publish_time_ns=np.uint64(T0))
    with Reader(folder) as reader:
        assert [t for _c, t, _raw in reader.messages()] == [T0, T0 + 2]


# ------------------------------------------------------------------------------------
# The modules of the split on their own: metadata, QoS, schema, recovery, command line
# ------------------------------------------------------------------------------------

def test_metadata_yaml_round_trip_is_exact_and_atomic(tmp_path):
    profiles = (QosProfile(depth=1, durability="transient_local").to_rosbag2_dict(),)
    topics = [TopicRecord("/a", "std_msgs/msg/String", profiles, "RIHS01_" + "0" * 64),
              TopicRecord("/b", "std_msgs/msg/UInt32", (), "")]
    metadata = bag_metadata(topics, [3, 0], T0, T0 + 250, "trial_0.mcap", "jazzy",
                            {"pm_ilc.trial": "t1"})
    assert metadata["message_count"] == 3 and metadata["duration"] == {"nanoseconds": 250}
    write_metadata_yaml(tmp_path, metadata)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metadata.yaml"]  # no .tmp left
    assert read_metadata_yaml(tmp_path) == metadata
    text = (tmp_path / "metadata.yaml").read_text()
    assert text.startswith("rosbag2_bagfile_information:\n  version: 9\n")
    assert "\n  relative_file_paths:\n    - trial_0.mcap\n" in text  # yaml-cpp's indentation
    assert list(read_metadata_yaml(tmp_path)) == list(metadata)  # rosbag2's key order

    write_metadata_yaml(tmp_path, bag_metadata([], [], 0, 0, "trial_0.mcap", "jazzy", {}))
    empty = read_metadata_yaml(tmp_path)
    assert empty["starting_time"] == {"nanoseconds_since_epoch": 2**63 - 1}
    assert empty["custom_data"] is None and empty["topics_with_message_count"] == []

    stored = {"rosbag2": {"serialized_metadata": yaml.safe_dump(metadata)}}
    assert stored_bag_metadata(stored) == metadata
    assert stored_bag_metadata({}) == {}
    assert stored_bag_metadata({"rosbag2": {"serialized_metadata": "[unclosed"}}) == {}
    with pytest.raises(FileNotFoundError):
        read_metadata_yaml(tmp_path / "nowhere")
    (tmp_path / "metadata.yaml").write_text("other: 1\n")
    with pytest.raises(ValueError, match="rosbag2_bagfile_information"):
        read_metadata_yaml(tmp_path)


def test_qos_yaml_round_trip_keeps_every_policy():
    profiles = qos_profiles([
        {"history": "keep_all", "depth": 0, "reliability": 2, "durability": "TRANSIENT_LOCAL",
         "deadline": {"sec": 1, "nsec": 5}, "lifespan": 3_000_000_000,
         "liveliness": "manual_by_topic", "liveliness_lease_duration": {"sec": 0, "nsec": 7},
         "avoid_ros_namespace_conventions": True},
        QosProfile(),
    ])
    text = qos_yaml(profiles)
    assert isinstance(text, str) and text.startswith("- history: keep_all\n")
    assert not text.endswith("\n")
    parsed = parse_qos_yaml(text)
    assert parsed == [p.to_rosbag2_dict() for p in profiles]
    assert parsed[0] == {
        "history": "keep_all", "depth": 0, "reliability": "best_effort",
        "durability": "transient_local", "deadline": {"sec": 1, "nsec": 5},
        "lifespan": {"sec": 3, "nsec": 0}, "liveliness": "manual_by_topic",
        "liveliness_lease_duration": {"sec": 0, "nsec": 7},
        "avoid_ros_namespace_conventions": True}
    assert [QosProfile.from_any(p) for p in parsed] == list(profiles)
    assert profiles[1].deadline_ns == INFINITE_DURATION_NS
    assert qos_profiles(None) == (QosProfile(),)
    assert qos_yaml([]) == "" and parse_qos_yaml("") == []
    assert parse_qos_yaml("- reliability: sometimes") == []  # unreadable: no profiles
    with pytest.raises(TypeError, match="qos must be profiles"):
        qos_profiles("reliable")


def test_schema_text_of_a_type_with_dependencies(synthetic_interfaces):
    files = synthetic_interfaces
    separator = "\n" + "=" * 80 + "\nMSG: "
    # Mid uses Alpha and Charlie: both follow its own text, sorted, each with its header.
    assert message_definition("zz_msgs/msg/Mid") == (
        "ros2msg", files["Mid"] + separator + "zz_msgs/Alpha\n" + files["Alpha"]
        + separator + "zz_msgs/Charlie\n" + files["Charlie"])
    assert message_definition("zz_msgs/msg/Alpha") == ("ros2msg", files["Alpha"])
    assert schema.split_type_name("zz_msgs/Alpha") == ("zz_msgs", "msg", "Alpha")
    (Path(os.environ["AMENT_PREFIX_PATH"]) / "share/zz_msgs/msg/Charlie.msg").unlink()
    assert message_definition("zz_msgs/msg/Mid")[1].endswith(files["Charlie"])  # cached
    schema.clear_caches()
    with pytest.raises(pm_bag.MessageDefinitionNotFoundError, match="'zz_msgs/Charlie'"):
        message_definition("zz_msgs/msg/Mid")


def test_recover_of_a_file_cut_after_its_header_gives_an_empty_valid_bag(tmp_path):
    folder = tmp_path / "cut_early"
    with Rosbag2Writer(folder, close_at_exit=False) as writer:
        writer.add_topic("/j", "sensor_msgs/msg/JointState")
        writer.write("/j", serialize_message(joint_state(0)), T0)
    mcap_path = folder / "cut_early_0.mcap"
    with open(mcap_path, "rb") as handle:
        first_record = make_reader(handle).get_summary().chunk_indexes[0].chunk_start_offset
    with open(mcap_path, "r+b") as handle:
        handle.truncate(first_record + 3)  # header and the open-time metadata, a chunk begun
    (folder / "metadata.yaml").unlink()

    report = recover(folder, keep_damaged_copy=False)
    assert report.rewritten is True and report.damaged_copy is None
    assert report.message_count == 0 and report.error
    assert sorted(p.name for p in folder.iterdir()) == ["cut_early_0.mcap", "metadata.yaml"]
    meta = load_metadata_yaml(folder)
    assert meta["message_count"] == 0
    assert meta["starting_time"]["nanoseconds_since_epoch"] == 2**63 - 1
    info = bag_info(folder)
    assert info["complete"] is True and info["message_count"] == 0
    with Reader(folder) as reader:
        assert reader.message_count == 0


def test_command_line_info_and_recover(tmp_path, capsys):
    folder = tmp_path / "trial_001"
    written = write_reference_bag(folder, TOPICS, serialize_message, chunk_size=8 * 1024)
    assert cli.main(["info", str(folder)]) == 0
    info = yaml.safe_load(capsys.readouterr().out)
    assert info["complete"] is True and info["message_count"] == 397
    assert info["metadata"] == ["rosbag2", "scenario"]
    assert "offered_qos_profiles" not in info["topics"]["/joint_states"]
    assert info["topics"]["/joint_states"]["message_count"] == len(written["/joint_states"])

    with open(folder / "trial_001_0.mcap", "r+b") as handle:
        handle.truncate(handle.seek(0, os.SEEK_END) // 2)
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_DIR.parent))
    result = subprocess.run([sys.executable, "-m", "pm_bag", "recover", str(folder)], env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    count = bag_info(folder)["message_count"]
    assert 0 < count < 397
    assert lines[0] == f"{folder / 'trial_001_0.mcap'}: {count} messages (rewritten)"
    assert lines[-1] == f"original kept as {folder / 'trial_001_0.mcap.damaged'}"
    assert cli.main(["recover", str(folder)]) == 0
    assert capsys.readouterr().out == (f"{folder / 'trial_001_0.mcap'}: {count} messages "
                                       "(complete, metadata.yaml rebuilt)\n")
    with pytest.raises(SystemExit):
        cli.main(["verify", str(folder)])
