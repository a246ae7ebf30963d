"""Device backends of the rig driver: a small interface and the serial backend.

The driver (:mod:`.driver_node`) talks to the board only through
:class:`Device`: ``open`` (connect, handshake, return the board's hello),
``read`` (the next sample or fault frame, or ``None`` after ``timeout``),
``write_pressure`` and ``close``.  A link that is lost (cable unplugged, board
reset, port gone) raises :class:`DeviceDisconnected` from any of them; the
driver then closes and reopens.  Frames that fail to decode are dropped and
counted in ``crc_errors`` / ``frame_errors`` by the backend.

:class:`SerialDevice` speaks :mod:`.serial_protocol` over pyserial.  Another
backend (e.g. a CAN or EtherCAT board) is any class with these methods,
selected with the driver parameter ``device.backend = 'package.module:Class'``;
it is constructed as ``Class(settings)`` with a :class:`DeviceSettings`.
"""

from __future__ import annotations

import errno
import importlib
import os
import select
import time
from dataclasses import dataclass
from typing import Callable, Protocol

import serial

from . import serial_protocol as proto

__all__ = ["Device", "DeviceError", "DeviceDisconnected", "DeviceSettings", "SerialDevice",
           "make_device"]


_READ_SLICE_S = 0.005   # pyserial's read timeout (the handshake does not use it)


class DeviceError(RuntimeError):
    """The board answered wrongly (no hello, wrong protocol): not fixed by reconnecting."""


class DeviceDisconnected(OSError):
    """The link is gone (port missing, cable unplugged, board reset)."""


@dataclass(frozen=True)
class DeviceSettings:
    port: str = "/dev/ttyACM0"
    baud: int = 921600
    hello_timeout: float = 1.0      # s to wait for the hello after $I


class Device(Protocol):
    crc_errors: int
    frame_errors: int

    def open(self) -> proto.Hello: ...

    def read(self, timeout: float) -> proto.Sample | proto.Fault | None: ...

    def write_pressure(self, counter: int, pressure_pa: float) -> None: ...

    def close(self) -> None: ...


class SerialDevice:
    """The line protocol of :mod:`.serial_protocol` on a serial port (pyserial)."""

    def __init__(self, settings: DeviceSettings) -> None:
        self.settings = settings
        self._port: serial.Serial | None = None
        self._splitter = proto.LineSplitter()
        self._lines: list[bytes] = []
        self._next = 0
        self.crc_errors = 0
        self.frame_errors = 0

    # --- the interface ---------------------------------------------------------------

    def open(self) -> proto.Hello:
        s = self.settings
        try:
            # A fixed read timeout: setting it per read makes pyserial reconfigure the port.
            port = serial.Serial(s.port, s.baud, timeout=_READ_SLICE_S, write_timeout=0.05,
                                 exclusive=True)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"cannot open {s.port}: {exc}") from None
        self._port = port
        self._splitter.reset()
        self._lines, self._next = [], 0
        try:
            port.reset_input_buffer()   # drop what queued up while nobody listened
            port.write(proto.encode_info_request())
            deadline = time.monotonic() + s.hello_timeout
            asked = time.monotonic()
            while True:
                now = time.monotonic()
                if now > deadline:
                    raise DeviceError(f"no hello ($H) from the board on {s.port} within "
                                      f"{s.hello_timeout:g} s of asking ($I)")
                if now - asked > 0.25:
                    port.write(proto.encode_info_request())
                    asked = now
                frame = self._next_frame(min(0.05, deadline - now), hello=True)
                if isinstance(frame, proto.Hello):
                    return frame
        except (serial.SerialException, OSError) as exc:
            self.close()
            raise DeviceDisconnected(f"{s.port}: {exc}") from None
        except DeviceError:
            self.close()
            raise

    def read(self, timeout: float) -> proto.Sample | proto.Fault | None:
        try:
            frame = self._next_frame(timeout, hello=False)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.settings.port}: {exc}") from None
        return frame  # type: ignore[return-value]

    def write_pressure(self, counter: int, pressure_pa: float) -> None:
        port = self._port
        if port is None:
            raise DeviceDisconnected(f"{self.settings.port} is not open")
        try:
            port.write(proto.encode_command(counter, pressure_pa))
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # pyserial's write on a port closed meanwhile by the reader thread raises
            # TypeError/AttributeError (fd None): a lost link all the same
            raise DeviceDisconnected(f"{self.settings.port}: write failed: {exc}") from None

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    # --- internals -------------------------------------------------------------------

    def _next_frame(self, timeout: float, hello: bool) -> object | None:
        """Return the next valid frame within ``timeout`` s, or None; count bad lines."""
        port = self._port
        if port is None:
            raise DeviceDisconnected(f"{self.settings.port} is not open")
        deadline = None
        while True:
            while self._next < len(self._lines):
                line = self._lines[self._next]
                self._next += 1
                try:
                    frame = proto.decode(line)
                except proto.ChecksumError:
                    self.crc_errors += 1
                    continue
                except proto.FrameError:
                    self.frame_errors += 1
                    continue
                if isinstance(frame, (proto.Sample, proto.Fault)) or (
                        hello and isinstance(frame, proto.Hello)):
                    return frame
                if not isinstance(frame, proto.Hello):
                    self.frame_errors += 1   # a PC->board frame coming back (an echo)
            if deadline is None:
                deadline = time.monotonic() + timeout
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            # pyserial opened and configured the port (raw, 8N1, exclusive); reading goes
            # straight to its descriptor: one select and one read per wake-up, whatever
            # is queued, instead of pyserial's byte-by-byte readline.
            data = self._read_available(port.fileno(), remaining)
            if not data:
                continue
            before = self._splitter.overlong
            self._lines = self._splitter.feed(data)
            self._next = 0
            self.frame_errors += self._splitter.overlong - before

    def _read_available(self, fd: int, timeout: float) -> bytes:
        ready, _, _ = select.select([fd], [], [], timeout)
        if not ready:
            return b""
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EINTR:
                return b""
            raise DeviceDisconnected(f"{self.settings.port}: read failed: {exc}") from None
        if not data:   # readable but nothing: the other end is gone (as pyserial says)
            raise DeviceDisconnected(f"{self.settings.port}: device reports readiness to read "
                                     "but returned no data (disconnected)")
        return data


def make_device(backend: str, settings: DeviceSettings) -> Device:
    """Return the device of ``'serial'`` or ``'package.module:Class'`` (not opened yet)."""
    if backend == "serial":
        return SerialDevice(settings)
    module_name, sep, attr = backend.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"device.backend = {backend!r} must be 'serial' or "
                         "'package.module:Class'")
    try:
        factory: Callable[[DeviceSettings], Device] = getattr(
            importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"device.backend = {backend!r}: {exc}") from None
    return factory(settings)
