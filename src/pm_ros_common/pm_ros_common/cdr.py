"""The loop's messages as CDR bytes, without rclpy's per-message conversion.

rclpy turns a Python message into C and then CDR on every ``publish`` (17 us for
``controller_state``'s labelled JointState on this VM) and back on every
receive.  A node that publishes the same message layout at 1 kHz can instead
serialize it once at start-up (with rclpy) into a template, patch the stamp and
the values in place, and publish the bytes (4 us); a reader can pick the few
values it needs out of the bytes.  Pure Python (struct), no rclpy: tested
against rclpy's own serializer in tests/ros/test_cdr.py.

Only little-endian CDR (encapsulation ``00 01``, what every DDS on x86/ARM
writes) is read on the fast path; anything else makes :func:`read_joint_state`
return None, and the caller falls back to rclpy's deserializer.
"""

from __future__ import annotations

import struct
from typing import Callable, Sequence

__all__ = ["CdrTemplate", "tee", "read_joint_state", "read_fluid_pressure", "read_stamp",
           "joint_names_bytes", "find_double", "find_time"]

_ORIGIN = 4                       # CDR alignment is relative to the end of the encapsulation
_LITTLE_ENDIAN = b"\x00\x01"
_U32 = struct.Struct("<I")
_I32_U32 = struct.Struct("<iI")
_F64 = struct.Struct("<d")


def _align(offset: int, size: int) -> int:
    return _ORIGIN + (-(-(offset - _ORIGIN) // size)) * size


def find_double(data: bytes, marker: float) -> int:
    """Return the offset of the one little-endian double equal to ``marker`` in ``data``."""
    packed = _F64.pack(marker)
    at = data.find(packed)
    if at < 0 or data.find(packed, at + 1) >= 0:
        raise ValueError(f"marker {marker!r} not found exactly once in the serialized message")
    return at


def find_time(data: bytes, sec: int, nanosec: int) -> int:
    """Return the offset of the one Time/Duration ``(sec, nanosec)`` in ``data``.

    Time and Duration are the builtin_interfaces messages.
    """
    packed = _I32_U32.pack(sec, nanosec)
    at = data.find(packed)
    if at < 0 or data.find(packed, at + 1) >= 0:
        raise ValueError(f"time marker ({sec}, {nanosec}) not found exactly once in the "
                         "serialized message")
    return at


def read_stamp(data: bytes) -> int | None:
    """Return the header stamp (ns) of a little-endian CDR message with a std_msgs/Header first."""
    if data[:2] != _LITTLE_ENDIAN or len(data) < 12:
        return None
    sec, nanosec = _I32_U32.unpack_from(data, 4)
    return sec * 1_000_000_000 + nanosec


class CdrTemplate:
    """A serialized message whose stamp and some doubles are patched per sample.

    ``data`` is rclpy's serialization of a message of the final layout (names,
    frame_id and array lengths fixed) with distinct marker values in the fields to
    patch; ``offsets`` are where those doubles sit (:func:`find_double`).  Every
    std_msgs/Header message starts with the stamp at offset 4 (sec) and 8
    (nanosec).
    """

    def __init__(self, data: bytes, offsets: Sequence[int], duration_offset: int | None = None
                 ) -> None:
        if data[:2] != _LITTLE_ENDIAN:
            raise ValueError("CdrTemplate needs little-endian CDR")
        self._buffer = bytearray(data)
        self._duration_offset = duration_offset
        self._offsets = tuple(offsets)
        contiguous = all(b - a == 8 for a, b in zip(self._offsets, self._offsets[1:]))
        self._block = struct.Struct(f"<{len(self._offsets)}d") if contiguous and offsets else None

    def pack(self, stamp_ns: int, values: Sequence[float]) -> bytes:
        """Return the message with this stamp and these values (in ``offsets`` order), as bytes."""
        buffer = self._buffer
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        _I32_U32.pack_into(buffer, 4, sec, nanosec)
        if self._block is not None:
            self._block.pack_into(buffer, self._offsets[0], *values)
        else:
            for offset, value in zip(self._offsets, values):
                _F64.pack_into(buffer, offset, value)
        return bytes(buffer)

    def pack_with_duration(self, stamp_ns: int, values: Sequence[float], duration_ns: int
                           ) -> bytes:
        """Pack as :meth:`pack` does, and the Duration at ``duration_offset`` too.

        ``sec`` may be negative; ``nanosec`` is in [0, 1e9), as builtin_interfaces/Duration
        has it.
        """
        assert self._duration_offset is not None
        _I32_U32.pack_into(self._buffer, self._duration_offset,
                           *divmod(duration_ns, 1_000_000_000))
        return self.pack(stamp_ns, values)

    def pack1(self, stamp_ns: int, value: float) -> bytes:
        """Pack as :meth:`pack` does, for a template with one double (no sequence to unpack)."""
        buffer = self._buffer
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        _I32_U32.pack_into(buffer, 4, sec, nanosec)
        _F64.pack_into(buffer, self._offsets[0], value)
        return bytes(buffer)


def joint_names_bytes(names: Sequence[str]) -> bytes:
    """Return the CDR of a one-element ``string[]`` up to its terminating NUL.

    No padding: writers leave padding bytes undefined, Fast DDS among them.
    """
    if len(names) != 1:
        raise ValueError(f"joint_names_bytes takes one name, got {list(names)!r}")
    raw = names[0].encode() + b"\x00"
    return _U32.pack(1) + _U32.pack(len(raw)) + raw


def read_joint_state(data: bytes, names: bytes) -> tuple[int, float, float] | None:
    """Return ``(stamp_ns, position[0], velocity[0])`` of a one-joint sensor_msgs/JointState.

    ``names`` is :func:`joint_names_bytes` of the expected joint name.  None when
    the bytes are not that shape exactly (big-endian, other names, not one
    position and one velocity, truncated):
    the caller then deserializes with rclpy and applies its full checks.
    """
    try:
        if data[:2] != _LITTLE_ENDIAN:
            return None
        sec, nanosec = _I32_U32.unpack_from(data, 4)
        (frame_len,) = _U32.unpack_from(data, 12)
        at = _align(16 + frame_len, 4)
        end = _align(at + len(names), 4)
        if data[at:at + len(names)] != names:
            return None
        (count,) = _U32.unpack_from(data, end)
        if count != 1:
            return None
        at = _align(end + 4, 8)
        (x1,) = _F64.unpack_from(data, at)
        (count,) = _U32.unpack_from(data, at + 8)
        if count != 1:
            return None
        (x2,) = _F64.unpack_from(data, _align(at + 12, 8))
    except struct.error:
        return None
    return sec * 1_000_000_000 + nanosec, x1, x2


def read_fluid_pressure(data: bytes) -> tuple[int, float] | None:
    """Return ``(stamp_ns, fluid_pressure)`` of a little-endian sensor_msgs/FluidPressure.

    None when the bytes are not that shape (then decode with rclpy).
    """
    try:
        if data[:2] != _LITTLE_ENDIAN:
            return None
        sec, nanosec = _I32_U32.unpack_from(data, 4)
        (frame_len,) = _U32.unpack_from(data, 12)
        (pressure,) = _F64.unpack_from(data, _align(16 + frame_len, 8))
    except struct.error:
        return None
    return sec * 1_000_000_000 + nanosec, pressure


def tee(first: Callable[[bytes], None], then: Callable[[bytes], None]
        ) -> Callable[[bytes], None]:
    """Return a function giving its bytes to ``first``, then ``then`` (a publish, a hand-off)."""
    def both(data: bytes) -> None:
        first(data)
        then(data)
    return both
