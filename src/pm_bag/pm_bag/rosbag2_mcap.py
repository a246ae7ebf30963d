"""Pure-Python rosbag2 bags (ROS 2 Jazzy layout) with MCAP storage, written with ``mcap``.

A bag is a folder ``bags/<trial>/`` holding ``metadata.yaml`` and ``<trial>_0.mcap``,
laid out as Jazzy's ``ros2 bag record -s mcap`` lays it out, so that ``ros2 bag
info`` / ``ros2 bag play``, the ``rosbags`` library and Foxglove read it.  This
module imports no rclpy (decoding, which is optional, imports it lazily).

What is written, and the rosbag2 source it mirrors
--------------------------------------------------
* MCAP header: profile ``ros2``; library names this module and mcap-python.
* One schema per message type: encoding ``ros2msg``, name ``pkg/msg/Type``, data
  the type's ``.msg`` text followed, for each dependency once (depth first,
  dependencies of one file in sorted order), by ``\\n`` + a line of 80 ``=`` +
  ``MSG: pkg/Type`` + that file's text -- rosbag2_cpp's
  ``LocalMessageDefinitionSource::get_full_text``.  A type without ``.msg``
  falls back to ``.idl`` (``ros2idl``, ``IDL:`` headers), as rosbag2 does.
* One channel per topic: message encoding ``cdr``; metadata
  ``offered_qos_profiles`` (a YAML *string*: a sequence of profiles, enums as
  names, durations as ``{sec, nsec}``) and ``topic_type_hash`` (``RIHS01_...``)
  -- ``MCAPStorage::create_topic`` with ``serialize_rclcpp_qos_vector``.
* ``rosbag2`` metadata records ``{"serialized_metadata": <BagMetadata YAML>}``
  at open and at close -- ``SequentialWriter::open/close`` ->
  ``MCAPStorage::update_metadata``.  Readers without ``metadata.yaml`` take the
  metadata version (hence the QoS format) from it.
* ``metadata.yaml``, version 9: ``offered_qos_profiles`` there is a YAML
  *sequence* (not a string; since rosbag2 PR #1476, version 9 decodes it with
  ``decode_for_version<std::vector<rclcpp::QoS>>``), enums as names
  (``keep_last``, ``reliable``, ``volatile``, ``automatic``, ...).  Duration is
  last minus first log time; an empty bag has starting time INT64_MAX, as
  ``SequentialWriter::init_metadata`` leaves it.

Robustness
----------
The MCAP is chunked (256 KiB by default, chunk CRCs on) and written through
unbuffered ``os.write``: every finished chunk is in the kernel at once, so a
writer killed with SIGKILL leaves a file that is readable up to its last
complete chunk (the chunk under construction is lost; metadata records written
with :meth:`Rosbag2Writer.add_metadata` are written at once and survive).
:meth:`Rosbag2Writer.close` is idempotent, safe to call from a signal handler
(a close that interrupts a write of the same thread is deferred to the end of
that write) or from ``atexit`` (registered by default; other threads are waited
for at most ``close_timeout_s``), and replaces ``metadata.yaml`` atomically.

An exception raised *inside* a write -- Python's default SIGINT handler raises
KeyboardInterrupt at any bytecode -- can leave a half-written record in the
chunk being built.  A recorder that writes from the main thread should
therefore call :meth:`Rosbag2Writer.install_signal_handlers` (before
``rclpy.init()``): SIGINT/SIGTERM then close the bag at the end of the current
write and are passed on afterwards.  Writes from other threads are not exposed.

Recovering a bag whose recorder died (no ``metadata.yaml``, no MCAP footer)::

    python -m pm_bag.rosbag2_mcap recover bags/<trial>

or ``recover(Path("bags/<trial>"))``.  It reads the damaged file with mcap's
streaming (non-summary) reader up to the first incomplete record, writes a
complete ``<trial>_0.mcap`` with every message it could read, keeps the
original as ``<trial>_0.mcap.damaged`` and writes ``metadata.yaml``.
``python -m pm_bag.rosbag2_mcap info bags/<trial>`` prints
:func:`bag_info`.

Reading
-------
:func:`read_bag` yields ``(topic, type, log_time_ns, cdr_bytes)``;
:func:`bag_info` summarises a bag; :func:`deserialize_cdr` and
:func:`iter_decoded` turn CDR into Python objects with rclpy (lazy import) or
with rosbags' type store.
"""

from __future__ import annotations

import argparse
import atexit
import dataclasses
import functools
import json
import os
import operator
import re
import signal
import struct
import sys
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, NamedTuple

import yaml
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY_IDENTIFIER
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

__all__ = [
    "BAG_METADATA_VERSION",
    "BagClosedError",
    "BagMessage",
    "DEFAULT_CHUNK_SIZE",
    "DecodedBagMessage",
    "MessageDefinitionNotFoundError",
    "QosProfile",
    "RecoveryReport",
    "Rosbag2Writer",
    "UnknownTopicError",
    "bag_info",
    "deserialize_cdr",
    "iter_decoded",
    "message_definition",
    "msg_dependencies",
    "read_bag",
    "recover",
    "type_description_hash",
]

#: rosbag2_storage ``BagMetadata::version`` written by Jazzy (rosbag2 0.26.x).
BAG_METADATA_VERSION = 9
STORAGE_IDENTIFIER = "mcap"
SERIALIZATION_FORMAT = "cdr"
MCAP_PROFILE = "ros2"
DEFAULT_ROS_DISTRO = "jazzy"
#: Chunk size: small enough that a crash loses little, large enough for few syscalls.
DEFAULT_CHUNK_SIZE = 256 * 1024
#: ``std::chrono::nanoseconds::max()``: rosbag2's starting time of a bag without messages.
INT64_MAX = 2**63 - 1
#: ``RMW_DURATION_INFINITE`` (2**63 - 1 ns), as rmw reports unset deadlines and lifespans.
INFINITE_DURATION_NS = INT64_MAX
ROSBAG2_METADATA_RECORD = "rosbag2"
_MODULE_VERSION = "1"
LIBRARY = f"pm_bag.rosbag2_mcap/{_MODULE_VERSION}; {MCAP_LIBRARY_IDENTIFIER}"
_UINT64_MAX = 2**64 - 1
_UINT32_MAX = 2**32 - 1
_DEFINITION_SEPARATOR = "=" * 80 + "\n"
_MAX_DEFINITION_DEPTH = 50
_TYPE_NAME_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv|action)/([A-Za-z][A-Za-z0-9_]*)$")
_DEPENDENCY_NAME_RE = re.compile(
    r"^([A-Za-z][A-Za-z0-9_]*)/(?:([A-Za-z][A-Za-z0-9_]*)/)?([A-Za-z][A-Za-z0-9_]*)$")
