"""The rig's serial line protocol (pure): framing, checksum, corrupted frames, round trips.

The protocol is specified in docs/rig.md; the examples there are checked here too.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from pm_rig_driver import serial_protocol as proto

RIG_DOC = Path(__file__).resolve().parents[2] / "docs" / "rig.md"


def test_crc_is_crc16_ccitt_false():
    assert proto.crc16(b"123456789") == 0x29B1   # the catalogue check value
    assert proto.crc16(b"") == 0xFFFF


def test_frame_layout():
    assert proto.frame("I") == b"$I*%04X\n" % proto.crc16(b"I")
    line = proto.encode_command(12, 338536.4)
    assert re.fullmatch(rb"\$P,12,338536\*[0-9A-F]{4}\n", line)


@pytest.mark.parametrize("counter, x1, x2, p, flags", [
    (0, 0.0, 0.0, 338536.0, 0),
    (4294967295, -0.02, 0.15, 800000.0, proto.FLAG_FAULT | proto.FLAG_TIMEOUT),
    (17, 0.0123456789, -0.0987654321, 0.0, proto.FLAG_WAITING),
])
def test_sample_round_trip_in_integer_units(counter, x1, x2, p, flags):
    s = proto.decode(proto.encode_sample(counter, x1, x2, p, flags))
    assert isinstance(s, proto.Sample)
    assert (s.counter, s.pressure_pa, s.flags) == (counter, round(p), flags)
    assert s.position_nm == round(x1 * 1e9) and s.velocity_nm_per_s == round(x2 * 1e9)
    assert abs(s.position - x1) <= 0.5e-9 and abs(s.velocity - x2) <= 0.5e-9


def test_counter_wraps_at_32_bits():
    assert proto.decode(proto.encode_sample(2**32 + 5, 0, 0, 0)).counter == 5
    assert proto.decode(proto.encode_command(2**32 + 3, 1.0)).counter == 3
    assert proto.counter_delta(2, 2**32 - 1) == 3
    assert proto.counter_delta(5, 7) == -2
    assert proto.counter_delta(7, 7) == 0


def test_other_frames_round_trip():
    assert proto.decode(proto.encode_command(9, 345678.9)) == proto.Command(9, 345679)
    assert proto.decode(proto.encode_info_request()) == proto.InfoRequest()
    hello = proto.decode(proto.encode_hello(1000, 50, 338536.0, 0.0, 800000.0))
    assert hello == proto.Hello(proto.PROTOCOL_VERSION, 1000, 50, 338536, 0, 800000)
    assert proto.decode(proto.encode_fault(7, "supply pressure low")) == proto.Fault(
        7, "supply pressure low")
    # the text cannot break the framing: separators and non-ASCII become spaces
    fault = proto.decode(proto.encode_fault(3, "a,b*c$d\u00e9\n" + "x" * 100))
    assert fault.code == 3 and fault.text.startswith("a b c d  ") and len(fault.text) == 48
    assert proto.decode(proto.encode_fault(0, "cleared")).code == 0


def test_carriage_return_is_tolerated():
    line = proto.encode_command(1, 2.0)
    assert proto.decode(line[:-1] + b"\r\n") == proto.Command(1, 2)
    assert proto.decode(line[:-1]) == proto.Command(1, 2)


def test_every_single_byte_corruption_is_detected():
    """CRC-16 detects every error burst up to 16 bits: any one byte changed anywhere."""
    line = proto.encode_sample(123456, 0.0123, -0.0456, 341234.0, 0)
    for i in range(len(line) - 1):          # every byte but the newline
        for mask in (0x01, 0x04, 0x10, 0x80, 0xFF):
            bad = line[:i] + bytes([line[i] ^ mask]) + line[i + 1:]
            with pytest.raises(proto.FrameError):
                proto.decode(bad)


def test_bad_checksum_is_a_checksum_error():
    line = proto.encode_command(1, 2.0)
    bad = line.replace(b"P,1,", b"P,7,")
    with pytest.raises(proto.ChecksumError):
        proto.decode(bad)


@pytest.mark.parametrize("body", ["S,1,2,3,4", "S,1,2,3,4,5,6", "S,1,x,3,4,5", "P,1",
                                  "H,1,2,3", "F,1", "Q,1,2", "S,-1,0,0,0,0", "I,1", ""])
def test_malformed_bodies_are_frame_errors(body):
    with pytest.raises(proto.FrameError):
        proto.decode(proto.frame(body))


@pytest.mark.parametrize("line", [b"S,1,2,3,4,5*0000\n", b"$S,1,2,3,4,5\n",
                                  b"$S,1,2,3,4,5*12\n", b"$S,1,2,3,4,5*12345\n",
                                  b"$S,1,2,3,4,5*XYZW\n", b"\n", b"garbage\n"])
def test_unframed_lines_are_frame_errors(line):
    with pytest.raises(proto.FrameError):
        proto.decode(line)


def test_overlong_line_is_refused():
    body = "F,1," + "x" * proto.MAX_LINE
    with pytest.raises(proto.FrameError, match="longer"):
        proto.decode(proto.frame(body))


def test_splitter_reassembles_lines_across_reads():
    stream = b"".join(proto.encode_sample(k, 0.001 * k, 0.0, 338536.0) for k in range(50))
    splitter = proto.LineSplitter()
    lines = []
    for i in range(0, len(stream), 7):      # arbitrary chunking
        lines += splitter.feed(stream[i:i + 7])
    assert [proto.decode(line).counter for line in lines] == list(range(50))
    assert splitter.overlong == 0


def test_splitter_drops_an_overlong_line_and_resynchronises():
    good = proto.encode_command(1, 2.0)
    splitter = proto.LineSplitter()
    noise = b"x" * (3 * proto.MAX_LINE)     # a board spewing garbage without newlines
    out = splitter.feed(good + noise[:100]) + splitter.feed(noise[100:]) + splitter.feed(
        b"tail\n" + good)
    assert out == [good, good]
    assert splitter.overlong == 1
    assert splitter.feed(b"y" * (proto.MAX_LINE + 5) + b"\n") == []
    assert splitter.overlong == 2


def test_examples_in_the_rig_page_decode():
    """Every example frame in docs/rig.md is valid and says what the page says it does."""
    text = RIG_DOC.read_text()
    examples = re.findall(r"^    (\$[A-Z][^ ]*\*[0-9A-F]{4})\s*$", text, re.M)
    assert len(examples) >= 6, examples
    kinds = set()
    for ex in examples:
        frame = proto.decode(ex.encode())
        kinds.add(type(frame).__name__)
    assert kinds == {"Sample", "Command", "Hello", "Fault", "InfoRequest"}
