"""The rig's link without ROS or a pty: pm_rig_driver.link.RigLink against a fake device.

Each rig row of the README's fault table, through the pure link class with a
fake board (frames queued with the time they take) and a fake monotonic clock;
tests/ros/test_driver.py runs the same rows through the processes.
"""

from __future__ import annotations

from collections import deque

import pytest

from pm_description.interface import PLANT_FAULT_LEVEL
from pm_description.scenario import ScenarioError
from pm_rig_driver import serial_protocol as proto
from pm_rig_driver.device import DeviceDisconnected, DeviceError
from pm_rig_driver.link import LinkSettings, RigLink
from pm_description.interface import LEVEL_WARN as WARN
from pm_sim_node.plant_loop import PlantStart, trial_end

DT = 1_000_000
S = 1_000_000_000
SAFE_PA = 300000.0
ROS_NOW = 1_700_000_000 * S + 400_000          # the epoch: the next grid point, +0.6 ms
EPOCH = 1_700_000_000 * S + DT
HELLO = proto.Hello(proto.PROTOCOL_VERSION, 1000, 50, 338536, 200000, 600000)


class FakeClock:
    def __init__(self) -> None:
        self.now = 50 * S

    def __call__(self) -> int:
        return self.now


class FakeDevice:
    """A board: ``queue`` holds (ns it takes, frame); an empty queue is a silent board."""

    def __init__(self, clock: FakeClock, hello: proto.Hello = HELLO) -> None:
        self.clock = clock
        self.hello = hello
        self.queue: deque[tuple[int, object]] = deque()
        self.crc_errors = 0
        self.frame_errors = 0
        self.writes: list[tuple[int, float]] = []
        self.unplugged = False
        self.opens = 0
        self.closes = 0

    def open(self) -> proto.Hello:
        self.opens += 1
        if self.unplugged:
            raise DeviceDisconnected("cannot open /dev/fake: no such device")
        if isinstance(self.hello, Exception):
            raise self.hello
        return self.hello

    def read(self, timeout: float):
        if self.unplugged:
            raise DeviceDisconnected("/dev/fake: device reports readiness to read but "
                                     "returned no data")
        if not self.queue:
            self.clock.now += int(timeout * 1e9) + 1_000   # select returns a little after
            return None
        took, frame = self.queue.popleft()
        self.clock.now += took
        if frame == "corrupt":
            self.crc_errors += 1
            return self.read(timeout)
        return frame

    def write_pressure(self, counter: int, pressure_pa: float) -> None:
        if self.unplugged:
            raise DeviceDisconnected("/dev/fake: write failed")
        self.writes.append((counter, pressure_pa))

    def close(self) -> None:
        self.closes += 1


class Log:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, message: str) -> None:
        self.lines.append(("info", message))

    def warning(self, message: str) -> None:
        self.lines.append(("warn", message))

    def error(self, message: str) -> None:
        self.lines.append(("error", message))


