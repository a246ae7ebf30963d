"""Bag messages decoded into Python objects with rosbags' type store (no rclpy).

:func:`iter_decoded` is :func:`pm_bag.reader.read_bag` with each message
decoded; :func:`deserialize_cdr` decodes one CDR buffer.  The default back-end
is rosbags' Jazzy type store, with types it lacks registered from the bag's
own schemas; any object with the :class:`Decoder` methods may be passed as
``backend`` instead.  Decoding into rclpy's generated message classes is
:mod:`pm_bag.rclpy_decode` (a ROS module: it imports rclpy).
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, NamedTuple, Protocol

from mcap.records import Schema

from .reader import iter_with_schemas

__all__ = [
    "DecodedBagMessage",
    "Decoder",
    "RosbagsDecoder",
    "decoder_for",
    "deserialize_cdr",
    "iter_decoded",
    "jazzy_typestore",
]


class DecodedBagMessage(NamedTuple):
    """One message decoded into a Python object."""

    topic: str
    type_name: str
    log_time_ns: int
    message: Any


class Decoder(Protocol):
    """What :func:`iter_decoded` needs of a decoding back-end."""

    def prepare(self, type_name: str, schema: Schema | None) -> None:
        """Get ready to decode ``type_name`` (once per type, before its first message)."""

    def decode(self, data: bytes, type_name: str) -> Any:
        """Return the message that the CDR ``data`` of ``type_name`` holds."""


@functools.lru_cache(maxsize=1)
def jazzy_typestore() -> Any:
    """Return rosbags' ROS 2 Jazzy type store (one per process)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class RosbagsDecoder:
    """Decodes CDR into rosbags' dataclasses; registers missing types from bag schemas."""

    def __init__(self, typestore: Any | None = None) -> None:
        self.typestore = typestore if typestore is not None else jazzy_typestore()

    def prepare(self, type_name: str, schema: Schema | None) -> None:
        """Register ``type_name`` (and its dependencies) from ``schema`` if the store lacks it."""
        if type_name in self.typestore.fielddefs or schema is None:
            return
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        text = schema.data.decode("utf-8")
        types = (get_types_from_msg(text, type_name) if schema.encoding == "ros2msg"
                 else get_types_from_idl(text))
        self.typestore.register(types)

    def decode(self, data: bytes, type_name: str) -> Any:
        """Return rosbags' dataclass of the CDR ``data`` of ``type_name``."""
        return self.typestore.deserialize_cdr(data, type_name)


@functools.lru_cache(maxsize=1)
def _default_rosbags_decoder() -> RosbagsDecoder:
    return RosbagsDecoder()


def decoder_for(backend: str | Decoder) -> Decoder:
    """Return the decoder a ``backend`` argument names (``"rosbags"``) or is."""
    if not isinstance(backend, str):
        return backend
    if backend == "rosbags":
        return _default_rosbags_decoder()
    if backend == "rclpy":
        raise ValueError("decoding with rclpy is pm_bag.rclpy_decode (a ROS module): use its "
                         "iter_decoded / deserialize_cdr, or pass backend=RclpyDecoder()")
    raise ValueError(f"decoding backend {backend!r} is not 'rosbags' or a Decoder")


def deserialize_cdr(data: bytes, type_name: str, *, backend: str | Decoder = "rosbags") -> Any:
    """Return the CDR bytes of ``type_name`` (``pkg/msg/Type``) decoded by ``backend``.

    ``"rosbags"`` gives rosbags' dataclasses (Jazzy store; the type must be in
    it or registered by an earlier :func:`iter_decoded`).
    """
    return decoder_for(backend).decode(data, type_name)


def iter_decoded(bag: Path | str, topics: Iterable[str] | str | None = None, *,
                 backend: str | Decoder = "rosbags") -> Iterator[DecodedBagMessage]:
    """Yield the messages of :func:`pm_bag.reader.read_bag`, each decoded by ``backend``.

    Messages come in log-time order.  Each type is prepared once before its
    first message; with rosbags, types missing from the Jazzy store are
    registered from the bag's schemas then.
    """
    decoder = decoder_for(backend)
    prepared: set[str] = set()
    for message, schema in iter_with_schemas(bag, topics, True):
        if message.type_name not in prepared:
            decoder.prepare(message.type_name, schema)
            prepared.add(message.type_name)
        yield DecodedBagMessage(message.topic, message.type_name, message.log_time_ns,
                                decoder.decode(message.data, message.type_name))
