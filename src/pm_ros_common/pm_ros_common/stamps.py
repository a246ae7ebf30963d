"""builtin_interfaces Time/Duration <-> integer nanoseconds (pure: no rclpy).

Works on any object with ``sec`` and ``nanosec`` attributes (rclpy's message
classes, rosbags' dataclasses).
"""

from __future__ import annotations

from typing import Any

from pm_description.interface import NANOSECONDS_PER_SECOND

__all__ = ["stamp_ns", "set_stamp"]


def stamp_ns(stamp: Any) -> int:
    """Return a builtin_interfaces/Time (or Duration) as integer nanoseconds."""
    return stamp.sec * NANOSECONDS_PER_SECOND + stamp.nanosec


def set_stamp(stamp: Any, ns: int) -> None:
    """Write integer nanoseconds into a Time/Duration in place (floor division: nanosec >= 0)."""
    sec, nanosec = divmod(ns, NANOSECONDS_PER_SECOND)
    stamp.sec = sec
    stamp.nanosec = nanosec
