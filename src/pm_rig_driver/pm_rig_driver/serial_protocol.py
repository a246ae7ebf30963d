r"""The rig's serial line protocol: framing, encoding, decoding, checksum.

Pure Python (no rclpy, no pyserial): the driver (:mod:`.driver_node`), the
serial backend (:mod:`.device`) and the board emulator (:mod:`.board_emulator`)
share it, and ``docs/rig.md`` is its specification.

A frame is one ASCII line::

    $<type>,<field>,...*<crc>\n

* ``<type>`` is one letter, fields are comma separated decimal integers (the
  fault text excepted); ``\r`` before ``\n`` is tolerated.
* ``<crc>`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,
  no final XOR) of the bytes between ``$`` and ``*``, as four upper-case hex
  digits (``binascii.crc_hqx(body, 0xFFFF)``).
* A line longer than :data:`MAX_LINE` bytes, without ``$`` ... ``*``, with a
  bad checksum, an unknown type or fields that do not parse is dropped and
  counted; the next ``\n`` resynchronises.

Integer units (a microcontroller needs no floating point): positions in nm,
velocities in nm/s, pressures in Pa (absolute), times in ms.

Board -> PC:

* ``$S,<counter>,<x1_nm>,<x2_nm_per_s>,<pressure_pa>,<flags>`` -- one sample
  per sample period; ``counter`` counts samples from board start (wraps at
  2**32); ``flags``: :data:`FLAG_FAULT` (a board fault holds the safe
  pressure), :data:`FLAG_TIMEOUT` (no command for the board's command timeout:
  it holds its safe pressure), :data:`FLAG_WAITING` (no command yet since
  start).
* ``$H,<protocol>,<rate_hz>,<timeout_ms>,<safe_pa>,<min_pa>,<max_pa>`` --
  hello: the reply to ``$I``.
* ``$F,<code>,<text>`` -- a fault (``code`` > 0) at once when it occurs and
  every second while it lasts; ``code`` 0: the fault has cleared.

PC -> board:

* ``$P,<counter>,<pressure_pa>`` -- the pressure to hold from the next
  sample on, answering sample ``counter``.
* ``$I`` -- ask for the hello.
"""

from __future__ import annotations

import binascii
from dataclasses import dataclass

__all__ = [
    "PROTOCOL_VERSION", "MAX_LINE", "COUNTER_MODULUS", "FLAG_FAULT", "FLAG_TIMEOUT",
    "FLAG_WAITING", "NM_PER_M", "Sample", "Hello", "Fault", "Command", "InfoRequest",
    "FrameError", "ChecksumError", "crc16", "frame", "encode_sample", "encode_hello",
    "encode_fault", "encode_command", "encode_info_request", "decode", "LineSplitter",
    "counter_delta",
]

PROTOCOL_VERSION = 1
#: Longest valid line, in bytes, ``\n`` included.
MAX_LINE = 96
COUNTER_MODULUS = 1 << 32
FLAG_FAULT = 1
FLAG_TIMEOUT = 2
FLAG_WAITING = 4
NM_PER_M = 1e9


class FrameError(ValueError):
    """A line that is not a valid frame (syntax, type, fields, length)."""


class ChecksumError(FrameError):
    """A well-formed line whose CRC does not match its body."""


@dataclass(frozen=True)
class Sample:
    counter: int
    position_nm: int
    velocity_nm_per_s: int
    pressure_pa: int
    flags: int

    @property
    def position(self) -> float:
        return self.position_nm / NM_PER_M

    @property
    def velocity(self) -> float:
        return self.velocity_nm_per_s / NM_PER_M


@dataclass(frozen=True)
class Hello:
    protocol: int
    rate_hz: int
    timeout_ms: int
    safe_pa: int
    min_pa: int
    max_pa: int


@dataclass(frozen=True)
class Fault:
    code: int
    text: str


@dataclass(frozen=True)
class Command:
    counter: int
    pressure_pa: int


@dataclass(frozen=True)
class InfoRequest:
    pass


