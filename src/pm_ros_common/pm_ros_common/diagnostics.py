"""diagnostic_msgs status messages, built one way for every node of the contract.

``sim_status``, ``controller_status`` and ``iteration_summary`` are each a
``DiagnosticArray`` of one ``DiagnosticStatus`` whose values are strings
(:mod:`pm_description.interface` lists the keys).
"""

from __future__ import annotations

from typing import Any, Iterable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from .stamps import set_stamp

__all__ = ["OK", "WARN", "ERROR", "STALE", "diagnostic_array"]

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE


def diagnostic_array(stamp_ns: int, name: str, hardware_id: str, level: Any, message: str,
                     values: Iterable[tuple[str, Any]]) -> DiagnosticArray:
    """Return a DiagnosticArray of one status; each value becomes ``str(value)``.

    ``level`` is one of :data:`OK`, :data:`WARN`, :data:`ERROR`, :data:`STALE`
    (a ``bytes`` of one byte, as the message field holds it).
    """
    status = DiagnosticStatus()
    status.name = name
    status.hardware_id = hardware_id
    status.level = level
    status.message = message
    status.values = [KeyValue(key=key, value=value if isinstance(value, str) else str(value))
                     for key, value in values]
    msg = DiagnosticArray()
    set_stamp(msg.header.stamp, stamp_ns)
    msg.status = [status]
    return msg
