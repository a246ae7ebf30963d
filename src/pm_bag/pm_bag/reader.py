"""Reading a bag's MCAP: messages as CDR bytes, a summary, and the scan of truncated files.

:func:`read_bag` yields :class:`BagMessage` ``(topic, type, log_time_ns,
cdr_bytes)`` of a bag folder or ``.mcap`` file; :func:`bag_info` summarises
one.  A complete file is read through its summary (indexed); a file without
one (a writer that died) is read with mcap's streaming reader up to the first
incomplete record (:func:`scan_records`), so up to its last complete chunk.
"""

from __future__ import annotations

import dataclasses
import os
import struct
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any, NamedTuple

from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, DataEnd, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from .metadata import INT64_MAX
from .qos import parse_qos_yaml

__all__ = [
    "BagMessage",
    "ScanState",
    "bag_info",
    "iter_with_schemas",
    "mcap_file",
    "read_bag",
    "scan_records",
]


class BagMessage(NamedTuple):
    """One message as stored: still CDR bytes."""

    topic: str
    type_name: str
    log_time_ns: int
    data: bytes


def mcap_file(bag: Path | str) -> Path:
    """Return the MCAP file of a bag folder (``<name>_0.mcap`` or its one ``.mcap``) or file."""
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
class ScanState:
    """What a tolerant streaming scan learnt besides the records it yielded."""

    complete: bool = False  # the footer was reached
    error: str | None = None
    valid_bytes: int = 0  # offset up to which every record was read
    file_size: int = 0


def scan_records(handle: IO[bytes], state: ScanState) -> Iterator[Any]:
    """Yield the mcap records in file order, through the streaming reader, stopping at damage.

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
    """Return the file's summary, or None when it has no footer/summary (e.g. truncated)."""
    try:
        summary = reader.get_summary()
    except (McapError, EOFError, struct.error, ValueError, OSError):
        return None
    if summary is None or summary.statistics is None:
        return None
    return summary


def iter_with_schemas(bag: Path | str, topics: Iterable[str] | str | None = None,
                      log_time_order: bool = True,
                      ) -> Iterator[tuple[BagMessage, Schema | None]]:
    """Yield each message of :func:`read_bag` with its MCAP schema (None if it has none)."""
    path = mcap_file(bag)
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
        for record in scan_records(handle, ScanState()):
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
    for message, _schema in iter_with_schemas(bag, topics, log_time_order):
        yield message


def bag_info(bag: Path | str) -> dict[str, Any]:
    """Return the topics, types, counts, time range and metadata records of a bag's MCAP.

    Keys: ``path``, ``complete`` (summary present), ``profile``, ``library``,
    ``message_count``, ``start_time_ns``/``end_time_ns`` (None when empty),
    ``duration_ns``, ``topics`` (name -> ``type``, ``message_count``,
    ``message_encoding``, ``schema_encoding``, ``offered_qos_profiles``,
    ``type_description_hash``), ``metadata`` (record name -> its last record's
    data) and, for damaged files, ``error`` and ``valid_bytes``.
    """
    path = mcap_file(bag)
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
        state = ScanState()
        header = None
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        counts = {}
        metadata = {}
        first, last = INT64_MAX, 0
        for record in scan_records(handle, state):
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
    """Return :func:`bag_info`'s dict from what the summary or the scan found."""
    topics: dict[str, dict[str, Any]] = {}
    for cid, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        entry = topics.setdefault(channel.topic, {
            "type": schema.name if schema else "",
            "message_count": 0,
            "message_encoding": channel.message_encoding,
            "schema_encoding": schema.encoding if schema else "",
            "offered_qos_profiles": parse_qos_yaml(
                channel.metadata.get("offered_qos_profiles", "")),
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
