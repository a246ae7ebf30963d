"""pm_bag.recording: the recorder's per-message path, written and read back (no rclpy).

Each test builds the callbacks as pm_recorder does, feeds them CDR bytes, and reads
the bag back with mcap (log and publish times), pm_bag's reader and rosbags' reader.
"""

from __future__ import annotations

import errno
import itertools
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from pm_bag import QosProfile, Rosbag2Writer, read_bag
from pm_bag.recording import Recording, describe_os_error
from pm_bag.trial_clock import MAX_STEP_NS, TrialClock

STORE = get_typestore(Stores.ROS2_JAZZY)
WALL0 = 1_700_000_000_000_000_000


def _cdr(type_name: str, stamp_ns: int, **fields) -> bytes:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    header = STORE.types["std_msgs/msg/Header"](
        stamp=STORE.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id="")
    msg = STORE.types[type_name](header=header, **fields)
    return bytes(STORE.serialize_cdr(msg, type_name))


def joint_state(stamp_ns: int, x1: float) -> bytes:
    return _cdr("sensor_msgs/msg/JointState", stamp_ns, name=["pm_joint"],
                position=np.array([x1]), velocity=np.array([0.0]), effort=np.zeros(0))


def pressure(stamp_ns: int, pa: float) -> bytes:
    return _cdr("sensor_msgs/msg/FluidPressure", stamp_ns, fluid_pressure=pa, variance=0.0)


def _record(folder: Path, mode: str, feed) -> Recording:
    """Write ``feed(callbacks)`` through a Recording on a wall clock that steps 7 ns a call."""
    wall = itertools.count(WALL0, 7)
    with Rosbag2Writer(folder, close_at_exit=False) as writer:
        recording = Recording(writer, TrialClock(mode, wall_ns=lambda: next(wall)),
                              wall_ns=lambda: next(wall))
        callbacks = {
            "/joint_states": recording.callback(writer.add_topic(
                "/joint_states", "sensor_msgs/msg/JointState", QosProfile(depth=10)), True),
            "/pressure": recording.callback(writer.add_topic(
                "/pressure", "sensor_msgs/msg/FluidPressure", QosProfile(depth=10)), False)}
        feed(callbacks)
    return recording


def _times(folder: Path) -> list[tuple[str, int, int, bytes]]:
    with open(folder / f"{folder.name}_0.mcap", "rb") as handle:
        return [(channel.topic, message.log_time, message.publish_time, message.data)
                for _schema, channel, message in make_reader(handle).iter_messages(
                    log_time_order=False)]


def test_lockstep_logs_every_topic_at_the_newest_sample_time_and_publishes_on_the_wall(
        tmp_path):
    sent = []

    def feed(cb):
        for k in range(50):
            stamp = WALL0 + k * 1_000_000     # pm_sim's lockstep epoch: the wall clock's
            sent.append(("/joint_states", joint_state(stamp, 1e-3 * k)))
            cb["/joint_states"](sent[-1][1])
            sent.append(("/pressure", pressure(stamp, 2e5 + k)))
            cb["/pressure"](sent[-1][1])
        # A stamp from the future moves no clock: it and the pressure after it log at 49 ms.
        sent.append(("/joint_states", joint_state(WALL0 + 49_000_000 + 2 * MAX_STEP_NS, 0.0)))
        cb["/joint_states"](sent[-1][1])
        sent.append(("/pressure", pressure(0, 0.0)))
        cb["/pressure"](sent[-1][1])

    folder = tmp_path / "lockstep"
    recording = _record(folder, "lockstep", feed)
    times = _times(folder)
    assert [(topic, data) for topic, _l, _p, data in times] == sent
    expected_log = ([WALL0 + k * 1_000_000 for k in range(50) for _ in (0, 1)]
                    + [WALL0 + 49_000_000] * 2)
    assert [log for _t, log, _p, _d in times] == expected_log
    publish = [p for _t, _l, p, _d in times]
    assert publish == sorted(publish) and len(set(publish)) == len(publish)  # one wall call each
    assert all(p >= WALL0 for p in publish)
    assert recording.clock.ignored_stamps == 1 and recording.failed == ""

    ours = list(read_bag(folder, log_time_order=False))
    assert [(m.topic, m.log_time_ns, m.data) for m in ours] == [
        (topic, log, data) for topic, log, _p, data in times]
    with Reader(folder) as reader:
        assert reader.message_count == len(sent)
        assert [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()] == sorted(
            [(topic, log, data) for topic, log, _p, data in times], key=lambda r: r[1])


def test_realtime_logs_other_topics_at_their_one_wall_clock_reading(tmp_path):
    def feed(cb):
        for k in range(5):
            cb["/joint_states"](joint_state(WALL0 + k, 0.0))
            cb["/pressure"](pressure(WALL0 + k, 2e5))

    folder = tmp_path / "realtime"
    _record(folder, "realtime", feed)
    times = _times(folder)
    states = [(log, pub) for topic, log, pub, _d in times if topic == "/joint_states"]
    pressures = [(log, pub) for topic, log, pub, _d in times if topic == "/pressure"]
    assert len(states) == len(pressures) == 5
    assert all(log == pub for log, pub in pressures)          # one reading: log = publish
    assert all(pub == log + 7 for log, pub in states)         # the clock's reading, then now()
    logs = [log for _t, log, _p, _d in times]
    assert logs == sorted(logs) and logs[0] >= WALL0


class FullDisk:
    """A writer whose third write fails as a full disk does."""

    path = Path("/bags/full/full_0.mcap")

    def __init__(self) -> None:
        self.written: list[tuple[int, bytes, int, int]] = []

    def write_channel(self, channel: int, data: bytes, log_ns: int, publish_ns: int) -> None:
        if len(self.written) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.written.append((channel, data, log_ns, publish_ns))


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("clock_source", [True, False])
def test_a_failed_write_stops_the_recording_once_and_counts_what_is_dropped(mode, clock_source):
    writer = FullDisk()
    failures: list[OSError] = []
    recording = Recording(writer, TrialClock(mode), failures.append)
    record = recording.callback(3, clock_source)
    for k in range(6):
        record(joint_state(k * 1_000_000, 0.0))
    assert len(writer.written) == 2 and {w[0] for w in writer.written} == {3}
    assert len(failures) == 1 and failures[0].errno == errno.ENOSPC
    assert recording.failed == "/bags/full/full_0.mcap: No space left on device"
    assert recording.dropped == 4                   # the failed write and the three after it


def test_describe_names_the_file_the_error_gives_or_the_one_passed():
    assert describe_os_error(OSError(errno.EROFS, "Read-only file system", "/x/y.mcap"),
                             "/other") == "/x/y.mcap: Read-only file system"
    assert describe_os_error(OSError(errno.EIO, "Input/output error"), "/b/b_0.mcap") == \
        "/b/b_0.mcap: Input/output error"
