"""The logger a pure core reports to (pure: no rclpy).

An rclpy node's logger has these methods; a test passes a recorder of its own.
The supervisor and the rig link take one, so they log without importing rclpy.
"""

from __future__ import annotations

from typing import Any, Protocol

__all__ = ["Log"]


class Log(Protocol):
    """Where a pure core's log lines go (an rclpy logger, or a test's recorder)."""

    def info(self, message: str) -> Any: ...

    def warning(self, message: str) -> Any: ...

    def error(self, message: str) -> Any: ...
