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
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

__all__ = ["CdrTemplate", "tee", "read_joint_state", "read_fluid_pressure", "read_stamp",
           "joint_names_bytes", "find_double", "find_time", "TrajectoryColumns",
           "read_joint_trajectory", "write_joint_trajectory", "is_little_endian"]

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


def is_little_endian(data: bytes) -> bool:
    """Return True for bytes with the little-endian CDR encapsulation (``00 01``)."""
    return data[:2] == _LITTLE_ENDIAN


@dataclass(frozen=True)
class TrajectoryColumns:
    """A trajectory_msgs/JointTrajectory read column-wise from its CDR bytes.

    Per point ``i``: ``time_from_start_ns[i]``; for ``positions``, ``velocities``
    and ``accelerations`` the number of values (``*_count[i]``) and the first
    value (``*_first[i]``, NaN when there is none).  Efforts are skipped.
    """

    stamp_ns: int
    joint_names: list[str]
    time_from_start_ns: np.ndarray
    positions_count: np.ndarray
    positions_first: np.ndarray
    velocities_count: np.ndarray
    velocities_first: np.ndarray
    accelerations_count: np.ndarray
    accelerations_first: np.ndarray


class _Truncated(Exception):
    """A CDR field runs past the end of the bytes (the message says which)."""


