"""Bag messages decoded into rclpy's generated message classes (a ROS module).

The same calls as :mod:`pm_bag.decode`, with ``backend="rclpy"`` as the
default: :func:`iter_decoded` and :func:`deserialize_cdr` give instances of
the types' Python message classes (their packages must be installed).
``backend="rosbags"`` (or any :class:`pm_bag.decode.Decoder`) still works.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mcap.records import Schema
from rclpy.serialization import deserialize_message

from pm_ros_common.serialization import message_class

from . import decode
from .decode import DecodedBagMessage, Decoder

__all__ = ["RclpyDecoder", "deserialize_cdr", "iter_decoded"]


class RclpyDecoder:
    """Decodes CDR with rclpy into the generated message classes."""

    def prepare(self, type_name: str, schema: Schema | None) -> None:
        """Look the message class up, so that a missing package fails before any message."""
        message_class(type_name)

    def decode(self, data: bytes, type_name: str) -> Any:
        """Return the rclpy message the CDR ``data`` of ``type_name`` holds."""
        return deserialize_message(data, message_class(type_name))


RCLPY_DECODER = RclpyDecoder()


def _decoder(backend: str | Decoder) -> Decoder:
    return RCLPY_DECODER if backend == "rclpy" else decode.decoder_for(backend)


def deserialize_cdr(data: bytes, type_name: str, *, backend: str | Decoder = "rclpy") -> Any:
    """Return the CDR bytes of ``type_name`` decoded (default: the rclpy message class)."""
    return _decoder(backend).decode(data, type_name)


def iter_decoded(bag: Path | str, topics: Iterable[str] | str | None = None, *,
                 backend: str | Decoder = "rclpy") -> Iterator[DecodedBagMessage]:
    """Yield :func:`pm_bag.decode.iter_decoded`'s messages, decoded with rclpy by default."""
    return decode.iter_decoded(bag, topics, backend=_decoder(backend))