def crc16(body: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``body`` (check value of b'123456789': 0x29B1)."""
    return binascii.crc_hqx(body, 0xFFFF)


def frame(body: str | bytes) -> bytes:
    r"""Return the frame ``$body*CRC\n`` of a body such as ``'P,12,338536'``."""
    raw = body.encode("ascii") if isinstance(body, str) else bytes(body)
    return b"$%s*%04X\n" % (raw, crc16(raw))


def encode_sample(counter: int, position_m: float, velocity_m_per_s: float,
                  pressure_pa: float, flags: int = 0) -> bytes:
    return frame("S,%d,%d,%d,%d,%d" % (counter % COUNTER_MODULUS, round(position_m * NM_PER_M),
                                       round(velocity_m_per_s * NM_PER_M), round(pressure_pa),
                                       flags))


def encode_hello(rate_hz: int, timeout_ms: int, safe_pa: float, min_pa: float, max_pa: float,
                 protocol: int = PROTOCOL_VERSION) -> bytes:
    return frame("H,%d,%d,%d,%d,%d,%d" % (protocol, rate_hz, timeout_ms, round(safe_pa),
                                          round(min_pa), round(max_pa)))


def encode_fault(code: int, text: str) -> bytes:
    clean = "".join(c if 32 <= ord(c) < 127 and c not in "$*," else " " for c in text)
    return frame(f"F,{int(code)},{clean[:48]}")


def encode_command(counter: int, pressure_pa: float) -> bytes:
    return frame("P,%d,%d" % (counter % COUNTER_MODULUS, round(pressure_pa)))


def encode_info_request() -> bytes:
    return frame("I")


def _ints(fields: list[bytes], n: int, kind: str) -> list[int]:
    if len(fields) != n:
        raise FrameError(f"{kind} frame has {len(fields)} fields, expected {n}")
    try:
        return [int(f) for f in fields]
    except ValueError:
        raise FrameError(f"{kind} frame has a non-integer field: {fields!r}") from None


def decode(line: bytes) -> Sample | Hello | Fault | Command | InfoRequest:
    r"""Decode one line (with or without its ``\n``); raise :class:`FrameError` if invalid."""
    if len(line) > MAX_LINE:
        raise FrameError(f"line of {len(line)} bytes is longer than {MAX_LINE}")
    line = line.rstrip(b"\r\n")
    if not line.startswith(b"$"):
        raise FrameError("line does not start with '$'")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star - 1 != 4:
        raise FrameError("line has no '*' followed by 4 hex digits")
    body = line[1:star]
    try:
        crc = int(line[star + 1:], 16)
    except ValueError:
        raise FrameError("checksum is not hex") from None
    if crc != crc16(body):
        raise ChecksumError(f"checksum {crc:04X} != {crc16(body):04X}")
    fields = body.split(b",")
    kind = fields[0]
    rest = fields[1:]
    if kind == b"S":
        c, x1, x2, p, flags = _ints(rest, 5, "S")
        if not 0 <= c < COUNTER_MODULUS:
            raise FrameError(f"sample counter {c} out of range")
        return Sample(c, x1, x2, p, flags)
    if kind == b"P":
        c, p = _ints(rest, 2, "P")
        return Command(c % COUNTER_MODULUS, p)
    if kind == b"H":
        return Hello(*_ints(rest, 6, "H"))
    if kind == b"F":
        if len(rest) != 2:
            raise FrameError(f"F frame has {len(rest)} fields, expected 2")
        (code,) = _ints(rest[:1], 1, "F")
        return Fault(code, rest[1].decode("ascii", "replace"))
    if kind == b"I" and not rest:
        return InfoRequest()
    raise FrameError(f"unknown frame type {kind!r}")


class LineSplitter:
    r"""Cut a byte stream into lines; an overlong line is discarded up to its ``\n``.

    ``feed(data)`` returns the complete lines (with ``\n``) and counts the
    overlong ones in ``overlong``.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self._buf = bytearray()
        self._max = max_line
        self._skipping = False
        self.overlong = 0

    def reset(self) -> None:
        self._buf.clear()
        self._skipping = False

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        lines: list[bytes] = []
        start = 0
        while True:
            end = buf.find(b"\n", start)
            if end < 0:
                break
            if self._skipping:
                self._skipping = False
            elif end + 1 - start > self._max:
                self.overlong += 1
            else:
                lines.append(bytes(buf[start:end + 1]))
            start = end + 1
        del buf[:start]
        if len(buf) > self._max:
            if not self._skipping:
                self.overlong += 1
            self._skipping = True
            buf.clear()
        return lines


def counter_delta(new: int, old: int) -> int:
    """Return ``new - old`` for 32-bit wrapping counters, in ``[-2**31, 2**31)``."""
    d = (new - old) % COUNTER_MODULUS
    return d - COUNTER_MODULUS if d >= COUNTER_MODULUS // 2 else d
