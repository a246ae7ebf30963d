"""The rosbag2 bag writer: a folder with ``metadata.yaml`` and one chunked MCAP file.

A bag is a folder ``bags/<trial>/`` holding ``metadata.yaml`` and
``<trial>_0.mcap``, laid out as Jazzy's ``ros2 bag record -s mcap`` lays it
out, so that ``ros2 bag info`` / ``ros2 bag play``, the ``rosbags`` library
and Foxglove read it.  What is written, and the rosbag2 source it mirrors:

* MCAP header: profile ``ros2``; library :data:`LIBRARY` (this package and
  mcap-python).
* One schema per message type (:func:`pm_bag.schema.message_definition`).
* One channel per topic: message encoding ``cdr``; metadata
  ``offered_qos_profiles`` (:func:`pm_bag.qos.qos_yaml`) and
  ``topic_type_hash`` (``RIHS01_...``) -- ``MCAPStorage::create_topic`` with
  ``serialize_rclcpp_qos_vector``.
* ``rosbag2`` metadata records at open and at close, and metadata.yaml at
  close (:mod:`pm_bag.metadata`).

Robustness
----------
The MCAP is chunked (256 KiB by default, chunk CRCs on) and written through
unbuffered ``os.write``: every finished chunk is in the kernel at once, so a
writer killed with SIGKILL leaves a file that is readable up to its last
complete chunk (the chunk under construction is lost; metadata records written
with :meth:`Rosbag2Writer.add_metadata` are written at once and survive;
:func:`pm_bag.recovery.recover` makes such a file whole).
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
"""

from __future__ import annotations

import atexit
import operator
import os
import signal
import sys
import threading
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY_IDENTIFIER
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from .metadata import (
    DEFAULT_ROS_DISTRO,
    INT64_MAX,
    ROSBAG2_METADATA_RECORD,
    SERIALIZATION_FORMAT,
    TopicRecord,
    bag_metadata,
    write_metadata_yaml,
)
from .qos import qos_profiles, qos_yaml
from .schema import TYPE_NAME_RE, message_definition, type_description_hash
from .yaml_style import dump_yaml

__all__ = [
    "BagClosedError",
    "DEFAULT_CHUNK_SIZE",
    "LIBRARY",
    "MCAP_PROFILE",
    "Rosbag2Writer",
    "UnbufferedSink",
    "UnknownTopicError",
    "new_mcap_writer",
]

MCAP_PROFILE = "ros2"
#: Chunk size: small enough that a crash loses little, large enough for few syscalls.
DEFAULT_CHUNK_SIZE = 256 * 1024
_FORMAT_VERSION = "1"
#: The MCAP header's ``library``: this package's writer and mcap-python.
LIBRARY = f"pm_bag/{_FORMAT_VERSION}; {MCAP_LIBRARY_IDENTIFIER}"
_UINT64_MAX = 2**64 - 1
_UINT32_MAX = 2**32 - 1


class BagClosedError(RuntimeError):
    """The writer was closed; nothing more can be written to it."""


class UnknownTopicError(KeyError):
    """``write`` was given a topic that ``add_topic`` never registered."""

    def __str__(self) -> str:  # KeyError would print the repr of its argument
        return str(self.args[0]) if self.args else ""


def _as_ints(**values: Any) -> tuple[int, ...]:
    """Return the values as ints (numpy integers welcome); TypeError names one that is not."""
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


class UnbufferedSink:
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
        """Do nothing: nothing is buffered here."""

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


def new_mcap_writer(sink: Any, chunk_size: int, compression: CompressionType,
                    chunk_crc: bool) -> McapWriter:
    """Return mcap's Writer as rosbag2_storage_mcap configures it (chunked, indexed)."""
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
        self._topics: list[TopicRecord] = []
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._counts: list[int] = [0]  # indexed by channel id (ids start at 1)
        self._first_log_ns = INT64_MAX
        self._last_log_ns = 0

        self._sink = UnbufferedSink(self.path)
        try:
            self._mcap = new_mcap_writer(self._sink, chunk_size, compression_type, chunk_crc)
            self._mcap.start(profile=MCAP_PROFILE, library=LIBRARY)
            self._mcap.add_metadata(ROSBAG2_METADATA_RECORD,
                                    {"serialized_metadata": dump_yaml(self._metadata())})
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
        """Return the messages written so far, per topic."""
        return {name: self._counts[cid] for name, cid in self._channel_ids.items()}

    def _check_open(self) -> None:
        if self._closed or self._close_requested:
            raise BagClosedError(f"bag {str(self.folder)!r} is closed")

    def _metadata(self) -> dict[str, Any]:
        counts = [self._counts[self._channel_ids[t.name]] for t in self._topics]
        return bag_metadata(self._topics, counts, self._first_log_ns, self._last_log_ns,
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
        if not isinstance(type_name, str) or not TYPE_NAME_RE.match(type_name):
            raise ValueError(f"message type must be of the form pkg/msg/Type, got {type_name!r}")
        profiles = qos_profiles(qos)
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
                    metadata={"offered_qos_profiles": qos_yaml(profiles),
                              "topic_type_hash": type_hash})
                self._topics.append(TopicRecord(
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
        """Write like :meth:`write`, by the channel id :meth:`add_topic` returned (no lookup)."""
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
                                        {"serialized_metadata": dump_yaml(metadata)})
                self._mcap.finish()
                self._sink.fsync()
            finally:
                self._sink.close()
                if self._atexit_registered:
                    self._atexit_registered = False
                    atexit.unregister(self._close_at_exit)
            # Only for a finished MCAP: without metadata.yaml the bag shows it needs recover().
            write_metadata_yaml(self.folder, metadata)
        finally:
            self._closing_thread = None

    def _close_at_exit(self) -> None:
        try:
            self.close()
        except Exception as err:  # never raise out of atexit
            print(f"pm_bag: closing {self.folder} at exit failed: {err}", file=sys.stderr)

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