class _Reader:
    """Bounds-checked little-endian CDR reads from ``data`` (offsets absolute)."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.size = len(data)

    def need(self, at: int, count: int, what: str) -> None:
        if at + count > self.size:
            raise _Truncated(f"{what} at byte {at} needs {count} bytes; the message has "
                             f"{self.size}")

    def u32(self, at: int, what: str) -> tuple[int, int]:
        at = _align(at, 4)
        self.need(at, 4, what)
        return _U32.unpack_from(self.data, at)[0], at + 4

    def string(self, at: int, what: str) -> tuple[str, int]:
        length, at = self.u32(at, f"{what}'s length")
        self.need(at, length, f"{what} ({length} bytes)")
        raw = self.data[at:at + length]
        return raw.rstrip(b"\x00").decode("utf-8", errors="replace"), at + length

    def doubles(self, at: int, what: str) -> tuple[int, float, int]:
        """Return (count, first value or NaN, end) of a ``float64[]``."""
        count, at = self.u32(at, f"{what}'s count")
        if count == 0:    # an empty sequence has no alignment padding
            return 0, float("nan"), at
        at = _align(at, 8)
        self.need(at, 8 * count, f"{what} ({count} doubles)")
        return count, _F64.unpack_from(self.data, at)[0], at + 8 * count


_POINT_ARRAYS = ("positions", "velocities", "accelerations", "effort")
_MIN_POINT_BYTES = 4 * len(_POINT_ARRAYS) + 8   # four empty sequences and a Duration


def _read_point(reader: _Reader, at: int, index: int
                ) -> tuple[list[int], list[float], list[int], int, int]:
    """Read point ``index`` from ``at``: counts, first values, their offsets, tfs offset, end."""
    counts, firsts, offsets = [], [], []
    for name in _POINT_ARRAYS:
        count, first, end = reader.doubles(at, f"point {index}'s {name}")
        counts.append(count)
        firsts.append(first)
        offsets.append(end - 8 * count if count else -1)
        at = end
    at = _align(at, 4)
    reader.need(at, 8, f"point {index}'s time_from_start")
    return counts, firsts, offsets, at, at + 8


def read_joint_trajectory(data: bytes) -> TrajectoryColumns | str:
    """Read a little-endian CDR trajectory_msgs/JointTrajectory, or say why it is none.

    Every length is checked against the bytes before it is used (a truncated or
    hostile message gives the reason, naming the field and the byte, never an
    exception or an allocation the bytes do not back).  Trailing bytes after the
    message are ignored, as rclpy's deserializer ignores them.  The points are
    read with numpy when they all have one position, velocity and acceleration
    and no effort (every ``reference_trajectory`` pm_reference sends: the
    offsets repeat every two points); other points are read one by one.
    """
    if not is_little_endian(data):
        return (f"{len(data)} bytes without the little-endian CDR encapsulation 00 01 "
                f"(starts {bytes(data[:4]).hex(' ')})")
    reader = _Reader(data)
    try:
        reader.need(4, 8, "header.stamp")
        sec, nanosec = _I32_U32.unpack_from(data, 4)
        _, at = reader.string(12, "header.frame_id")
        names_count, at = reader.u32(at, "joint_names' count")
        if 4 * names_count > reader.size - at:
            raise _Truncated(f"joint_names' count {names_count} at byte {at - 4} needs at "
                             f"least {4 * names_count} bytes; {reader.size - at} remain")
        names = []
        for i in range(names_count):
            name, at = reader.string(at, f"joint_names[{i}]")
            names.append(name)
        points, at = reader.u32(at, "points' count")
        if _MIN_POINT_BYTES * points > reader.size - at:
            raise _Truncated(f"points' count {points} at byte {at - 4} needs at least "
                             f"{_MIN_POINT_BYTES * points} bytes; {reader.size - at} remain")
        columns = (_read_uniform_points(reader, at, points)
                   or _read_points_one_by_one(reader, at, points))
    except _Truncated as exc:
        return f"{len(data)} bytes that are no JointTrajectory: {exc}"
    return TrajectoryColumns(sec * 1_000_000_000 + nanosec, names, *columns)


def _read_points_one_by_one(reader: _Reader, at: int, points: int) -> tuple[np.ndarray, ...]:
    tfs = np.empty(points, dtype=np.int64)
    counts = np.empty((points, 3), dtype=np.int64)
    firsts = np.empty((points, 3))
    for i in range(points):
        point_counts, point_firsts, _, tfs_at, at = _read_point(reader, at, i)
        counts[i] = point_counts[:3]
        firsts[i] = point_firsts[:3]
        sec, nanosec = _I32_U32.unpack_from(reader.data, tfs_at)
        tfs[i] = sec * 1_000_000_000 + nanosec
    return (tfs, counts[:, 0], firsts[:, 0], counts[:, 1], firsts[:, 1], counts[:, 2],
            firsts[:, 2])


def _read_uniform_points(reader: _Reader, at: int, points: int
                         ) -> tuple[np.ndarray, ...] | None:
    """Read ``points`` points of counts (1, 1, 1, 0) with numpy; None if they are not all so.

    Two consecutive points span a multiple of 8 bytes (alignment is periodic), so
    point ``i`` starts at ``start(i % 2) + (i // 2) * pair``; all counts are
    checked at those offsets: the first point that differs sits where expected
    (the points before it are uniform), so a mixed message is never misread.
    """
    if points < 2:
        return None
    layouts = []
    start = at
    for i in range(2):
        counts, _, offsets, tfs_at, end = _read_point(reader, start, i)
        if counts != [1, 1, 1, 0]:
            return None
        layouts.append((start, offsets[:3], tfs_at))
        start = _align(end, 4)
    pair = start - at
    last_end = layouts[(points - 1) % 2][2] + ((points - 1) // 2) * pair + 8
    if pair % 8 or last_end > reader.size:
        return None
    # Every offset is 4-aligned (CDR alignment is relative to byte 4, 4 and 8 are powers
    # of two) and every double's offset is 4 more than a multiple of 8.
    data = reader.data
    words = np.frombuffer(data, dtype="<u4", count=reader.size // 4)
    doubles = np.frombuffer(data, dtype="<f8", offset=4, count=(reader.size - 4) // 8)
    shift = (np.arange(points) // 2) * pair
    parity = np.arange(points) % 2

    def offsets_of(k: int) -> np.ndarray:    # field k of every point: a value's offset
        pick = np.array([layouts[0][1][k], layouts[1][1][k]])
        return pick[parity] + shift

    value_offsets = [offsets_of(k) for k in range(3)]
    starts = np.array([layouts[0][0], layouts[1][0]])[parity] + shift
    tfs_offsets = np.array([layouts[0][2], layouts[1][2]])[parity] + shift
    # The counts: positions' at the point's start, each later one 8 bytes after the value
    # before it (a count, padding to 8, one double), effort's right after accelerations'.
    count_at = (starts, value_offsets[0] + 8, value_offsets[1] + 8, value_offsets[2] + 8)
    expected = (1, 1, 1, 0)
    for where, want in zip(count_at, expected):
        if not np.all(words[where // 4] == want):
            return None
    seconds = words[tfs_offsets // 4].view(np.int32).astype(np.int64)
    tfs = seconds * 1_000_000_000 + words[tfs_offsets // 4 + 1].astype(np.int64)
    ones = np.ones(points, dtype=np.int64)
    x1, x2, acc = (doubles[(offsets - 4) // 8] for offsets in value_offsets)
    return tfs, ones, x1, ones, x2, ones, acc


def _string_bytes(text: str) -> bytes:
    raw = text.encode("utf-8") + b"\x00"
    return _U32.pack(len(raw)) + raw


def write_joint_trajectory(stamp_ns: int, frame_id: str, joint_names: Sequence[str],
                           time_from_start_ns: np.ndarray, positions: np.ndarray,
                           velocities: np.ndarray, accelerations: np.ndarray) -> bytes:
    """Return the CDR bytes of a trajectory_msgs/JointTrajectory of one-value points.

    Point ``i`` holds ``positions[i]``, ``velocities[i]``, ``accelerations[i]`` (one
    each), no effort, and ``time_from_start_ns[i]`` (signed: a negative Duration
    has a negative ``sec`` and ``0 <= nanosec < 1e9``, as rclpy writes it).  rclpy
    deserializes the bytes to that message (its own serializer leaves unset
    padding and slack after the message, so the bytes themselves differ); written
    with numpy, a ``reference_trajectory`` of 4,000 points takes about 1 ms,
    against 30-80 ms for building the message and serializing it.  The inverse of
    :func:`read_joint_trajectory` for such points.
    """
    tfs = np.asarray(time_from_start_ns, dtype=np.int64)
    columns = [np.asarray(c, dtype=np.float64) for c in (positions, velocities, accelerations)]
    points = len(tfs)
    if any(len(c) != points for c in columns):
        raise ValueError(f"{points} times_from_start but {[len(c) for c in columns]} values")
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    head = bytearray(_LITTLE_ENDIAN + b"\x00\x00" + _I32_U32.pack(sec, nanosec)
                     + _string_bytes(frame_id))
    for chunk in [_U32.pack(len(joint_names))] + [_string_bytes(n) for n in joint_names]:
        head += b"\x00" * (_align(len(head), 4) - len(head)) + chunk
    head += b"\x00" * (_align(len(head), 4) - len(head)) + _U32.pack(points)
    # A point's layout depends only on where it starts modulo 8 (relative to the origin):
    # lay out both cases once, then place each point by its start.
    layouts = {}
    for residue in (0, 4):
        offsets, cursor = [], _ORIGIN + residue
        for _array in range(3):        # count 1, padding to 8, one double
            count_at = _align(cursor, 4)
            value_at = _align(count_at + 4, 8)
            offsets.append((count_at - _ORIGIN - residue, value_at - _ORIGIN - residue))
            cursor = value_at + 8
        effort_at = _align(cursor, 4) - _ORIGIN - residue   # count 0: no padding after it
        layouts[residue] = (offsets, effort_at, effort_at + 4, effort_at + 12)
    starts = np.empty(points, dtype=np.int64)
    at = len(head)
    for i in range(points):
        starts[i] = at
        at += layouts[(at - _ORIGIN) % 8][3]
    buffer = bytearray(head + bytes(at - len(head)))
    words = np.frombuffer(buffer, dtype="<u4", count=at // 4)
    signed = words.view("<i4")
    doubles = np.frombuffer(buffer, dtype="<f8", offset=_ORIGIN, count=(at - _ORIGIN) // 8)
    tfs_sec, tfs_nanosec = np.divmod(tfs, 1_000_000_000)
    residues = (starts - _ORIGIN) % 8
    for residue, (offsets, effort_at, tfs_at, _length) in layouts.items():
        index = np.flatnonzero(residues == residue)
        base = starts[index]
        for (count_at, value_at), column in zip(offsets, columns):
            words[(base + count_at) // 4] = 1
            doubles[(base + value_at - _ORIGIN) // 8] = column[index]
        signed[(base + tfs_at) // 4] = tfs_sec[index]
        words[(base + tfs_at + 4) // 4] = tfs_nanosec[index]
    return bytes(buffer)