_IDL_INCLUDE_RE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_PRIMITIVE_TYPES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
})


class BagClosedError(RuntimeError):
    """The writer was closed; nothing more can be written to it."""


class UnknownTopicError(KeyError):
    """``write`` was given a topic that ``add_topic`` never registered."""

    def __str__(self) -> str:  # KeyError would print the repr of its argument
        return str(self.args[0]) if self.args else ""


class MessageDefinitionNotFoundError(LookupError):
    """No ``.msg`` or ``.idl`` file was found for a message type."""


# --------------------------------------------------------------------------------------
# QoS profiles
# --------------------------------------------------------------------------------------

# rmw enum values -> the names rmw_qos_*_policy_to_str gives (rosbag2 writes the names).
_HISTORY_NAMES = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY_NAMES = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                      4: "best_available"}
_DURABILITY_NAMES = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
                     4: "best_available"}
_LIVELINESS_NAMES = {0: "system_default", 1: "automatic", 2: "manual_by_node",
                     3: "manual_by_topic", 4: "unknown", 5: "best_available"}
_POLICY_NAMES = {
    "history": _HISTORY_NAMES,
    "reliability": _RELIABILITY_NAMES,
    "durability": _DURABILITY_NAMES,
    "liveliness": _LIVELINESS_NAMES,
}
_DURATION_FIELDS = ("deadline", "lifespan", "liveliness_lease_duration")


def _policy_name(field: str, value: Any) -> str:
    """The rosbag2 (rmw) name of a QoS policy given as name, rmw integer or enum member."""
    names = _POLICY_NAMES[field]
    if isinstance(value, bool):
        raise ValueError(f"QoS {field} must be a policy name or rmw integer, got {value!r}")
    if isinstance(value, int):  # also rclpy's IntEnum members
        if value not in names:
            raise ValueError(f"QoS {field} integer {value!r} is not an rmw value {sorted(names)}")
        return names[int(value)]
    text = getattr(value, "name", value)  # a plain Enum member
    if isinstance(text, str):
        name = text.strip().lower()
        if name in names.values():
            return name
    raise ValueError(
        f"QoS {field} {value!r} is not one of {sorted(set(names.values()))} or their rmw integers")


def _duration_ns(field: str, value: Any) -> int:
    """Nanoseconds of a duration: int ns, ``{sec, nsec}`` or an object with ``.nanoseconds``."""
    if isinstance(value, Mapping):
        try:
            total = int(value["sec"]) * 1_000_000_000 + int(value["nsec"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"QoS {field} {value!r} is not a {{sec, nsec}} mapping") from err
    elif hasattr(value, "nanoseconds"):  # rclpy.duration.Duration
        total = int(value.nanoseconds)
    elif isinstance(value, int) and not isinstance(value, bool):
        total = value
    else:
        raise ValueError(f"QoS {field} {value!r} is not a duration (int ns, {{sec, nsec}})")
    if total < 0:
        raise ValueError(f"QoS {field} {value!r} is negative")
    return total


@dataclasses.dataclass(frozen=True)
class QosProfile:
    """One offered QoS profile, as rosbag2 stores it (policy names, durations in ns).

    The defaults describe a default rclpy/rclcpp publisher with depth 10 the way
    rmw reports it to a recorder: reliable, volatile, automatic liveliness and
    infinite (2**63 - 1 ns) deadline, lifespan and lease duration.
    """

    history: str = "keep_last"
    depth: int = 10
    reliability: str = "reliable"
    durability: str = "volatile"
    deadline_ns: int = INFINITE_DURATION_NS
    lifespan_ns: int = INFINITE_DURATION_NS
    liveliness: str = "automatic"
    liveliness_lease_duration_ns: int = INFINITE_DURATION_NS
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self) -> None:
        for field in _POLICY_NAMES:
            object.__setattr__(self, field, _policy_name(field, getattr(self, field)))
        for field in _DURATION_FIELDS:
            attr = field + "_ns"
            object.__setattr__(self, attr, _duration_ns(field, getattr(self, attr)))
        if isinstance(self.depth, bool) or not isinstance(self.depth, int) or self.depth < 0:
            raise ValueError(f"QoS depth must be a non-negative int, got {self.depth!r}")
        if not isinstance(self.avoid_ros_namespace_conventions, bool):
            raise ValueError("QoS avoid_ros_namespace_conventions must be a bool, got "
                             f"{self.avoid_ros_namespace_conventions!r}")

    @classmethod
    def from_any(cls, value: Any) -> QosProfile:
        """A profile from a ``QosProfile``, a rosbag2-style dict, or an rclpy ``QoSProfile``.

        Dicts use rosbag2's keys (``history``, ``depth``, ``reliability``,
        ``durability``, ``deadline``, ``lifespan``, ``liveliness``,
        ``liveliness_lease_duration``, ``avoid_ros_namespace_conventions``);
        missing keys take the defaults; policies may be names or rmw integers;
        durations ``{sec, nsec}`` or int nanoseconds.
        """
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            known = set(_POLICY_NAMES) | set(_DURATION_FIELDS) | {
                "depth", "avoid_ros_namespace_conventions"}
            unknown = sorted(set(value) - known)
            if unknown:
                raise ValueError(f"QoS profile has unknown keys {unknown}; known: {sorted(known)}")
            get = value.get
        elif hasattr(value, "reliability") and hasattr(value, "durability"):  # rclpy QoSProfile
            def get(key: str, default: Any = None) -> Any:
                return getattr(value, key, default)
        else:
            raise TypeError(f"cannot read a QoS profile from {value!r}")
        defaults = cls()
        kwargs: dict[str, Any] = {}
        for field in _POLICY_NAMES:
            kwargs[field] = get(field, getattr(defaults, field))
        for field in _DURATION_FIELDS:
            kwargs[field + "_ns"] = get(field, getattr(defaults, field + "_ns"))
        kwargs["depth"] = int(get("depth", defaults.depth))
        kwargs["avoid_ros_namespace_conventions"] = bool(
            get("avoid_ros_namespace_conventions", defaults.avoid_ros_namespace_conventions))
        return cls(**kwargs)

    def to_rosbag2_dict(self) -> dict[str, Any]:
        """The profile as rosbag2 (metadata version 9) serialises it, keys in its order."""
        def duration(ns: int) -> dict[str, int]:
            return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

        return {
            "history": self.history,
            "depth": self.depth,
            "reliability": self.reliability,
            "durability": self.durability,
            "deadline": duration(self.deadline_ns),
            "lifespan": duration(self.lifespan_ns),
            "liveliness": self.liveliness,
            "liveliness_lease_duration": duration(self.liveliness_lease_duration_ns),
            "avoid_ros_namespace_conventions": self.avoid_ros_namespace_conventions,
        }


