"""CDR bytes of rclpy messages, and message classes by rosidl name."""

from __future__ import annotations

import functools
import importlib
from typing import Any, Sequence

from rclpy.serialization import deserialize_message, serialize_message

from pm_description.trajectory import TrajectoryError

from .cdr import CdrTemplate, find_double, find_time, is_little_endian, read_joint_trajectory
from .reference_codec import columns_to_trajectory, message_to_trajectory

__all__ = ["serialize_exact", "deserialize_or_none", "decode_reference", "message_class",
           "cdr_template"]


def serialize_exact(msg: Any) -> bytes:
    """Return ``msg`` as CDR bytes of exactly its length.

    :class:`pm_ros_common.cdr.CdrTemplate` is built from these bytes.

    rclpy 7.1's ``serialize_message`` can return its buffer with stale bytes after the
    message (a JointState with empty trailing arrays: 8 of them); published raw, they
    would go on the wire, and strict readers (rosbags) refuse the message.  The exact
    length is the shortest prefix rclpy deserializes.
    """
    data = serialize_message(msg)
    kind = type(msg)
    cut = len(data)
    while cut > 4:
        try:
            deserialize_message(data[:cut - 1], kind)
        except Exception:  # noqa: BLE001 - rclpy raises RMWError (too short)
            break
        cut -= 1
    return data[:cut]


def deserialize_or_none(data: bytes, kind: Any) -> Any | None:
    """Return ``data`` decoded as a ``kind`` message, or None when the bytes are no such message.

    For the raw subscriptions: bytes from the wire are the sender's, and rclpy
    raises (an RMWError, a RuntimeError) on a payload its type support refuses
    -- a truncated message, a length field past the end.  The caller counts and
    drops it instead of letting the exception end the node.
    """
    try:
        return deserialize_message(data, kind)
    except RuntimeError:
        return None


def decode_reference(data: bytes, kind: Any) -> tuple[Any, Any, int, int] | str:
    """Return raw ``reference_trajectory`` bytes decoded (columns_to_trajectory), or why not.

    Little-endian CDR (what every DDS here writes) is read from the bytes with
    numpy (:func:`~pm_ros_common.cdr.read_joint_trajectory`: about 1 ms for
    4000 points where rclpy's deserializer and the per-point conversion took
    40-90 ms, bench/takeover.py); any other encapsulation goes through rclpy.
    Never raises: bytes that are no ``kind`` message, or a message the codec
    refuses, give the reason as a string, for the node to log and count.
    """
    try:
        if is_little_endian(data):
            columns = read_joint_trajectory(data)
            if isinstance(columns, str):
                return columns
            return columns_to_trajectory(columns)
        msg = deserialize_or_none(data, kind)
        if msg is None:
            return f"{len(data)} bytes that do not decode as a {kind.__name__} message"
        return message_to_trajectory(msg)
    except (TrajectoryError, ValueError) as exc:
        return str(exc)


def cdr_template(msg: Any, markers: Sequence[float],
                 duration_marker: tuple[int, int] | None = None) -> CdrTemplate:
    """Return the CDR template of ``msg`` whose patched fields hold the ``markers``.

    Set each field that changes per sample to a distinct marker value (a double
    that occurs nowhere else in the message), then call this once at start-up:
    the template's :meth:`~pm_ros_common.cdr.CdrTemplate.pack` writes the stamp
    and the values at the markers' offsets, in the order given.  A Duration
    field set to ``duration_marker`` (sec, nanosec) is patched by
    :meth:`~pm_ros_common.cdr.CdrTemplate.pack_with_duration`.
    """
    data = serialize_exact(msg)
    duration_offset = None if duration_marker is None else find_time(data, *duration_marker)
    return CdrTemplate(data, [find_double(data, marker) for marker in markers], duration_offset)


@functools.lru_cache(maxsize=None)
def message_class(type_name: str) -> Any:
    """Return the Python class of a rosidl type name (``pkg/msg/Type``, ``pkg/srv/Type``).

    Raises :class:`LookupError` naming the type when its package is not installed.
    """
    parts = type_name.split("/")
    if len(parts) != 3 or not all(parts):
        raise LookupError(f"{type_name!r} is not a rosidl type name of the form pkg/msg/Type")
    package, namespace, name = parts
    try:
        return getattr(importlib.import_module(f"{package}.{namespace}"), name)
    except (ImportError, AttributeError) as err:
        raise LookupError(f"no Python message class for {type_name!r}: {err}") from err
