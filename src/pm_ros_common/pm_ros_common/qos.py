"""rclpy QoS profiles and message classes of the interface contract.

:mod:`pm_description.interface` holds the contract as plain data; this module
turns a :class:`~pm_description.interface.QosSpec` into a ``QoSProfile`` and a
rosidl type name into its Python class.
"""

from __future__ import annotations

import time
from typing import Any

from pm_description.interface import QosSpec, ServiceSpec, TopicSpec
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, \
    ReliabilityPolicy

from .serialization import message_class

__all__ = ["qos_profile", "with_liveliness", "msg_type", "srv_type", "unacknowledged"]

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE,
               "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
_HISTORY = {"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}


def qos_profile(spec: QosSpec | TopicSpec) -> QoSProfile:
    """Return the rclpy profile of a contract QoS spec (or of a topic's)."""
    q = spec.qos if isinstance(spec, TopicSpec) else spec
    return QoSProfile(reliability=_RELIABILITY[q.reliability], durability=_DURABILITY[q.durability],
                      history=_HISTORY[q.history], depth=q.depth)


def with_liveliness(profile: QoSProfile, lease_s: float) -> QoSProfile:
    """Return ``profile`` with automatic liveliness and a lease of ``lease_s``.

    A publisher offers it; a reader that asks for a lease at least as long
    learns of the writer's death within the writer's lease.  Other readers ask
    for none (infinite) and match any.
    """
    profile.liveliness = LivelinessPolicy.AUTOMATIC
    profile.liveliness_lease_duration = Duration(nanoseconds=int(round(lease_s * 1e9)))
    return profile


def msg_type(spec: TopicSpec) -> Any:
    """Return the Python message class of a topic, imported from its rosidl name."""
    return message_class(spec.type_name)


def srv_type(spec: ServiceSpec) -> Any:
    """Return the Python service class of a contract service, imported from its rosidl name."""
    return message_class(spec.type_name)


def unacknowledged(publishers: dict[str, Any], timeout_s: float) -> list[str]:
    """Wait until every reliable reader acknowledged what was published; return the laggards.

    A process that ends right after its last publish destroys its writers with
    samples a slow reader has not acknowledged yet, and those are lost (seen: a
    replay that lost its last messages on a loaded machine).  Best-effort writers
    return at once.  The names of the publishers still unacknowledged after
    ``timeout_s`` (shared by all) are returned.
    """
    deadline = time.monotonic() + timeout_s
    return [name for name, publisher in publishers.items()
            if not publisher.wait_for_all_acked(
                Duration(nanoseconds=int(max(0.0, deadline - time.monotonic()) * 1e9)))]