def _qos_profiles(qos: Any) -> tuple[QosProfile, ...]:
    """Normalise ``add_topic``'s ``qos`` argument (None, one profile, or a sequence)."""
    if qos is None:
        return (QosProfile(),)
    if isinstance(qos, (QosProfile, Mapping)) or hasattr(qos, "reliability"):
        return (QosProfile.from_any(qos),)
    if isinstance(qos, (str, bytes)):
        raise TypeError(f"qos must be profiles (dicts, QosProfile, rclpy QoSProfile), got {qos!r}")
    return tuple(QosProfile.from_any(item) for item in qos)


class _IndentedSequenceDumper(yaml.SafeDumper):
    """Indents sequences inside mappings, as yaml-cpp (and so rosbag2) does."""

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        super().increase_indent(flow, False)


def _dump_yaml(data: Any) -> str:
    return yaml.dump(data, Dumper=_IndentedSequenceDumper, sort_keys=False,
                     default_flow_style=False, allow_unicode=True, width=1_000_000)


def _qos_yaml(profiles: Sequence[QosProfile]) -> str:
    """The channel metadata string ``offered_qos_profiles`` (``serialize_rclcpp_qos_vector``)."""
    if not profiles:
        return ""
    return _dump_yaml([p.to_rosbag2_dict() for p in profiles]).rstrip("\n")


def _parse_qos_yaml(text: str) -> list[dict[str, Any]]:
    """Profiles (rosbag2 dicts) from an ``offered_qos_profiles`` string; ``[]`` if unreadable."""
    if not text:
        return []
    try:
        items = yaml.safe_load(text)
        return [QosProfile.from_any(item).to_rosbag2_dict() for item in items or []]
    except (yaml.YAMLError, TypeError, ValueError):
        return []


# --------------------------------------------------------------------------------------
# Message definitions and type hashes
# --------------------------------------------------------------------------------------

def _share_directory(package: str) -> Path:
    """The share directory of an installed ROS package.

    ament_index first (it needs AMENT_PREFIX_PATH), then ``<prefix>/share/<package>``
    for sys.prefix and each AMENT_PREFIX_PATH entry (a pip-installed venv).
    """
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(package))
    except (ImportError, LookupError, OSError, ValueError):
        pass
    prefixes = [sys.prefix] + [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
                               if p]
    for prefix in prefixes:
        candidate = Path(prefix) / "share" / package
        if candidate.is_dir():
            return candidate
    raise MessageDefinitionNotFoundError(
        f"ROS package {package!r} is not installed (searched ament index and "
        f"{[str(Path(p) / 'share') for p in prefixes]})")


def _split_type_name(name: str) -> tuple[str, str, str]:
    """``(package, namespace, type)`` of ``pkg/msg/Type`` or ``pkg/Type`` (namespace msg)."""
    match = _DEPENDENCY_NAME_RE.match(name)
    if not match:
        raise ValueError(f"type name {name!r} is not of the form pkg/msg/Type or pkg/Type")
    package, namespace, type_ = match.groups()
    return package, namespace or "msg", type_


def msg_dependencies(text: str, package: str) -> set[str]:
    """Types a ``.msg`` text uses, as written in it (``pkg/Type``), without builtins.

    Skips comments, blank lines and builtin types (constants have builtin types);
    strips array and bound suffixes (``float64[]``, ``Foo[3]``, ``string<=10``,
    ``string<=8[<=4]``); a short name is of the file's own package, except
    ``Header`` which is ``std_msgs/Header``.  For valid files this is the set
    rosbag2's ``MSG_FIELD_TYPE_REGEX`` finds.
    """
    dependencies: set[str] = set()
    for raw_line in text.splitlines():
        line = raw_line.strip()
        if not line or line.startswith("#"):
            continue
        field_type = line.split(None, 1)[0]
        base = field_type.split("[", 1)[0].split("<=", 1)[0]
        if not base or base in _PRIMITIVE_TYPES:
            continue
        if "/" in base:
            dependencies.add(base)
        elif base == "Header":
            dependencies.add("std_msgs/Header")
        else:
            dependencies.add(f"{package}/{base}")
    return dependencies


@functools.lru_cache(maxsize=None)
def _definition_file(name: str, extension: str) -> tuple[str, str] | None:
    """``(text, package)`` of the ``.msg``/``.idl`` file of a type, or None if absent."""
    package, namespace, type_ = _split_type_name(name)
    try:
        share = _share_directory(package)
    except MessageDefinitionNotFoundError:
        return None
    path = share / namespace / f"{type_}.{extension}"
    if not path.is_file():
        return None
    return path.read_bytes().decode("utf-8"), package


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> tuple[str, str]:
    """``(schema_encoding, full_text)`` of a type, as rosbag2's mcap schemas hold it.

    ``ros2msg`` with the concatenated ``.msg`` texts when the type has a
    ``.msg`` file, else ``ros2idl`` with the ``.idl`` texts.  Raises
    :class:`MessageDefinitionNotFoundError` naming the missing type otherwise.
    """
    _split_type_name(type_name)  # validates the name
    for extension, encoding, header in (("msg", "ros2msg", "MSG: "), ("idl", "ros2idl", "IDL: ")):
        if _definition_file(type_name, extension) is None:
            continue
        seen: set[str] = set()

        def append_recursive(name: str, depth: int) -> str:
            if depth <= 0:
                raise RecursionError(f"max recursion depth resolving definition of {type_name}")
            found = _definition_file(name, extension)
            if found is None:
                raise MessageDefinitionNotFoundError(
                    f"no .{extension} definition for {name!r} (a dependency of {type_name!r})")
            text, package = found
            if extension == "msg":
                dependencies = msg_dependencies(text, package)
            else:
                dependencies = set(_IDL_INCLUDE_RE.findall(text))
            result = text
            for dependency in sorted(dependencies):
                if dependency not in seen:
                    seen.add(dependency)
                    result += ("\n" + _DEFINITION_SEPARATOR + header + dependency + "\n"
                               + append_recursive(dependency, depth - 1))
            return result

        if extension == "msg":
            return encoding, append_recursive(type_name, _MAX_DEFINITION_DEPTH)
        return encoding, (_DEFINITION_SEPARATOR + header + type_name + "\n"
                          + append_recursive(type_name, _MAX_DEFINITION_DEPTH))
    raise MessageDefinitionNotFoundError(
        f"no .msg or .idl file for message type {type_name!r}; is its package installed?")


