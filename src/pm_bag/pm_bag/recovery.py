"""Recovery of a bag whose recorder died: no ``metadata.yaml``, no MCAP footer.

:func:`recover` (or ``python -m pm_bag recover bags/<trial>``) reads the
damaged file with mcap's streaming (non-summary) reader up to the first
incomplete record, writes a complete ``<trial>_0.mcap`` with every message it
could read, keeps the original as ``<trial>_0.mcap.damaged`` and writes
``metadata.yaml``.  A complete file is left alone and only its metadata.yaml
is rebuilt.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.writer import CompressionType

from .metadata import (
    DEFAULT_ROS_DISTRO,
    INT64_MAX,
    METADATA_FILE,
    ROSBAG2_METADATA_RECORD,
    TopicRecord,
    bag_metadata,
    stored_bag_metadata,
    write_metadata_yaml,
)
from .qos import parse_qos_yaml
from .reader import ScanState, bag_info, mcap_file, scan_records
from .writer import DEFAULT_CHUNK_SIZE, LIBRARY, MCAP_PROFILE, UnbufferedSink, new_mcap_writer
from .yaml_style import dump_yaml

__all__ = ["RecoveryReport", "recover"]


@dataclasses.dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` found and did."""

    mcap_path: Path
    metadata_path: Path
    message_count: int
    topic_message_counts: dict[str, int]
    rewritten: bool  # False: the MCAP was complete, only metadata.yaml was rebuilt
    damaged_copy: Path | None
    unread_bytes: int  # bytes after the last record used: a damaged tail or a footless summary
    error: str | None  # why the streaming read stopped early, None if it reached DataEnd


def recover(folder: Path | str, *, keep_damaged_copy: bool = True,
            chunk_size: int = DEFAULT_CHUNK_SIZE) -> RecoveryReport:
    """Make a bag whose writer died readable again and (re)write its metadata.yaml.

    A complete MCAP is left alone and metadata.yaml is rebuilt from its summary.
    A damaged one is read with the streaming reader up to the first incomplete
    record (so up to its last complete chunk) and rewritten as a complete MCAP
    with the same schemas, channels, metadata records and every message read;
    the original is kept as ``<file>.damaged`` unless ``keep_damaged_copy`` is
    False.
    """
    folder = Path(folder)
    path = mcap_file(folder)
    if path.parent != folder:
        raise ValueError(f"{str(folder)!r} is not a bag folder")
    info = bag_info(path)
    stored = stored_bag_metadata(info["metadata"])
    ros_distro = str(stored.get("ros_distro") or DEFAULT_ROS_DISTRO)
    custom_data = {str(k): str(v) for k, v in (stored.get("custom_data") or {}).items()}

    if info["complete"]:
        topics = [TopicRecord(name, t["type"], tuple(t["offered_qos_profiles"]),
                              t["type_description_hash"], t["message_encoding"])
                  for name, t in info["topics"].items()]
        counts = [t["message_count"] for t in info["topics"].values()]
        metadata = bag_metadata(topics, counts, info["start_time_ns"] or 0,
                                info["end_time_ns"] or 0, path.name, ros_distro, custom_data)
        write_metadata_yaml(folder, metadata)
        return RecoveryReport(path, folder / METADATA_FILE, info["message_count"],
                              {n: t["message_count"] for n, t in info["topics"].items()},
                              False, None, 0, None)

    tmp_path = path.with_name(path.name + ".recovering")
    if tmp_path.exists():
        tmp_path.unlink()
    state = ScanState()
    schema_ids: dict[int, int] = {}  # original schema id -> new one
    schema_names: dict[int, str] = {}  # original schema id -> type name
    channel_ids: dict[int, int] = {}  # original channel id -> new one
    topics: list[TopicRecord] = []
    counts: list[int] = []
    topic_index: dict[int, int] = {}  # new channel id -> index in topics
    first, last = INT64_MAX, 0
    sink = UnbufferedSink(tmp_path)
    try:
        writer = new_mcap_writer(sink, chunk_size, CompressionType.NONE, True)
        started = False
        with open(path, "rb") as handle:
            for record in scan_records(handle, state):
                if isinstance(record, Header):
                    writer.start(profile=record.profile or MCAP_PROFILE, library=LIBRARY)
                    started = True
                    continue
                if not started:
                    writer.start(profile=MCAP_PROFILE, library=LIBRARY)
                    started = True
                if isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data)
                        schema_names[record.id] = record.name
                elif isinstance(record, Channel):
                    if record.id in channel_ids:
                        continue
                    new_id = writer.register_channel(
                        record.topic, record.message_encoding,
                        schema_ids.get(record.schema_id, 0), dict(record.metadata))
                    channel_ids[record.id] = new_id
                    topic_index[new_id] = len(topics)
                    topics.append(TopicRecord(
                        record.topic, schema_names.get(record.schema_id, ""),
                        tuple(parse_qos_yaml(record.metadata.get("offered_qos_profiles", ""))),
                        record.metadata.get("topic_type_hash", ""), record.message_encoding))
                    counts.append(0)
                elif isinstance(record, Message):
                    new_id = channel_ids.get(record.channel_id)
                    if new_id is None:
                        continue
                    writer.add_message(new_id, record.log_time, record.data, record.publish_time,
                                       record.sequence)
                    counts[topic_index[new_id]] += 1
                    first = min(first, record.log_time)
                    last = max(last, record.log_time)
                elif isinstance(record, Metadata):
                    if record.name != ROSBAG2_METADATA_RECORD:
                        writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, (DataEnd, Footer)):
                    break
        if not started:
            writer.start(profile=MCAP_PROFILE, library=LIBRARY)
        metadata = bag_metadata(topics, counts, first, last, path.name, ros_distro, custom_data)
        writer.add_metadata(ROSBAG2_METADATA_RECORD,
                            {"serialized_metadata": dump_yaml(metadata)})
        writer.finish()
        sink.fsync()
    except BaseException:
        sink.close()
        tmp_path.unlink(missing_ok=True)
        raise
    sink.close()
    damaged: Path | None = None
    if keep_damaged_copy:
        damaged = path.with_name(path.name + ".damaged")
        os.replace(path, damaged)
    os.replace(tmp_path, path)
    write_metadata_yaml(folder, metadata)
    return RecoveryReport(path, folder / METADATA_FILE, int(sum(counts)),
                          {t.name: c for t, c in zip(topics, counts)}, True, damaged,
                          state.file_size - state.valid_bytes, state.error)