class Rig:
    """A link, its fake board and what it published (samples as (counter, stamp), statuses)."""

    def __init__(self, hello: proto.Hello = HELLO, **parameters) -> None:
        self.clock = FakeClock()
        self.device = FakeDevice(self.clock, hello)
        self.log = Log()
        self.samples: list[tuple[int, int]] = []
        self.statuses: list[tuple[int, str, dict]] = []
        settings = dict(mode="realtime", port="/dev/fake", baud=921600, hello_timeout=1.0,
                        silence=0.1, reconnect=0.25, fault_after=1.0, max_bad_frames=50,
                        safe_pressure=SAFE_PA, position_offset=0.0, rate_hz=1000.0, dt_ns=DT,
                        valve_range=(200000.0, 600000.0))
        settings.update(parameters)
        self.link = RigLink(self.device, LinkSettings.checked("pm_rig_driver", **settings),
                            PlantStart(1, 0, 0, 0), self.log,
                            lambda s, t: self.samples.append((s.counter, t)), self.notify,
                            ros_now_ns=lambda: ROS_NOW + self.clock.now - 50 * S,
                            monotonic_ns=self.clock)
        self.counter = 1000                           # the board's next sample counter

    def notify(self) -> None:
        level, message, values = self.link.status()
        self.statuses.append((level, message, dict(values)))

    def status(self) -> tuple[int, str, dict]:
        level, message, values = self.link.status()
        return level, message, dict(values)

    def stream(self, n: int, flags: int = 0, corrupt_every: int = 0) -> None:
        """Queue n samples, one per dt; every ``corrupt_every``-th fails its CRC."""
        for i in range(n):
            frame = proto.Sample(self.counter % proto.COUNTER_MODULUS, 1000, 0, 338536, flags)
            if corrupt_every and i % corrupt_every == corrupt_every - 1:
                frame = "corrupt"
            self.device.queue.append((DT, frame))
            self.counter += 1

    def pump(self, polls: int | None = None) -> None:
        """Poll until the board's queue is empty (or ``polls`` times)."""
        if polls is not None:
            for _ in range(polls):
                if not self.link.poll():
                    self.clock.now += int(self.link.settings.reconnect_s * 1e9)
            return
        while self.device.queue:
            assert self.link.poll()

    def start(self, n: int = 500) -> None:
        assert self.link.poll()                       # connect
        self.link.open_gate()
        self.stream(n)
        self.pump()

    def stamps(self) -> list[int]:
        return [t for _, t in self.samples]

    def answer_last(self, pressure_pa: float) -> None:
        self.link.on_command(self.samples[-1][1], pressure_pa)


def on_grid(stamps: list[int]) -> bool:
    return stamps == sorted(set(stamps)) and all((t - EPOCH) % DT == 0 for t in stamps)


# --- the normal path ----------------------------------------------------------------------

def test_the_counter_maps_to_the_stamp_grid_and_commands_to_the_counter_they_answer():
    rig = Rig()
    assert rig.link.poll() and rig.link.connected
    rig.stream(5)
    rig.pump()
    assert rig.samples == [], "nothing before the start gate opens"
    rig.link.open_gate()
    rig.stream(3)
    rig.pump()
    # sample 0 is the first after the gate (counter 1005), stamped at the next grid point
    # of the ROS clock when it came (ROS_NOW + 6 ms: EPOCH + 6 dt); sample k is counter c0 + k
    first = rig.samples[0][0]
    epoch = EPOCH + 6 * DT
    assert rig.samples == [(1005, epoch), (1006, epoch + DT), (1007, epoch + 2 * DT)]
    rig.link.on_command(epoch + DT, 345000.0)          # answers sample 1: its counter
    rig.link.on_command(epoch + 2 * DT, 900000.0)      # clipped to the valve range
    assert rig.device.writes == [(first + 1, 345000.0), (first + 2, 600000.0)]
    rig.link.on_command(epoch + DT + 1, 345000.0)      # off the grid: stale, not written
    assert len(rig.device.writes) == 2
    level, message, values = rig.status()
    assert level == WARN and message == "running"     # 1 and 2 came after the next sample
    assert values["samples_published"] == 3 and values["stale_commands"] == 1
    assert values["late_commands"] == 2 and values["missing_commands"] == 1   # sample 0
    assert values["link"] == "connected" and values["clock_mode"] == "realtime"
    rig.link.loop.on_malformed_command()           # what the driver node counts for it
    assert rig.status()[2]["malformed_commands"] == 1   # the rig reports it as pm_sim does


def test_the_counter_wraps_at_2_to_the_32_without_a_gap():
    rig = Rig()
    rig.counter = proto.COUNTER_MODULUS - 2
    rig.start(4)
    wrap = proto.COUNTER_MODULUS
    assert [c for c, _ in rig.samples] == [wrap - 2, wrap - 1, 0, 1]
    stamps = rig.stamps()
    assert [b - a for a, b in zip(stamps, stamps[1:])] == [DT] * 3
    rig.link.on_command(stamps[3], 340000.0)
    assert rig.device.writes[-1] == (1, 340000.0)