@functools.lru_cache(maxsize=None)
def type_description_hash(type_name: str) -> str:
    """The ``RIHS01_...`` type hash of a type from its installed ``.json``; ``""`` if absent."""
    try:
        package, namespace, type_ = _split_type_name(type_name)
        path = _share_directory(package) / namespace / f"{type_}.json"
        entries = json.loads(path.read_text(encoding="utf-8")).get("type_hashes", [])
    except (ValueError, OSError, MessageDefinitionNotFoundError):
        return ""
    full_name = f"{package}/{namespace}/{type_}"
    for entry in entries:
        if entry.get("type_name") == full_name:
            return str(entry.get("hash_string", ""))
    return ""


# --------------------------------------------------------------------------------------
# metadata.yaml
# --------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _TopicRecord:
    """A topic as metadata.yaml lists it."""

    name: str
    type_name: str
    offered_qos_profiles: tuple[dict[str, Any], ...]
    type_description_hash: str
    serialization_format: str = SERIALIZATION_FORMAT


def _bag_metadata(topics: Sequence[_TopicRecord], counts: Sequence[int], first_log_ns: int,
                  last_log_ns: int, relative_file: str, ros_distro: str,
                  custom_data: Mapping[str, str]) -> dict[str, Any]:
    """``BagMetadata`` as rosbag2_storage's yaml.hpp encodes it (version 9, keys in order)."""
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


def _write_file_atomically(path: Path, text: str) -> None:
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


def _write_metadata_yaml(folder: Path, metadata: Mapping[str, Any]) -> None:
    _write_file_atomically(folder / "metadata.yaml",
                           _dump_yaml({"rosbag2_bagfile_information": dict(metadata)}))


# --------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------

def _as_ints(**values: Any) -> tuple[int, ...]:
    """The values as ints (numpy integers welcome); TypeError naming the first that is not."""
    result = []
    for name, value in values.items():
        if isinstance(value, bool):
            raise TypeError(f"{name} must be an integer, got {value!r}")
        try:
            result.append(operator.index(value))
        except TypeError:
            raise TypeError(f"{name} must be an integer (nanoseconds), got "
                            f"{type(value).__name__} {value!r}") from None
    return tuple(result)


