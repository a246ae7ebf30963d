r"""``pm_board_emulator``: the rig's microcontroller board on a pseudo-terminal, for tests.

It speaks :mod:`.serial_protocol` on the master side of a pty, with the
scenario's plant (:class:`~pm_description.plant.PlantSimulator`, the same
plant, valve and sensor noise as ``pm_sim``) behind it, in real time::

    pm_board_emulator --scenario src/pm_description/config/paper_case1.yaml \
        --link /tmp/pm_board          # the driver opens serial.port:=/tmp/pm_board

Like the firmware that ``docs/rig.md`` specifies, it

* streams one ``$S`` sample per sample period from start, counter 0 first, on
  absolute monotonic deadlines (it is the clock); sample k is the plant state
  after k periods;
* holds the newest ``$P`` command (zero-order hold) from the tick after it
  arrives; until the first command the plant waits where it started (as
  ``pm_sim`` in realtime does);
* goes to its safe pressure when no command came for ``--timeout-ms``
  (flag TIMEOUT) or while a fault is active (flag FAULT; commands ignored);
* answers ``$I`` with ``$H``; reports faults with ``$F``.

Faults are injected on stdin, one command a line (tests write them; each is
acknowledged on stdout with ``ok <command>``):

* ``corrupt FRACTION SECONDS`` -- flip one byte in that fraction of the frames;
* ``silent SECONDS`` -- send nothing (the plant runs on, commands are still read);
* ``fault CODE TEXT`` / ``clear`` -- report a board fault (safe pressure) / clear it;
* ``unplug SECONDS`` -- close the pty, then open a new one and point ``--link`` at it;
  ``unplug SECONDS reset`` -- and come back as a board that restarted (counter from 0,
  waiting for its first command);
* ``quit``.

Not a ROS node: no rclpy.  Pure Python apart from the pty (POSIX only).  Like the
nodes, it runs under SCHED_FIFO when ``$PM_ILC_RT_PRIORITY`` is set (1..99): a board's
clock does not wait for the PC's load.
"""

from __future__ import annotations

import argparse
import collections
import errno
import os
import random
import signal
import sys
import threading
import time
import tty
from pathlib import Path
from typing import Sequence

from pm_description.interface import PA_PER_KPA, sample_period_ns
from pm_description.plant import PlantSimulator
from pm_description.scenario import ScenarioError, load_scenario, parse_overrides
from pm_ros_common.realtime import apply_realtime_priority

from . import serial_protocol as proto

__all__ = ["BoardEmulator", "main"]


