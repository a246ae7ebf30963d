"""A bag's ``metadata.yaml`` (rosbag2 ``BagMetadata``, version 9), built, written and read.

``offered_qos_profiles`` is a YAML *sequence* there (not a string; since
rosbag2 PR #1476, version 9 decodes it with
``decode_for_version<std::vector<rclcpp::QoS>>``), enums as names.  Duration is
last minus first log time; an empty bag has starting time INT64_MAX, as
``SequentialWriter::init_metadata`` leaves it.  The same metadata is stored in
the MCAP as a ``rosbag2`` metadata record ``{"serialized_metadata": <YAML>}``
at open and at close (``SequentialWriter::open/close`` ->
``MCAPStorage::update_metadata``), which :func:`stored_bag_metadata` reads.

metadata.yaml is replaced atomically (fsynced temporary file, ``os.replace``).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from .yaml_style import dump_yaml

__all__ = [
    "BAG_METADATA_VERSION",
    "DEFAULT_ROS_DISTRO",
    "INT64_MAX",
    "METADATA_FILE",
    "ROSBAG2_METADATA_RECORD",
    "SERIALIZATION_FORMAT",
    "STORAGE_IDENTIFIER",
    "TopicRecord",
    "bag_metadata",
    "read_metadata_yaml",
    "stored_bag_metadata",
    "write_file_atomically",
    "write_metadata_yaml",
]

#: rosbag2_storage ``BagMetadata::version`` written by Jazzy (rosbag2 0.26.x).
BAG_METADATA_VERSION = 9
STORAGE_IDENTIFIER = "mcap"
SERIALIZATION_FORMAT = "cdr"
DEFAULT_ROS_DISTRO = "jazzy"
#: ``std::chrono::nanoseconds::max()``: rosbag2's starting time of a bag without messages.
INT64_MAX = 2**63 - 1
#: The MCAP metadata record a rosbag2 writer stores its BagMetadata in.
ROSBAG2_METADATA_RECORD = "rosbag2"
METADATA_FILE = "metadata.yaml"
_TOP_KEY = "rosbag2_bagfile_information"


@dataclasses.dataclass(frozen=True)
class TopicRecord:
    """A topic as metadata.yaml lists it."""

    name: str
    type_name: str
    offered_qos_profiles: tuple[dict[str, Any], ...]
    type_description_hash: str
    serialization_format: str = SERIALIZATION_FORMAT


def bag_metadata(topics: Sequence[TopicRecord], counts: Sequence[int], first_log_ns: int,
                 last_log_ns: int, relative_file: str, ros_distro: str,
                 custom_data: Mapping[str, str]) -> dict[str, Any]:
    """Return ``BagMetadata`` as rosbag2_storage's yaml.hpp encodes it (version 9, in order)."""
    message_count = int(sum(counts))
    starting = first_log_ns if message_count else INT64_MAX
    duration = last_log_ns - first_log_ns if message_count else 0
    return {
        "version": BAG_METADATA_VERSION,
        "storage_identifier": STORAGE_IDENTIFIER,
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": starting},
        "message_count": message_count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": topic.name,
                    "type": topic.type_name,
                    "serialization_format": topic.serialization_format,
                    "offered_qos_profiles": [dict(p) for p in topic.offered_qos_profiles],
                    "type_description_hash": topic.type_description_hash,
                },
                "message_count": int(count),
            }
            for topic, count in zip(topics, counts)
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [relative_file],
        "files": [{
            "path": relative_file,
            "starting_time": {"nanoseconds_since_epoch": starting},
            "duration": {"nanoseconds": duration},
            "message_count": message_count,
        }],
        "custom_data": dict(custom_data) or None,
        "ros_distro": ros_distro,
    }


def write_file_atomically(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a fsynced temporary file and ``os.replace``."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def write_metadata_yaml(folder: Path | str, metadata: Mapping[str, Any]) -> None:
    """Replace ``folder``/metadata.yaml atomically with ``metadata`` (see :func:`bag_metadata`)."""
    write_file_atomically(Path(folder) / METADATA_FILE, dump_yaml({_TOP_KEY: dict(metadata)}))


def read_metadata_yaml(folder: Path | str) -> dict[str, Any]:
    """Return the BagMetadata of a bag folder's metadata.yaml (the inverse of the writer).

    Raises :class:`FileNotFoundError` when the folder has none and
    :class:`ValueError` when the file is not a rosbag2 metadata.yaml.
    """
    path = Path(folder) / METADATA_FILE
    try:
        loaded = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        raise ValueError(f"{str(path)!r} is not YAML: {err}") from None
    if not isinstance(loaded, dict) or not isinstance(loaded.get(_TOP_KEY), dict):
        raise ValueError(f"{str(path)!r} has no {_TOP_KEY!r} mapping")
    return loaded[_TOP_KEY]


def stored_bag_metadata(records: Mapping[str, Mapping[str, str]]) -> dict[str, Any]:
    """Return the BagMetadata a writer stored in its ``rosbag2`` MCAP record, or {}.

    ``records`` maps metadata record names to their data (as :func:`bag_info`
    gives them).
    """
    text = records.get(ROSBAG2_METADATA_RECORD, {}).get("serialized_metadata", "")
    try:
        loaded = yaml.safe_load(text) if text else {}
    except yaml.YAMLError:
        return {}
    return loaded if isinstance(loaded, dict) else {}