class _UnbufferedSink:
    """A write-only file for mcap's Writer: every write goes straight to the kernel.

    No user-space buffer, so data of finished chunks survives SIGKILL, and no
    BufferedWriter (which raises on re-entry from a signal handler).
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._position = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        total = len(view)
        written = 0
        while written < total:
            written += os.write(self._fd, view[written:])
        self._position += total
        return total

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


_COMPRESSIONS = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4,
                 "zstd": CompressionType.ZSTD}


def _compression_type(value: str) -> CompressionType:
    try:
        return _COMPRESSIONS[str(value).lower()]
    except KeyError:
        raise ValueError(f"MCAP compression {value!r} is not one of None, Lz4, Zstd") from None


def _new_mcap_writer(sink: Any, chunk_size: int, compression: CompressionType,
                     chunk_crc: bool) -> McapWriter:
    return McapWriter(sink, chunk_size=chunk_size, compression=compression,
                      index_types=IndexType.ALL, repeat_channels=True, repeat_schemas=True,
                      use_chunking=True, use_statistics=True, use_summary_offsets=True,
                      enable_crcs=chunk_crc, enable_data_crcs=False)


class Rosbag2Writer:
    """Writes a rosbag2 bag folder with MCAP storage from already CDR-serialised messages.

    ``folder`` is created if needed; one that already holds a bag (a
    ``metadata.yaml`` or an ``.mcap`` file) is refused, other files (a trial's
    params, logs) may share it.  The MCAP
    file is ``<folder>/<folder.name>_0.mcap``.  ``storage_config`` takes
    rosbag2_storage_mcap's keys ``chunkSize`` (bytes), ``compression``
    (``None``/``Lz4``/``Zstd``) and ``noChunkCRC``; the keyword arguments
    override it.  ``custom_data`` goes to metadata.yaml's ``custom_data``.

    Thread-safe; :meth:`close` may be called from signal handlers and runs at
    interpreter exit unless ``close_at_exit`` is False; a recorder writing from
    the main thread should use :meth:`install_signal_handlers`.  Usable as a
    context manager.
    """

    def __init__(self, folder: Path | str, storage_config: Mapping[str, Any] | None = None, *,
                 chunk_size: int | None = None, compression: str | None = None,
                 ros_distro: str = DEFAULT_ROS_DISTRO,
                 custom_data: Mapping[str, str] | None = None,
                 close_at_exit: bool = True, close_timeout_s: float = 5.0) -> None:
        config = dict(storage_config or {})
        unknown = sorted(set(config) - {"chunkSize", "compression", "noChunkCRC"})
        if unknown:
            raise ValueError(f"storage_config keys {unknown} are not supported "
                             "(supported: chunkSize, compression, noChunkCRC)")
        chunk_size = int(chunk_size if chunk_size is not None
                         else config.get("chunkSize", DEFAULT_CHUNK_SIZE))
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size!r}")
        compression_type = _compression_type(
            compression if compression is not None else config.get("compression", "None"))
        chunk_crc = not bool(config.get("noChunkCRC", False))

        self.folder = Path(folder)
        if self.folder.exists():
            if not self.folder.is_dir():
                raise FileExistsError(f"bag path {str(self.folder)!r} exists and is not a folder")
            existing = sorted(p.name for p in self.folder.iterdir()
                              if p.name == "metadata.yaml" or ".mcap" in p.name)
            if existing:
                raise FileExistsError(
                    f"bag folder {str(self.folder)!r} already holds a bag ({', '.join(existing)});"
                    " refusing to overwrite it")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.relative_file = f"{self.folder.name}_0.mcap"
        self.path = self.folder / self.relative_file
        self.ros_distro = ros_distro
        self._custom_data: dict[str, str] = {}
        for key, value in (custom_data or {}).items():
            self.set_custom_data(key, value)

        self._lock = threading.RLock()
        self._busy = False  # a mutating call of the lock's owner is in progress
        self._close_requested = False
        self._closed = False
        self._closing_thread: int | None = None  # thread inside _close_locked
        self._previous_handlers: dict[signal.Signals, Any] = {}
        self._pending_signals: list[int] = []
        self._close_timeout_s = close_timeout_s
        self._topics: list[_TopicRecord] = []
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._counts: list[int] = [0]  # indexed by channel id (ids start at 1)
        self._first_log_ns = INT64_MAX
        self._last_log_ns = 0

        self._sink = _UnbufferedSink(self.path)
        try:
            self._mcap = _new_mcap_writer(self._sink, chunk_size, compression_type, chunk_crc)
            self._mcap.start(profile=MCAP_PROFILE, library=LIBRARY)
            self._mcap.add_metadata(ROSBAG2_METADATA_RECORD,
                                    {"serialized_metadata": _dump_yaml(self._metadata())})
        except BaseException:
            self._sink.close()
            raise
        self._atexit_registered = close_at_exit
        if close_at_exit:
            atexit.register(self._close_at_exit)

    # ---- state -----------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True once the bag has been finished (footer and metadata.yaml written)."""
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return sum(self._counts)

    def topic_message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return {name: self._counts[cid] for name, cid in self._channel_ids.items()}

    def _check_open(self) -> None:
        if self._closed or self._close_requested:
            raise BagClosedError(f"bag {str(self.folder)!r} is closed")

    def _metadata(self) -> dict[str, Any]:
        counts = [self._counts[self._channel_ids[t.name]] for t in self._topics]
        return _bag_metadata(self._topics, counts, self._first_log_ns, self._last_log_ns,
                             self.relative_file, self.ros_distro, self._custom_data)

    # ---- set-up calls ----------------------------------------------------------------

    def add_topic(self, name: str, type_name: str, qos: Any = None, *,
                  message_definition_text: str | None = None,
                  schema_encoding: str = "ros2msg",
                  type_hash: str | None = None) -> int:
        """Register a topic and return its MCAP channel id (for :meth:`write_channel`).

        ``type_name`` is ``pkg/msg/Type``; ``qos`` one profile or a sequence of
        them (``QosProfile``, rosbag2-style dicts or rclpy ``QoSProfile``s; None
        means ``QosProfile()``).  The schema text and type hash are looked up
        from the installed interface files unless given.
        """
        if not isinstance(name, str) or not name.startswith("/"):
            raise ValueError(f"topic name must be an absolute ROS name like '/joint_states', "
                             f"got {name!r}")
        if not isinstance(type_name, str) or not _TYPE_NAME_RE.match(type_name):
            raise ValueError(f"message type must be of the form pkg/msg/Type, got {type_name!r}")
        profiles = _qos_profiles(qos)
        if message_definition_text is None:
            schema_encoding, message_definition_text = message_definition(type_name)
        if type_hash is None:
            type_hash = type_description_hash(type_name)
        with self._lock:
            self._check_open()
            if name in self._channel_ids:
                raise ValueError(f"topic {name!r} was already added")
            self._busy = True
            try:
                schema_id = self._schema_ids.get(type_name)
                if schema_id is None:
                    schema_id = self._mcap.register_schema(
                        name=type_name, encoding=schema_encoding,
                        data=message_definition_text.encode("utf-8"))
                    self._schema_ids[type_name] = schema_id
                channel_id = self._mcap.register_channel(
                    topic=name, message_encoding=SERIALIZATION_FORMAT, schema_id=schema_id,
                    metadata={"offered_qos_profiles": _qos_yaml(profiles),
                              "topic_type_hash": type_hash})
                self._topics.append(_TopicRecord(
                    name=name, type_name=type_name,
                    offered_qos_profiles=tuple(p.to_rosbag2_dict() for p in profiles),
                    type_description_hash=type_hash))
                self._channel_ids[name] = channel_id
                while len(self._counts) <= channel_id:
                    self._counts.append(0)
            finally:
                self._busy = False
                if self._close_requested:
                    self._close_locked()
                    self._forward_pending_signals()
        return channel_id

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP Metadata record (e.g. the scenario YAML), at once, outside chunks.

        The name ``rosbag2`` is reserved for the bag metadata this writer stores.
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"metadata name must be a non-empty string, got {name!r}")
        if name == ROSBAG2_METADATA_RECORD:
            raise ValueError(f"metadata name {name!r} is reserved for rosbag2's own record")
        items = dict(data)
        for key, value in items.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(f"metadata {name!r} must map str to str; entry {key!r}: {value!r}")
        with self._lock:
            self._check_open()
            self._busy = True
            try:
                self._mcap.add_metadata(name, items)
            finally:
                self._busy = False
                if self._close_requested:
                    self._close_locked()
                    self._forward_pending_signals()

    def set_custom_data(self, key: str, value: str) -> None:
        """Set one entry of metadata.yaml's ``custom_data`` (str to str)."""
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError(f"custom_data must map str to str; entry {key!r}: {value!r}")
        self._custom_data[key] = value

    # ---- the hot path ----------------------------------------------------------------

    def write(self, topic: str, serialized_cdr: bytes, log_time_ns: int,
              publish_time_ns: int | None = None, sequence: int = 0) -> None:
        """Append one CDR-serialised message (never deserialised) to ``topic``.

        ``log_time_ns`` is the receive time (rosbag2's ``recv_timestamp``),
        ``publish_time_ns`` (default: the same) the send time, both integer
        nanoseconds; ``sequence`` an optional uint32 publisher sequence number.
        """
        try:
            channel_id = self._channel_ids[topic]
        except KeyError:
            raise UnknownTopicError(
                f"topic {topic!r} was not added to bag {str(self.folder)!r}; "
                f"known topics: {sorted(self._channel_ids)}") from None
        self.write_channel(channel_id, serialized_cdr, log_time_ns, publish_time_ns, sequence)

    def write_channel(self, channel_id: int, serialized_cdr: bytes, log_time_ns: int,
                      publish_time_ns: int | None = None, sequence: int = 0) -> None:
        """:meth:`write` by the channel id :meth:`add_topic` returned (skips a dict lookup)."""
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        # Checked before mcap sees them: mcap fails on bad values half-way through
        # a record, which would leave the chunk being built corrupt.
        if not (type(log_time_ns) is int and type(publish_time_ns) is int
                and type(sequence) is int):
            log_time_ns, publish_time_ns, sequence = _as_ints(
                log_time_ns=log_time_ns, publish_time_ns=publish_time_ns, sequence=sequence)
        if not (0 <= log_time_ns <= _UINT64_MAX and 0 <= publish_time_ns <= _UINT64_MAX
                and 0 <= sequence <= _UINT32_MAX):
            raise ValueError(
                f"log_time_ns {log_time_ns!r} and publish_time_ns {publish_time_ns!r} must be in "
                f"[0, 2**64) and sequence {sequence!r} in [0, 2**32)")
        if type(serialized_cdr) is not bytes and not isinstance(serialized_cdr,
                                                                (bytearray, memoryview)):
            raise TypeError(f"serialized_cdr must be bytes, got {type(serialized_cdr).__name__}")
        if not 0 < channel_id < len(self._counts):
            raise UnknownTopicError(f"channel id {channel_id!r} was not returned by add_topic "
                                    f"of bag {str(self.folder)!r}")
        with self._lock:
            if self._closed or self._close_requested:
                raise BagClosedError(f"bag {str(self.folder)!r} is closed")
            self._busy = True
            try:
                self._mcap.add_message(channel_id, log_time_ns, serialized_cdr,
                                       publish_time_ns, sequence)
                self._counts[channel_id] += 1
                if log_time_ns < self._first_log_ns:
                    self._first_log_ns = log_time_ns
                if log_time_ns > self._last_log_ns:
                    self._last_log_ns = log_time_ns
            finally:
                self._busy = False
                if self._close_requested:
                    self._close_locked()
                    self._forward_pending_signals()

    # ---- closing ---------------------------------------------------------------------

    def close(self) -> bool:
        """Finish the MCAP (summary, footer) and write metadata.yaml; idempotent.

        Returns True once the bag is closed.  Called from a signal handler that
        interrupted this thread inside a write (or another call of this
        writer), it only asks that call to close the bag when it returns, and
        returns False.  If another thread holds the writer longer than
        ``close_timeout_s`` it gives up and returns False (the file stays
        recoverable with :func:`recover`).
        """
        if self._closed and self._closing_thread is None:
            self._forward_pending_signals()
            return True
        if not self._lock.acquire(timeout=self._close_timeout_s):
            return False
        try:
            if self._closing_thread == threading.get_ident():
                return False  # re-entered from a signal handler while closing
            if not self._closed:
                if self._busy:  # re-entered from a signal handler in the middle of a call
                    self._close_requested = True
                    return False
                self._close_locked()
            self._forward_pending_signals()
            return True
        finally:
            self._lock.release()

    def _close_locked(self) -> None:
        """Finish the bag; the caller holds the lock and no call is in progress."""
        if self._closed:
            return
        self._closed = True
        self._close_requested = False
        self._closing_thread = threading.get_ident()
        try:
            metadata = self._metadata()
            try:
                self._mcap.add_metadata(ROSBAG2_METADATA_RECORD,
                                        {"serialized_metadata": _dump_yaml(metadata)})
                self._mcap.finish()
                self._sink.fsync()
            finally:
                self._sink.close()
                if self._atexit_registered:
                    self._atexit_registered = False
                    atexit.unregister(self._close_at_exit)
            # Only for a finished MCAP: without metadata.yaml the bag shows it needs recover().
            _write_metadata_yaml(self.folder, metadata)
        finally:
            self._closing_thread = None

    def _close_at_exit(self) -> None:
        try:
            self.close()
        except Exception as err:  # never raise out of atexit
            print(f"rosbag2_mcap: closing {self.folder} at exit failed: {err}", file=sys.stderr)

    # ---- signals ---------------------------------------------------------------------

    def install_signal_handlers(self, signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
                                ) -> None:
        """Close the bag when one of ``signals`` arrives, then pass the signal on.

        A signal that arrives inside a write is acted on when that write
        returns, so it can never leave a half-written record in the chunk
        being built -- which Python's default SIGINT handler (raising
        KeyboardInterrupt at any bytecode) can.  After closing, the previous
        handlers are restored and the signal is passed to the previous one
        (default SIGINT: KeyboardInterrupt; ``SIG_DFL``: the default action,
        e.g. termination for SIGTERM).  Main thread only.  With rclpy, call it
        before ``rclpy.init()``: rclpy's own handlers then run first and chain
        to these.
        """
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("install_signal_handlers must be called from the main thread")
        for signum in signals:
            signum = signal.Signals(signum)
            if signum not in self._previous_handlers:
                self._previous_handlers[signum] = signal.getsignal(signum)
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self._pending_signals.append(signum)
        if self.close():
            return  # closed, and the signal passed on
        if self._close_requested or self._closing_thread == threading.get_ident():
            return  # deferred: the interrupted call closes the bag and passes it on
        self._forward_pending_signals()  # another thread held the writer too long

    def _forward_pending_signals(self) -> None:
        """Restore the previous handlers and deliver pending signals to them (main thread)."""
        if not self._pending_signals or (threading.current_thread()
                                         is not threading.main_thread()):
            return
        pending, self._pending_signals = self._pending_signals, []
        previous = dict(self._previous_handlers)
        self._previous_handlers.clear()
        for signum, handler in previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        for signum in pending:
            handler = previous.get(signal.Signals(signum))
            if callable(handler):
                handler(signum, None)  # e.g. default_int_handler raises KeyboardInterrupt
            elif handler == signal.SIG_IGN:
                continue
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), signum)  # the default action, now the bag is closed
            elif signum == signal.SIGINT:  # installed outside Python: unknown
                raise KeyboardInterrupt
            else:
                raise SystemExit(128 + signum)

    def __enter__(self) -> Rosbag2Writer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------