def test_late_and_missing_commands_are_counted_as_pm_sim_counts_them():
    rig = Rig()
    rig.start(1)
    rig.answer_last(340000.0)                          # sample 0 answered in time
    rig.stream(3)
    rig.pump()                                         # 1, 2 unanswered
    rig.answer_last(340000.0)                          # 3 answered: 1, 2 missing
    _level, _message, values = rig.status()
    assert values["late_commands"] == 2 and values["missing_commands"] == 2


def test_the_trial_ends_at_t_end_with_the_safe_pressure():
    rig = Rig()
    rig.start(1)
    epoch = rig.samples[0][1]
    rig.link.loop.t_end_ns = trial_end(epoch, 5, DT, DT, 2).t_end_ns
    rig.stream(20)
    rig.pump()
    assert len(rig.samples) == 10 and rig.device.writes[-1][1] == SAFE_PA
    level, message, values = rig.status()
    assert message == "trial complete" and values["trial_complete"] == "true"
    assert any("trial complete after 10 samples" in line for _, line in rig.log.lines)


# --- the fault table's rig rows -------------------------------------------------------------

def test_corrupted_frames_are_counted_dropped_and_a_corrupt_link_is_a_fault():
    rig = Rig()
    rig.start(300)
    rig.stream(1500, corrupt_every=20)                 # 5 %: 75 bad frames in 1.5 s
    rig.stream(1)                                      # (the last gap shows on the next)
    rig.pump()
    level, _message, values = rig.status()
    assert values["crc_errors"] == 75 and values["samples_lost"] == 75
    stamps = rig.stamps()
    assert on_grid(stamps)
    gaps = sum((b - a) // DT - 1 for a, b in zip(stamps, stamps[1:]))
    assert gaps == 75, "dropped samples are gaps, not shifted stamps"
    assert all(s[0] < PLANT_FAULT_LEVEL for s in rig.statuses), "5 % is not a fault"
    assert level == WARN
    rig.stream(1500, corrupt_every=2)                  # half of them: a corrupt link
    rig.pump()
    level, message, _values = rig.status()
    assert level == PLANT_FAULT_LEVEL and "serial link corrupt" in message
    assert "(link.max_bad_frames 50)" in message
    assert rig.device.writes[-1][1] == SAFE_PA, "the fault writes the safe pressure"
    rig.stream(2500)                                   # two clean one-second windows
    rig.pump()
    level, message, _values = rig.status()
    assert level < PLANT_FAULT_LEVEL and message == "running"


def test_a_silent_board_warns_at_once_goes_safe_then_faults_and_recovers():
    rig = Rig(fault_after=0.3)
    rig.start(500)
    rig.answer_last(345000.0)
    last_counter = rig.samples[-1][0]
    rig.pump(polls=1)                                  # 0.1 s without a sample
    level, message, values = rig.statuses[-1]
    assert values["link"] == "silent" and level == WARN and values["link_timeouts"] == 1
    assert message == "link silent (/dev/fake)"
    assert rig.device.writes[-1] == (last_counter, SAFE_PA)   # the safe pressure, at once
    rig.link.on_command(rig.samples[-1][1], 346000.0)  # a late re-command: not forwarded
    assert rig.device.writes[-1] == (last_counter, SAFE_PA)
    rig.pump(polls=3)                                  # 0.4 s silent > fault_after 0.3 s
    level, message, _values = rig.statuses[-1]
    assert level == PLANT_FAULT_LEVEL and "serial link dead: silent for" in message
    rig.counter += 400                                 # the board's counter ran on
    rig.stream(300)
    rig.pump()
    level, _message, values = rig.status()
    assert level == WARN and values["link"] == "connected" and values["link_timeouts"] == 1
    assert values["samples_lost"] == 400
    stamps = rig.stamps()
    assert on_grid(stamps) and (stamps[500] - stamps[499]) // DT == 401
    assert ("info", "link back: samples flow again") in rig.log.lines


def test_a_board_fault_is_an_error_at_once_and_holds_the_safe_pressure():
    rig = Rig()
    rig.start(500)
    rig.device.queue.append((0, proto.Fault(7, "supply pressure low")))
    rig.pump()
    level, message, values = rig.statuses[-1]
    assert level == PLANT_FAULT_LEVEL and message == "board fault 7: supply pressure low"
    assert values["board_faults"] == 1 and rig.device.writes[-1][1] == SAFE_PA
    # the FAULT flag in the samples and the repeated report: still one fault
    rig.stream(100, flags=proto.FLAG_FAULT)
    rig.device.queue.append((0, proto.Fault(7, "supply pressure low")))
    rig.pump()
    writes = len(rig.device.writes)
    rig.answer_last(345000.0)                          # not forwarded during the fault
    assert len(rig.device.writes) == writes
    assert rig.status()[2]["board_faults"] == 1
    rig.device.queue.append((0, proto.Fault(0, "cleared")))
    rig.stream(10)
    rig.pump()
    level, _message, values = rig.status()
    assert level < PLANT_FAULT_LEVEL and values["faults"] == "" and values["board_faults"] == 1
    rig.answer_last(345000.0)
    assert rig.device.writes[-1] == (rig.samples[-1][0], 345000.0), "commands flow again"


def test_the_fault_flag_before_its_report_is_one_fault():
    rig = Rig()
    rig.start(10)
    rig.stream(5, flags=proto.FLAG_FAULT)
    rig.pump()
    level, message, values = rig.status()
    assert level == PLANT_FAULT_LEVEL and "FAULT flag set" in message
    rig.device.queue.append((0, proto.Fault(3, "valve driver hot")))
    rig.pump()
    level, message, values = rig.status()
    assert message == "board fault 3: valve driver hot" and values["board_faults"] == 1
    rig.stream(5)                                      # the flag drops: cleared
    rig.pump()
    level, message, values = rig.status()
    assert level < PLANT_FAULT_LEVEL and values["faults"] == "" and message == "running"


def test_unplugged_and_plugged_back_reconnects_on_the_same_grid():
    rig = Rig(fault_after=5.0)
    rig.start(500)
    rig.device.unplugged = True
    rig.pump(polls=1)
    level, _message, values = rig.statuses[-1]
    assert values["link"] == "disconnected" and level == WARN and values["disconnects"] == 1
    assert not rig.link.connected and rig.device.closes == 1
    rig.pump(polls=2)                                  # reopened every reconnect period
    assert rig.device.opens == 3
    unplugged_ns = rig.clock.now
    rig.device.unplugged = False
    writes = len(rig.device.writes)
    rig.pump(polls=1)                                  # the handshake again
    _level, _message, values = rig.status()
    assert values["reconnects"] == 1 and rig.link.connected
    assert rig.device.writes[writes:] == [(rig.samples[-1][0], SAFE_PA)], "safe pressure first"
    # the board's counter ran on while unplugged, with the wall clock
    rig.counter += (rig.clock.now - unplugged_ns) // DT + 500
    rig.stream(300)
    rig.pump()
    level, _message, values = rig.status()
    assert values["board_restarts"] == 0 and values["link"] == "connected"
    assert level < PLANT_FAULT_LEVEL and all(s[0] < PLANT_FAULT_LEVEL for s in rig.statuses)
    stamps = rig.stamps()
    assert on_grid(stamps) and len(stamps) == 800
    # the stamps follow the board's counter: sample k is counter c0 + k
    c0 = rig.samples[0][0]
    assert all(t == stamps[0] + (c - c0) * DT for c, t in rig.samples)


def test_a_board_that_restarted_while_unplugged_is_re_anchored_on_the_wall_clock():
    rig = Rig(fault_after=5.0)
    rig.start(2000)
    before, before_ns = rig.samples[-1][1], rig.clock.now
    rig.device.unplugged = True
    rig.pump(polls=3)                                  # lost, two reconnect periods
    rig.device.unplugged = False
    rig.pump(polls=1)
    wall_gap_ns = rig.clock.now + DT - before_ns       # to the first sample after it
    rig.counter = 0                                    # its counter starts again from 0
    rig.stream(300)
    rig.pump()
    _level, _message, values = rig.status()
    assert values["board_restarts"] == 1 and values["reconnects"] == 1
    stamps = rig.stamps()
    assert on_grid(stamps)                             # still increasing, on the grid
    jump = rig.samples[2000][1] - before
    assert wall_gap_ns > S // 2 and jump == wall_gap_ns   # the stamps follow the wall clock
    after = stamps[2000:]
    assert [b - a for a, b in zip(after, after[1:])] == [DT] * (len(after) - 1)
    rig.link.on_command(after[-1], 341000.0)           # commands follow the new counter
    assert rig.device.writes[-1] == (299, 341000.0)


@pytest.mark.parametrize("hello, words", [
    (proto.Hello(proto.PROTOCOL_VERSION, 500, 50, 338536, 200000, 600000),
     "board on /dev/fake refused: sample rate 500 Hz != sample_rate 1000 Hz"),
    (proto.Hello(2, 1000, 50, 338536, 200000, 600000),
     f"board on /dev/fake refused: protocol 2 != {proto.PROTOCOL_VERSION}"),
])
def test_a_board_with_the_wrong_protocol_or_rate_is_refused(hello, words):
    rig = Rig(hello=hello)
    assert not rig.link.poll()
    level, message, _values = rig.statuses[-1]
    assert level == PLANT_FAULT_LEVEL and message == words
    assert not rig.link.connected and rig.device.closes == 1
    rig.link.open_gate()
    rig.pump(polls=3)
    assert not rig.samples


def test_a_board_that_gives_no_hello_is_an_error_and_an_absent_one_only_delays():
    rig = Rig(hello=DeviceError("no hello ($H) from the board on /dev/fake"))
    assert not rig.link.poll()
    assert rig.status()[:2] == (PLANT_FAULT_LEVEL, "no hello ($H) from the board on /dev/fake")
    absent = Rig(fault_after=0.3)
    absent.device.unplugged = True
    absent.pump(polls=10)                              # 2.5 s: not started, no fault
    level, message, _values = absent.status()
    assert level == WARN and message == "link connecting (/dev/fake)"
    assert [line for kind, line in absent.log.lines if kind == "warn"] == [
        "board not reachable yet: cannot open /dev/fake: no such device"]


@pytest.mark.parametrize("parameter, words", [
    (dict(mode="lockstep"), "realtime only"),
    (dict(baud=0), "serial.baud = 0"),
    (dict(silence=0.0), "link.silence_timeout = 0.0"),
    (dict(fault_after=-1.0), "link.fault_after = -1.0 s must be >= 0"),
    (dict(max_bad_frames=-1), "link.max_bad_frames = -1 must be >= 0"),
    (dict(safe_pressure=900000.0), "safe_pressure = 900000.0 Pa is outside the valve range"),
    (dict(port=""), "serial.port is empty"),
])
def test_link_parameters_are_refused_by_name(parameter, words):
    with pytest.raises(ScenarioError) as err:
        Rig(**parameter)
    assert words in str(err.value) and str(err.value).startswith("pm_rig_driver: ")


def test_a_second_commander_is_an_error_on_the_rig_too():
    """plant_side refuses the commands (the safe pressure instead); the link says ERROR."""
    rig = Rig()
    rig.start(1)
    rig.link.loop.commander_error = "2 publishers on pressure_command (/a, /b): ..."
    level, message, values = rig.status()
    assert level == PLANT_FAULT_LEVEL and "2 publishers on pressure_command" in message
    rig.link.loop.commander_error = ""
    assert rig.status()[0] != PLANT_FAULT_LEVEL
