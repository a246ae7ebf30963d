"""diagnostic_msgs status messages, built one way for every node of the contract.

``sim_status``, ``controller_status`` and ``iteration_summary`` are each a
``DiagnosticArray`` of one ``DiagnosticStatus`` whose values are strings
(:mod:`pm_description.interface` lists the keys).
"""

from __future__ import annotations

from typing import Any, Iterable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from .stamps import set_stamp

__all__ = ["diagnostic_array"]


def diagnostic_array(stamp_ns: int, name: str, hardware_id: str, level: int, message: str,
                     values: Iterable[tuple[str, Any]]) -> DiagnosticArray:
    """Return a DiagnosticArray of one status; each value becomes ``str(value)``.

    ``level`` is a DiagnosticStatus level as an integer
    (:data:`pm_description.interface.LEVEL_OK`, ``LEVEL_WARN``, ``LEVEL_ERROR``).
    """
    status = DiagnosticStatus()
    status.name = name
    status.hardware_id = hardware_id
    status.level = bytes((level,))
    status.message = message
    status.values = [KeyValue(key=key, value=value if isinstance(value, str) else str(value))
                     for key, value in values]
    msg = DiagnosticArray()
    set_stamp(msg.header.stamp, stamp_ns)
    msg.status = [status]
    return msg
