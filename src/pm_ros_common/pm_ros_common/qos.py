"""rclpy QoS profiles and message classes of the interface contract.

:mod:`pm_description.interface` holds the contract as plain data; this module
turns a :class:`~pm_description.interface.QosSpec` into a ``QoSProfile`` and a
rosidl type name into its Python class.
"""

from __future__ import annotations

from typing import Any

from pm_description.interface import QosSpec, ServiceSpec, TopicSpec
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, \
    ReliabilityPolicy

from .serialization import message_class

__all__ = ["qos_profile", "with_liveliness", "msg_type", "srv_type"]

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