class BagMessage(NamedTuple):
    """One message as stored: still CDR bytes."""

    topic: str
    type_name: str
    log_time_ns: int
    data: bytes


class DecodedBagMessage(NamedTuple):
    """One message decoded into a Python object."""

    topic: str
    type_name: str
    log_time_ns: int
    message: Any


def _mcap_file(bag: Path | str) -> Path:
    """The MCAP file of a bag folder (``<name>_0.mcap`` or its single ``.mcap``), or a file."""
    path = Path(bag)
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"bag {str(path)!r} does not exist")
    expected = path / f"{path.name}_0.mcap"
    if expected.is_file():
        return expected
    candidates = sorted(path.glob("*.mcap"))
    if len(candidates) == 1:
        return candidates[0]
    raise FileNotFoundError(
        f"bag folder {str(path)!r} holds {len(candidates)} .mcap files "
        f"({[c.name for c in candidates]}); expected {expected.name}")


class _StrictReader:
    """A binary reader whose short reads raise: a truncated record is an error, not data."""

    def __init__(self, handle: IO[bytes]) -> None:
        self._handle = handle

    def read(self, size: int = -1) -> bytes:
        data = self._handle.read(size)
        if size is not None and size > 0 and len(data) < size:
            raise EOFError(f"file ends {size - len(data)} bytes into a record at offset "
                           f"{self._handle.tell() - len(data)}")
        return data

    def tell(self) -> int:
        return self._handle.tell()