class _Pty:
    """Hold a pty pair, the slave kept open (raw mode).

    So the master never sees a hang-up when the driver closes and reopens its side.
    """

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class BoardEmulator:
    def __init__(self, scenario_path: Path, overrides: dict, link: Path | None,
                 timeout_ms: int, safe_pressure: float | None, seed: int) -> None:
        scenario = load_scenario(scenario_path).with_values(**overrides)
        reference = scenario.reference()
        self.dt_ns = sample_period_ns(scenario.sample_rate)
        self.rate_hz = int(round(scenario.sample_rate))
        x1_0, x2_0 = scenario.initial_state(reference)
        self.sim = PlantSimulator(scenario.plant(), reference.dt, x1_0, x2_0,
                                  substeps=scenario.substeps)
        self.noise = scenario.noise().source()
        valve = scenario.valve()
        self.valve = valve
        self.p0_pa = scenario.nominal_pressure
        self.safe_pa = self.p0_pa if safe_pressure is None else float(safe_pressure)
        if not valve.min_pressure <= self.safe_pa <= valve.max_pressure:
            raise ScenarioError(f"--safe-pressure {self.safe_pa} Pa is outside the valve range "
                                f"[{valve.min_pressure}, {valve.max_pressure}] Pa")
        self.timeout_ns = int(timeout_ms) * 1_000_000
        self.timeout_ms = int(timeout_ms)
        self.link = link
        self.rng = random.Random(seed)
        self.controls: collections.deque[str] = collections.deque()
        self.stop = threading.Event()
        # injected conditions: monotonic ns until which they last
        self.corrupt_until = 0
        self.corrupt_fraction = 0.0
        self.silent_until = 0
        self.unplugged_until = 0
        self.restart_on_plug = False
        self.fault: tuple[int, str] | None = None
        self.fault_sent_ns = 0
        self.pty: _Pty | None = None
        self.splitter = proto.LineSplitter()
        self.frames_sent = 0
        self.frames_dropped = 0

    # --- pty -------------------------------------------------------------------------

    def plug(self) -> None:
        self.pty = _Pty()
        self.splitter.reset()
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".new")
            try:
                tmp.unlink()
            except FileNotFoundError:
                pass
            os.symlink(self.pty.path, tmp)
            os.replace(tmp, self.link)
        self.say(f"port {self.pty.path}")

    def unplug(self) -> None:
        if self.pty is not None:
            self.pty.close()
            self.pty = None
        self.say("unplugged")

    @staticmethod
    def say(text: str) -> None:
        print(text, flush=True)

    def send(self, data: bytes) -> None:
        if self.pty is None:
            return
        try:
            n = os.write(self.pty.master, data)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                self.frames_dropped += 1   # nobody reads: bytes into the void, like a UART
                return
            raise
        if n == len(data):
            self.frames_sent += 1

    def receive(self) -> list[object]:
        if self.pty is None:
            return []
        chunks = []
        while True:
            try:
                data = os.read(self.pty.master, 4096)
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                    break
                raise
            if not data:
                break
            chunks.append(data)
        frames = []
        for line in self.splitter.feed(b"".join(chunks)) if chunks else ():
            try:
                frames.append(proto.decode(line))
            except proto.FrameError:
                pass    # a firmware drops bad command frames; the timeout covers the rest
        return frames

    # --- control channel -------------------------------------------------------------

    def read_controls(self) -> None:
        for line in sys.stdin:
            line = line.strip()
            if line:
                self.controls.append(line)
            if line == "quit":
                break

    def apply_control(self, line: str, now: int) -> None:
        words = line.split()
        try:
            cmd = words[0]
            if cmd == "corrupt":
                self.corrupt_fraction = float(words[1])
                self.corrupt_until = now + int(float(words[2]) * 1e9)
            elif cmd == "silent":
                self.silent_until = now + int(float(words[1]) * 1e9)
            elif cmd == "fault":
                self.fault = (int(words[1]), " ".join(words[2:]) or "fault")
                self.fault_sent_ns = 0
            elif cmd == "clear":
                self.fault = None
                self.send(proto.encode_fault(0, "cleared"))
            elif cmd == "unplug":
                if words[2:] not in ([], ["reset"]):
                    raise ValueError(line)
                self.unplugged_until = now + int(float(words[1]) * 1e9)
                self.restart_on_plug = words[2:] == ["reset"]
                self.unplug()
            elif cmd == "quit":
                self.stop.set()
            else:
                raise ValueError(cmd)
        except (IndexError, ValueError):
            self.say(f"error: bad control line {line!r}")
            return
        self.say(f"ok {line}")

    # --- the loop --------------------------------------------------------------------

    def run(self) -> None:
        self.plug()
        threading.Thread(target=self.read_controls, name="controls", daemon=True).start()
        dt = self.dt_ns
        sim = self.sim
        valve = self.valve
        p0_kpa = self.p0_pa / PA_PER_KPA
        safe_u = self.safe_pa / PA_PER_KPA - p0_kpa
        monotonic_ns = time.monotonic_ns
        sleep = time.sleep
        command_u: float | None = None    # held command (kPa) from the newest $P
        command_pa = self.p0_pa
        last_command_ns = 0
        held_pa = self.p0_pa
        start = monotonic_ns() + dt
        k = 0
        counter_base = 0                  # the sample counter is k - counter_base
        while not self.stop.is_set():
            deadline = start + k * dt
            # Sleep to the deadline, no spinning: a board's timer costs the PC no CPU,
            # and the emulator should not take it from the nodes (timer slack ~0.1 ms).
            remaining = deadline - monotonic_ns()
            if remaining > 0:
                sleep(remaining * 1e-9)
            now = monotonic_ns()
            while self.controls:
                self.apply_control(self.controls.popleft(), now)
            if self.pty is None and self.unplugged_until and now >= self.unplugged_until:
                self.unplugged_until = 0
                if self.restart_on_plug:
                    self.restart_on_plug = False
                    counter_base = k
                    command_u = None
                self.plug()
            for frame in self.receive():
                if isinstance(frame, proto.Command):
                    command_u = valve.applied_command(float(frame.pressure_pa))
                    command_pa = float(frame.pressure_pa)
                    last_command_ns = now
                elif isinstance(frame, proto.InfoRequest):
                    self.send(proto.encode_hello(self.rate_hz, self.timeout_ms, self.safe_pa,
                                                 valve.min_pressure, valve.max_pressure))
            flags = 0
            if k > 0:
                if self.fault is not None:
                    flags |= proto.FLAG_FAULT
                    held_pa = self.safe_pa
                    sim.step(safe_u)
                elif command_u is None:
                    flags |= proto.FLAG_WAITING
                    sim.hold()     # at rest, valve at P0, until the controller takes over
                elif now - last_command_ns > self.timeout_ns:
                    flags |= proto.FLAG_TIMEOUT
                    held_pa = self.safe_pa
                    sim.step(safe_u)
                else:
                    held_pa = min(max(command_pa, valve.min_pressure), valve.max_pressure)
                    sim.step(command_u)
            elif command_u is None:
                flags |= proto.FLAG_WAITING
            if self.fault is not None and now - self.fault_sent_ns >= 1_000_000_000:
                self.fault_sent_ns = now
                self.send(proto.encode_fault(*self.fault))
            n1, n2 = self.noise()
            if now >= self.silent_until:
                frame = proto.encode_sample(k - counter_base, sim.x1 + n1, sim.x2 + n2, held_pa,
                                            flags)
                if now < self.corrupt_until and self.rng.random() < self.corrupt_fraction:
                    i = self.rng.randrange(1, len(frame) - 1)
                    frame = frame[:i] + bytes([frame[i] ^ 0x04]) + frame[i + 1:]
                self.send(frame)
            k += 1

    def close(self) -> None:
        self.stop.set()
        if self.pty is not None:
            self.pty.close()
            self.pty = None
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="pm_board_emulator",
        description="Emulate the rig's serial board on a pty, with the scenario's plant "
                    "behind it (faults on stdin: see the module docstring).")
    parser.add_argument("--scenario", type=Path, required=True, help="scenario YAML")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a scenario parameter; repeatable")
    parser.add_argument("--link", type=Path, help="make this path a symlink to the pty")
    parser.add_argument("--timeout-ms", type=int, default=50,
                        help="board-side command timeout: no command for this long -> safe "
                             "pressure (50)")
    parser.add_argument("--safe-pressure", type=float, help="board's safe pressure, Pa (P0)")
    parser.add_argument("--seed", type=int, default=1, help="RNG seed of the corruption (1)")
    args = parser.parse_args(argv)
    try:
        if args.timeout_ms < 1:
            raise ScenarioError(f"--timeout-ms {args.timeout_ms} must be >= 1")
        board = BoardEmulator(args.scenario, parse_overrides(args.set), args.link,
                              args.timeout_ms, args.safe_pressure, args.seed)
    except (ScenarioError, ValueError, OSError) as exc:
        print(f"pm_board_emulator: error: {exc}", file=sys.stderr)
        return 2

    def _stop(_signum, _frame):
        board.stop.set()

    try:
        note = apply_realtime_priority()
    except ScenarioError as exc:   # a bad value: say so, run on the normal scheduler
        note = f"{exc}; normal scheduling"
    if note:
        board.say(note)

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        board.run()
    finally:
        board.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