@dataclasses.dataclass
class _ScanState:
    """What a tolerant streaming scan learnt besides the records it yielded."""

    complete: bool = False  # the footer was reached
    error: str | None = None
    valid_bytes: int = 0  # offset up to which every record was read
    file_size: int = 0


def _scan_records(handle: IO[bytes], state: _ScanState) -> Iterator[Any]:
    """mcap records in file order, through the streaming reader, stopping at damage.

    Chunk CRCs are checked, so an incomplete chunk is dropped as a whole.
    """
    handle.seek(0, os.SEEK_END)
    state.file_size = handle.tell()
    handle.seek(0)
    reader = StreamReader(_StrictReader(handle), skip_magic=False, validate_crcs=True)
    records = reader.records
    while True:
        try:
            record = next(records)
        except StopIteration:
            state.complete = True
            state.valid_bytes = handle.tell()
            return
        except (McapError, EOFError, struct.error, ValueError, UnicodeDecodeError) as err:
            state.error = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
            return
        state.valid_bytes = handle.tell()
        yield record


def _summary_or_none(reader: SeekingReader) -> Any:
    """The file's summary, or None when it has no footer/summary (e.g. truncated)."""
    try:
        summary = reader.get_summary()
    except (McapError, EOFError, struct.error, ValueError, OSError):
        return None
    if summary is None or summary.statistics is None:
        return None
    return summary


def _iter_with_schemas(bag: Path | str, topics: Iterable[str] | None, log_time_order: bool,
                       ) -> Iterator[tuple[BagMessage, Schema | None]]:
    path = _mcap_file(bag)
    topic_filter = None if topics is None else set([topics] if isinstance(topics, str) else topics)
    with open(path, "rb") as handle:
        reader = SeekingReader(handle)
        if _summary_or_none(reader) is not None:
            for schema, channel, message in reader.iter_messages(
                    topics=None if topic_filter is None else list(topic_filter),
                    log_time_order=log_time_order):
                yield (BagMessage(channel.topic, schema.name if schema else "", message.log_time,
                                  message.data), schema)
            return
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        found: list[tuple[BagMessage, Schema | None]] = []
        for record in _scan_records(handle, _ScanState()):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (topic_filter is not None
                                       and channel.topic not in topic_filter):
                    continue
                schema = schemas.get(channel.schema_id)
                item = (BagMessage(channel.topic, schema.name if schema else "",
                                   record.log_time, record.data), schema)
                if log_time_order:
                    found.append(item)
                else:
                    yield item
            elif isinstance(record, DataEnd):
                break
        if log_time_order:
            found.sort(key=lambda item: item[0].log_time_ns)
            yield from found


def read_bag(bag: Path | str, topics: Iterable[str] | str | None = None, *,
             log_time_order: bool = True) -> Iterator[BagMessage]:
    """Yield ``(topic, type, log_time_ns, cdr_bytes)`` of a bag folder or ``.mcap`` file.

    A file without summary (a recorder that died) is read with the streaming
    reader up to its last complete chunk.
    """
    for message, _schema in _iter_with_schemas(bag, topics, log_time_order):
        yield message


def bag_info(bag: Path | str) -> dict[str, Any]:
    """Topics, types, counts, time range and metadata records of a bag, from the MCAP.

    Keys: ``path``, ``complete`` (summary present), ``profile``, ``library``,
    ``message_count``, ``start_time_ns``/``end_time_ns`` (None when empty),
    ``duration_ns``, ``topics`` (name -> ``type``, ``message_count``,
    ``message_encoding``, ``schema_encoding``, ``offered_qos_profiles``,
    ``type_description_hash``), ``metadata`` (record name -> its last record's
    data) and, for damaged files, ``error`` and ``valid_bytes``.
    """
    path = _mcap_file(bag)
    with open(path, "rb") as handle:
        reader = SeekingReader(handle)
        summary = _summary_or_none(reader)
        if summary is not None:
            header = reader.get_header()
            stats = summary.statistics
            counts = {cid: stats.channel_message_counts.get(cid, 0) for cid in summary.channels}
            metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
            return _info_dict(path, True, header, summary.schemas, summary.channels, counts,
                              stats.message_start_time, stats.message_end_time, metadata, None,
                              None)
        state = _ScanState()
        header = None
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        counts = {}
        metadata = {}
        first, last = INT64_MAX, 0
        for record in _scan_records(handle, state):
            if isinstance(record, Header):
                header = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                counts.setdefault(record.id, 0)
            elif isinstance(record, Message):
                counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                first = min(first, record.log_time)
                last = max(last, record.log_time)
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, DataEnd):
                break
        return _info_dict(path, state.complete, header, schemas, channels, counts, first, last,
                          metadata, state.error, state.valid_bytes)


def _info_dict(path: Path, complete: bool, header: Header | None, schemas: Mapping[int, Schema],
               channels: Mapping[int, Channel], counts: Mapping[int, int], first: int, last: int,
               metadata: dict[str, dict[str, str]], error: str | None,
               valid_bytes: int | None) -> dict[str, Any]:
    topics: dict[str, dict[str, Any]] = {}
    for cid, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        entry = topics.setdefault(channel.topic, {
            "type": schema.name if schema else "",
            "message_count": 0,
            "message_encoding": channel.message_encoding,
            "schema_encoding": schema.encoding if schema else "",
            "offered_qos_profiles": _parse_qos_yaml(channel.metadata.get("offered_qos_profiles",
                                                                         "")),
            "type_description_hash": channel.metadata.get("topic_type_hash", ""),
        })
        entry["message_count"] += int(counts.get(cid, 0))
    message_count = sum(t["message_count"] for t in topics.values())
    info: dict[str, Any] = {
        "path": str(path),
        "complete": complete,
        "profile": header.profile if header else None,
        "library": header.library if header else None,
        "message_count": message_count,
        "start_time_ns": first if message_count else None,
        "end_time_ns": last if message_count else None,
        "duration_ns": last - first if message_count else 0,
        "topics": topics,
        "metadata": metadata,
    }
    if not complete:
        info["error"] = error
        info["valid_bytes"] = valid_bytes
    return info


# --------------------------------------------------------------------------------------
# Recovery
# --------------------------------------------------------------------------------------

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


def _stored_bag_metadata(records: Mapping[str, Mapping[str, str]]) -> dict[str, Any]:
    """The BagMetadata a writer stored in its ``rosbag2`` record, or {}."""
    text = records.get(ROSBAG2_METADATA_RECORD, {}).get("serialized_metadata", "")
    try:
        loaded = yaml.safe_load(text) if text else {}
    except yaml.YAMLError:
        return {}
    return loaded if isinstance(loaded, dict) else {}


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
    path = _mcap_file(folder)
    if path.parent != folder:
        raise ValueError(f"{str(folder)!r} is not a bag folder")
    info = bag_info(path)
    stored = _stored_bag_metadata(info["metadata"])
    ros_distro = str(stored.get("ros_distro") or DEFAULT_ROS_DISTRO)
    custom_data = {str(k): str(v) for k, v in (stored.get("custom_data") or {}).items()}

    if info["complete"]:
        topics = [_TopicRecord(name, t["type"], tuple(t["offered_qos_profiles"]),
                               t["type_description_hash"], t["message_encoding"])
                  for name, t in info["topics"].items()]
        counts = [t["message_count"] for t in info["topics"].values()]
        metadata = _bag_metadata(topics, counts, info["start_time_ns"] or 0,
                                 info["end_time_ns"] or 0, path.name, ros_distro, custom_data)
        _write_metadata_yaml(folder, metadata)
        return RecoveryReport(path, folder / "metadata.yaml", info["message_count"],
                              {n: t["message_count"] for n, t in info["topics"].items()},
                              False, None, 0, None)

    tmp_path = path.with_name(path.name + ".recovering")
    if tmp_path.exists():
        tmp_path.unlink()
    state = _ScanState()
    schema_ids: dict[int, int] = {}  # original schema id -> new one
    schema_names: dict[int, str] = {}  # original schema id -> type name
    channel_ids: dict[int, int] = {}  # original channel id -> new one
    topics: list[_TopicRecord] = []
    counts: list[int] = []
    topic_index: dict[int, int] = {}  # new channel id -> index in topics
    first, last = INT64_MAX, 0
    sink = _UnbufferedSink(tmp_path)
    try:
        writer = _new_mcap_writer(sink, chunk_size, CompressionType.NONE, True)
        started = False
        with open(path, "rb") as handle:
            for record in _scan_records(handle, state):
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
                    topics.append(_TopicRecord(
                        record.topic, schema_names.get(record.schema_id, ""),
                        tuple(_parse_qos_yaml(record.metadata.get("offered_qos_profiles", ""))),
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
        metadata = _bag_metadata(topics, counts, first, last, path.name, ros_distro, custom_data)
        writer.add_metadata(ROSBAG2_METADATA_RECORD,
                            {"serialized_metadata": _dump_yaml(metadata)})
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
    _write_metadata_yaml(folder, metadata)
    return RecoveryReport(path, folder / "metadata.yaml", int(sum(counts)),
                          {t.name: c for t, c in zip(topics, counts)}, True, damaged,
                          state.file_size - state.valid_bytes, state.error)


# --------------------------------------------------------------------------------------
# Decoding (optional; imports rclpy or rosbags only when called)
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _rclpy_message_class(type_name: str) -> Any:
    import importlib

    package, namespace, type_ = _split_type_name(type_name)
    try:
        return getattr(importlib.import_module(f"{package}.{namespace}"), type_)
    except (ImportError, AttributeError) as err:
        raise LookupError(f"no Python message class for {type_name!r}: {err}") from err


@functools.lru_cache(maxsize=1)
def _rosbags_typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _rosbags_register(typestore: Any, type_name: str, schema: Schema | None) -> None:
    """Register a type (and its dependencies) from a bag schema if the store lacks it."""
    if type_name in typestore.fielddefs or schema is None:
        return
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    text = schema.data.decode("utf-8")
    types = (get_types_from_msg(text, type_name) if schema.encoding == "ros2msg"
             else get_types_from_idl(text))
    typestore.register(types)


def deserialize_cdr(data: bytes, type_name: str, *, backend: str = "rclpy") -> Any:
    """Decode CDR bytes of ``type_name`` (``pkg/msg/Type``).

    ``backend="rclpy"`` gives the generated message class (needs the type's
    Python package); ``"rosbags"`` gives rosbags' dataclasses (Jazzy store).
    """
    if backend == "rclpy":
        from rclpy.serialization import deserialize_message

        return deserialize_message(data, _rclpy_message_class(type_name))
    if backend == "rosbags":
        return _rosbags_typestore().deserialize_cdr(data, type_name)
    raise ValueError(f"decoding backend {backend!r} is not 'rclpy' or 'rosbags'")


def iter_decoded(bag: Path | str, topics: Iterable[str] | str | None = None, *,
                 backend: str = "rclpy") -> Iterator[DecodedBagMessage]:
    """:func:`read_bag` with each message decoded by :func:`deserialize_cdr`.

    With ``backend="rosbags"``, types missing from the Jazzy store are
    registered from the bag's schemas first.
    """
    registered: set[str] = set()
    for message, schema in _iter_with_schemas(bag, topics, True):
        if backend == "rosbags" and message.type_name not in registered:
            _rosbags_register(_rosbags_typestore(), message.type_name, schema)
            registered.add(message.type_name)
        yield DecodedBagMessage(message.topic, message.type_name, message.log_time_ns,
                                deserialize_cdr(message.data, message.type_name, backend=backend))


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    """``info <bag>`` prints :func:`bag_info` as YAML; ``recover <bag>`` runs :func:`recover`."""
    parser = argparse.ArgumentParser(prog="python -m pm_bag.rosbag2_mcap",
                                     description=__doc__.split("\n", 1)[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="summarise a bag from its MCAP").add_argument("bag", type=Path)
    rec = sub.add_parser("recover", help="make a bag whose recorder died readable")
    rec.add_argument("bag", type=Path)
    rec.add_argument("--no-damaged-copy", action="store_true",
                     help="delete the damaged original instead of keeping <file>.damaged")
    args = parser.parse_args(argv)
    if args.command == "info":
        info = bag_info(args.bag)
        for topic in info["topics"].values():
            topic.pop("offered_qos_profiles")
        info["metadata"] = sorted(info["metadata"])
        print(_dump_yaml(info), end="")
        return 0
    report = recover(args.bag, keep_damaged_copy=not args.no_damaged_copy)
    print(f"{report.mcap_path}: {report.message_count} messages "
          f"({'rewritten' if report.rewritten else 'complete, metadata.yaml rebuilt'})")
    if report.rewritten:
        print(f"ignored the last {report.unread_bytes} bytes "
              f"({report.error or 'a summary section without footer'})")
        if report.damaged_copy:
            print(f"original kept as {report.damaged_copy}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
