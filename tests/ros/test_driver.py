"""The rig driver against the board emulator on a pty: samples, commands, serial faults, a trial.

Every test runs ``pm_board_emulator`` (the paper's plant behind a pseudo-terminal,
faults injected on its stdin) and ``pm_rig_driver`` as processes; the test side
is an rclpy node in this process playing the controller (it answers every state
with a fixed pressure) and watching ``sim_status``.
The link's decisions are tested without ROS in tests/pure/test_rig_link.py
(a fake device and clock); these are the wiring tests of the same rows.

* samples come out on the stamp grid (epoch + k dt, consecutive), the board's
  pressure with the same stamps, and the commands reach the board;
* corrupted frames are counted and dropped (the stamp grid keeps its gaps), a
  corrupt link is an ERROR while it lasts;
* a silent board: WARN at once, the safe pressure written, no states (the
  controller's watchdog case), ERROR after ``link.fault_after``, recovery;
* a board fault: ERROR at once with the board's text, the safe pressure held
  while it lasts, recovery on clear;
* unplugged and plugged back (a new pty behind the same path): counted,
  reconnected, the stamps continue on the grid, also when the board restarted
  meanwhile (its counter from 0: re-anchored on the wall clock);
* a board with the wrong rate is refused; bad parameters are refused by name;
* ``pm_bringup --plant rig`` swaps the simulator for the driver (and the
  emulator) and refuses what does not fit;
* a realtime trial through ``pm_bringup --plant rig --emulate`` learns like the
  simulator;
* end to end with the real controller: a board fault latches it (``fault``,
  its safe pressure, reset refused while the board reports it), a silent
  board trips its watchdog and it resumes.
"""

from __future__ import annotations

import csv
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("serial")

from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from pm_description.interface import (PLANT_FAULT_LEVEL, PRESSURE, PRESSURE_COMMAND,  # noqa: E402
                                      SIM_STATUS, STATE)
from pm_ros_common.qos import msg_type, qos_profile  # noqa: E402
from pm_ros_common.stamps import stamp_ns  # noqa: E402

from support.node_processes import DT_NS, PARAMS, Process, child_env  # noqa: E402

pytestmark = pytest.mark.ros

P0 = 338536.0
COMMAND_PA = P0 + 5000.0


env = child_env


class Emulator(Process):
    """``pm_board_emulator`` on a pty behind ``<tmp>/board``, fault commands on stdin."""

    def __init__(self, tmp_path: Path, *args: str) -> None:
        self.link = tmp_path / "board"
        super().__init__("pm_rig_driver.board_emulator",
                         ["--scenario", str(PARAMS), "--set", "initial_state.mode=rest",
                          "--link", str(self.link), *args], tmp_path, stdin=True)


class Controller:
    """The test's stand-in controller.

    It answers every state with ``command_pa`` and records states (stamp, x1,
    receive time on the ROS clock in ns), pressures and every sim_status.
    """

    def __init__(self, node: Node) -> None:
        self.command_pa = COMMAND_PA
        self.states: list[tuple[int, float, int]] = []
        self.pressures: dict[int, float] = {}
        self.statuses: list[dict[str, str]] = []
        self._cmd = msg_type(PRESSURE_COMMAND)()
        self._pub = node.create_publisher(msg_type(PRESSURE_COMMAND), PRESSURE_COMMAND.name,
                                          qos_profile(PRESSURE_COMMAND))
        # the publisher's history, as a recorder: every state is seen (and answered)
        node.create_subscription(msg_type(STATE), STATE.name, self._on_state, qos_profile(STATE))
        node.create_subscription(msg_type(PRESSURE), PRESSURE.name, self._on_pressure,
                                 qos_profile(PRESSURE))
        node.create_subscription(msg_type(SIM_STATUS), SIM_STATUS.name, self._on_status,
                                 qos_profile(SIM_STATUS))

    def _on_state(self, msg) -> None:
        self.states.append((stamp_ns(msg.header.stamp), msg.position[0], time.time_ns()))
        self._cmd.header.stamp = msg.header.stamp
        self._cmd.fluid_pressure = self.command_pa
        self._pub.publish(self._cmd)

    def _on_pressure(self, msg) -> None:
        self.pressures[stamp_ns(msg.header.stamp)] = msg.fluid_pressure

    def _on_status(self, msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            values["level"] = status.level[0]
            values["message"] = status.message
            values["name"] = status.name
            values["received"] = time.monotonic()
            self.statuses.append(values)

    def last(self) -> dict[str, str]:
        return self.statuses[-1] if self.statuses else {}


@pytest.fixture
def rig(context, tmp_path):
    """start(emulator_args, driver_params) -> (emulator, driver, controller, spin_until)."""
    node = Node("pm_driver_test", context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    controller = Controller(node)
    started: list = []

    def spin_until(cond: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            for p in started:
                if p.proc.poll() is not None:
                    pytest.fail(f"{what}: a process exited with {p.proc.returncode}:\n"
                                + "\n".join(q.output()[-3000:] for q in started))
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout} s waiting for {what}; last status "
                            f"{controller.last()}\n"
                            + "\n".join(q.output()[-3000:] for q in started))
            executor.spin_once(timeout_sec=0.01)

    def start(emulator_args: tuple[str, ...] = (), driver_params: tuple[str, ...] = ()):
        emulator = Emulator(tmp_path, *emulator_args)
        started.append(emulator)
        args = ["--ros-args", "--params-file", str(PARAMS), "-p",
                f"serial.port:={emulator.link}", "-p", "start.min_subscribers:=1",
                "-p", "start.min_command_publishers:=1"]
        for p in driver_params:
            args += ["-p", p]
        driver = Process("pm_rig_driver.driver_node", args, tmp_path)
        started.append(driver)
        return emulator, driver, controller, spin_until

    yield start
    for p in reversed(started):
        p.stop()
    executor.shutdown(timeout_sec=1.0)
    node.destroy_node()


def wait_ack(emulator: Emulator, spin_until, line: str) -> None:
    emulator.send(line)
    spin_until(lambda: f"ok {line}" in emulator.output(), 5.0, f"emulator to take '{line}'")


def stamps_on_grid(controller: Controller) -> list[int]:
    stamps = [s for s, _, _ in controller.states]
    assert stamps == sorted(set(stamps)), "stamps repeat or go backwards"
    assert all(s % DT_NS == 0 for s in stamps)
    return stamps


def largest_stamp_jump(controller: Controller) -> tuple[int, float]:
    """Return where the stamps jump most (the index after the jump) and the jump in s.

    Found in the stamps, not in the arrival times: a loaded machine delays arrivals,
    never the stamps.  (Nor can a stamp be held against its arrival: the grid's epoch
    is the first sample's arrival rounded up to the grid, so a later sample that
    arrives sooner after its sampling comes before its stamp; the re-anchoring
    arithmetic itself is checked exactly on a fake clock in tests/pure/test_rig_link.py.)
    """
    stamps = stamps_on_grid(controller)
    gap_at = max(range(1, len(stamps)), key=lambda i: stamps[i] - stamps[i - 1])
    return gap_at, (stamps[gap_at] - stamps[gap_at - 1]) / 1e9


def status_where(controller: Controller, cond: Callable[[dict], bool]) -> Callable[[], bool]:
    return lambda: any(cond(s) for s in controller.statuses)


# --- the normal path ---------------------------------------------------------------------

def test_samples_on_the_grid_and_commands_reach_the_board(rig):
    _emu, _drv, ctl, spin_until = rig()
    spin_until(lambda: len(ctl.states) >= 1500, 30.0, "1500 states")
    stamps = stamps_on_grid(ctl)
    # Nothing lost on a clean link: consecutive samples, epoch + k dt.
    assert [b - a for a, b in zip(stamps, stamps[1:])] == [DT_NS] * (len(stamps) - 1)
    # The board reports the pressure it holds, with the state's stamp: P0 until the
    # first command, then the commanded one (the valve range and integer Pa aside).
    spin_until(lambda: stamps[-1] in ctl.pressures, 5.0, "the pressure of the last state")
    assert ctl.pressures[stamps[0]] == P0
    # Held: the command, or P0 where the board's 50 ms command timeout ran out (how often
    # depends on how this loaded test process keeps up: bench/, not a test, measures that).
    held = [ctl.pressures[s] for s in stamps[-500:] if s in ctl.pressures]
    assert len(held) > 400 and set(held) <= {P0, COMMAND_PA} and COMMAND_PA in held, set(held)
    # ... and the plant moved under it (5 kPa above P0 from rest contracts the muscle)
    assert ctl.states[-1][1] > 1e-4
    spin_until(lambda: ctl.last().get("name") == "pm_rig_driver"
               and int(ctl.last().get("samples_published", "0")) > 1000, 3.0, "a status")
    last = ctl.last()
    assert last["link"] == "connected" and last["clock_mode"] == "realtime"
    assert int(last["crc_errors"]) == int(last["frame_errors"]) == int(last["samples_lost"]) == 0
    assert last["level"] < PLANT_FAULT_LEVEL and last["trial_complete"] == "false"


# --- serial faults -----------------------------------------------------------------------

def test_corrupted_frames_are_counted_dropped_and_a_corrupt_link_is_a_fault(rig):
    emu, _drv, ctl, spin_until = rig()
    spin_until(lambda: len(ctl.states) >= 300, 30.0, "300 states")
    wait_ack(emu, spin_until, "corrupt 0.05 1.0")
    n = len(ctl.states)
    spin_until(lambda: len(ctl.states) >= n + 1500, 30.0, "1500 more states")
    spin_until(lambda: int(ctl.last().get("crc_errors", "0")) > 10, 3.0, "counted CRC errors")
    last = ctl.last()
    lost = int(last["samples_lost"])
    bad = int(last["crc_errors"]) + int(last["frame_errors"])
    assert 10 < bad < 150 and lost > 10          # about 5 % of 1000 frames
    stamps = stamps_on_grid(ctl)
    gaps = sum((b - a) // DT_NS - 1 for a, b in zip(stamps, stamps[1:]))
    assert gaps >= lost - 5                       # dropped samples are gaps, not shifted stamps
    assert all(s["level"] < PLANT_FAULT_LEVEL for s in ctl.statuses), "5 % is not a fault"
    # Everything corrupt for a while: an ERROR (the controller latches it), cleared after.
    wait_ack(emu, spin_until, "corrupt 1.0 1.5")
    spin_until(status_where(ctl, lambda s: s["level"] == PLANT_FAULT_LEVEL
                            and "corrupt" in s["message"]), 5.0, "a corrupt-link ERROR")
    spin_until(lambda: ctl.last()["level"] < PLANT_FAULT_LEVEL and ctl.statuses[-1]["link"]
               == "connected", 8.0, "the fault to clear")


def test_a_silent_board_warns_at_once_goes_safe_then_faults_and_recovers(rig):
    safe = 300000.0
    emu, _drv, ctl, spin_until = rig(("--timeout-ms", "5000"),
                                     ("link.fault_after:=0.3", f"safe_pressure:={safe}"))
    spin_until(lambda: len(ctl.states) >= 500, 30.0, "500 states")
    wait_ack(emu, spin_until, "silent 0.8")
    # "At once, not at the 1 Hz beat" is a wall-clock property, tested without one in
    # tests/pure/test_rig_link.py; here the wiring, with time-outs a loaded machine meets.
    spin_until(status_where(ctl, lambda s: s["link"] == "silent"), 10.0, "a silent-link status")
    warned = next(s for s in ctl.statuses if s["link"] == "silent")
    assert warned["level"] == 1 and int(warned["link_timeouts"]) == 1
    spin_until(status_where(ctl, lambda s: s["level"] == PLANT_FAULT_LEVEL
                            and "link dead" in s["message"]), 10.0, "the link-dead ERROR")
    n = len(ctl.states)
    spin_until(lambda: len(ctl.states) >= n + 300, 10.0, "states after the silence")
    spin_until(lambda: ctl.last()["level"] < PLANT_FAULT_LEVEL, 10.0, "the fault to clear")
    # No states while the board was silent: the controller's watchdog case.
    stamps = stamps_on_grid(ctl)
    gap_at = max(range(1, len(stamps)), key=lambda i: stamps[i] - stamps[i - 1])
    jump = (stamps[gap_at] - stamps[gap_at - 1]) // DT_NS
    assert 700 <= jump <= 900, jump              # the board's counter ran on: ~800 samples
    # The driver wrote its safe pressure on the silence (the board's own timeout is 5 s
    # here): the first sample after it shows the board holding it.
    first_back = stamps[gap_at]
    spin_until(lambda: first_back in ctl.pressures, 10.0, "the pressure after the silence")
    assert ctl.pressures[first_back] == safe
    # the silence's samples count as lost (the next 1 Hz status has them)
    spin_until(lambda: int(ctl.last()["samples_lost"]) == jump - 1, 10.0, "samples_lost")
    last = ctl.last()
    assert last["link"] == "connected" and int(last["link_timeouts"]) == 1


def test_a_board_fault_is_an_error_at_once_and_holds_the_safe_pressure(rig):
    emu, _drv, ctl, spin_until = rig()
    spin_until(lambda: len(ctl.states) >= 500, 30.0, "500 states")
    wait_ack(emu, spin_until, "fault 7 supply pressure low")
    # "At once" is tested without a wall clock in tests/pure/test_rig_link.py.
    spin_until(status_where(ctl, lambda s: s["level"] == PLANT_FAULT_LEVEL), 10.0, "an ERROR")
    # the board's own words (the FAULT flag in a sample may be seen first, when the
    # $F report is lost in a full buffer on a loaded machine: it comes again in 1 s)
    spin_until(status_where(ctl, lambda s: s["message"] == "board fault 7: supply pressure low"),
               10.0, "the board's report")
    assert all(int(s["board_faults"]) == 1 for s in ctl.statuses
               if s["level"] == PLANT_FAULT_LEVEL), "one fault, counted once"
    # The sensor still works: states flow, and the board holds its safe pressure (P0)
    # whatever the controller commands.
    n = len(ctl.states)
    spin_until(lambda: len(ctl.states) >= n + 500, 10.0, "states during the fault")
    during = [ctl.pressures.get(s) for s, _, _ in ctl.states[n + 100:n + 500]]
    assert set(during) - {None} == {P0}
    wait_ack(emu, spin_until, "clear")
    spin_until(lambda: ctl.last()["level"] < PLANT_FAULT_LEVEL, 3.0, "the fault to clear")
    n = len(ctl.states)
    spin_until(lambda: len(ctl.states) >= n + 300, 10.0, "states after the clear")
    after = [ctl.pressures.get(s) for s, _, _ in ctl.states[n + 100:n + 300]]
    assert COMMAND_PA in after, "commands reach the board again"
    assert int(ctl.last()["board_faults"]) == 1


def test_unplugged_and_plugged_back_reconnects_on_the_same_grid(rig):
    emu, _drv, ctl, spin_until = rig(driver_params=("link.fault_after:=5.0",))
    spin_until(lambda: len(ctl.states) >= 500, 30.0, "500 states")
    wait_ack(emu, spin_until, "unplug 0.4")
    spin_until(status_where(ctl, lambda s: s["link"] == "disconnected"), 2.0,
               "a disconnected status")
    spin_until(lambda: int(ctl.last().get("reconnects", "0")) == 1, 5.0, "the reconnection")
    n = len(ctl.states)
    spin_until(lambda: len(ctl.states) >= n + 300, 10.0, "states after the reconnection")
    last = ctl.last()
    assert int(last["disconnects"]) == 1 and last["link"] == "connected"
    assert int(last["board_restarts"]) == 0
    assert all(s["level"] < PLANT_FAULT_LEVEL for s in ctl.statuses)  # shorter than fault_after
    _gap_at, jump_s = largest_stamp_jump(ctl)
    assert jump_s > 0.35, jump_s     # 0.4 s unplugged (+ the reconnect period): a gap in time
    assert emu.output().count("port /dev/pts/") == 2


def test_a_board_that_restarted_while_unplugged_is_re_anchored_on_the_wall_clock(rig):
    emu, _drv, ctl, spin_until = rig(driver_params=("link.fault_after:=5.0",))
    spin_until(lambda: len(ctl.states) >= 2000, 30.0, "2000 states")
    wait_ack(emu, spin_until, "unplug 0.4 reset")     # its counter starts again from 0
    spin_until(lambda: int(ctl.last().get("board_restarts", "0")) == 1, 8.0, "a restart")
    n = len(ctl.states)
    spin_until(lambda: len(ctl.states) >= n + 300, 10.0, "states after the restart")
    # Still increasing and on the grid, and across the restart (the counter from 0) a
    # jump of at least the time unplugged: the stamps follow the wall clock, neither the
    # counter nor the old epoch (tests/pure/test_rig_link.py: the jump to the sample).
    gap_at, jump_s = largest_stamp_jump(ctl)
    assert jump_s > 0.35, jump_s
    stamps = stamps_on_grid(ctl)
    after = stamps[gap_at:]
    assert [b - a for a, b in zip(after, after[1:])] == [DT_NS] * (len(after) - 1)


def test_a_board_with_the_wrong_rate_is_refused(rig):
    _emu, _drv, ctl, spin_until = rig(("--set", "sample_rate=500.0"))
    spin_until(status_where(ctl, lambda s: s["level"] == PLANT_FAULT_LEVEL), 10.0, "an ERROR")
    error = next(s for s in ctl.statuses if s["level"] == PLANT_FAULT_LEVEL)
    assert "sample rate 500 Hz != sample_rate 1000 Hz" in error["message"]
    assert not ctl.states


@pytest.mark.parametrize("param, words", [
    ("clock_mode:=lockstep", "realtime only"),
    ("serial.baud:=0", "serial.baud = 0"),
    ("link.silence_timeout:=0.0", "link.silence_timeout = 0.0"),
    ("safe_pressure:=900000.0", "safe_pressure = 900000.0 Pa is outside the valve range"),
    ("device.backend:=nowhere", "device.backend = 'nowhere'"),
])
def test_bad_parameters_are_refused_by_name(tmp_path, param, words):
    proc = subprocess.run(
        [sys.executable, "-m", "pm_rig_driver.driver_node", "--ros-args", "--params-file",
         str(PARAMS), "-p", param], capture_output=True, text=True, timeout=60, env=env())
    assert proc.returncode == 2, proc.stderr
    assert words in proc.stderr


# --- bring-up's one argument ---------------------------------------------------------------

def test_bringup_swaps_the_plant_with_one_argument(tmp_path):
    from pm_bringup.bringup import _plant_nodes

    import yaml

    overrides = {"start.min_subscribers": 3, "trial.iterations": 5}
    scenario = Path("params.yaml")
    (sim,) = _plant_nodes("sim", tmp_path, Path("p.yaml"), overrides, "realtime", {}, "/t",
                          scenario)
    assert sim.name == "pm_sim" and "pm_sim_node.sim_node" in sim.command
    assert sim.command[sim.command.index("-r") + 1] == "__ns:=/t"
    rig_params = tmp_path / "rig.yaml"
    rig_params.write_text("pm_rig_driver:\n  ros__parameters:\n    serial:\n      baud: 115200\n")
    emulator, driver = _plant_nodes("rig", tmp_path, Path("p.yaml"), overrides, "realtime",
                                    {"emulate": True, "params": rig_params}, "/t", scenario)
    assert emulator.name == "pm_board_emulator" and driver.name == "pm_rig_driver"
    link = str(tmp_path / "board.pty")
    assert emulator.command[-2:] == ["--link", link]
    assert emulator.command[emulator.command.index("--scenario") + 1] == str(scenario)
    cmd = driver.command
    assert cmd[cmd.index("-r") + 1] == "__ns:=/t"
    files = [cmd[i + 1] for i, c in enumerate(cmd) if c == "--params-file"]
    assert files == ["p.yaml", str(tmp_path / "rig_params.yaml"),
                     str(tmp_path / "rig_overrides.yaml")]
    # the rig's own file, keyed by the node in the trial's namespace ...
    assert yaml.safe_load(Path(files[1]).read_text()) == {
        "/t/pm_rig_driver": {"ros__parameters": {"serial": {"baud": 115200}}}}
    # ... and bring-up's settings last, so they win over its pm_rig_driver section
    assert yaml.safe_load(Path(files[2]).read_text()) == {"/t/pm_rig_driver": {
        "ros__parameters": {"start": {"min_subscribers": 3}, "trial": {"iterations": 5},
                            "serial": {"port": link}}}}
    assert not any("clock_mode" in c for c in cmd)


@pytest.mark.parametrize("args, words", [
    (["--plant", "rig", "--clock-mode", "lockstep"], "realtime only"),
    (["--emulate"], "need --plant rig"),
    (["--plant", "rig", "--rig-params", "/no/such.yaml"], "does not exist"),
])
def test_bringup_refuses_rig_options_that_do_not_fit(args, words):
    proc = subprocess.run([sys.executable, "-m", "pm_bringup.bringup", *args],
                          capture_output=True, text=True, timeout=60, env=env())
    assert proc.returncode == 2 and words in proc.stderr, proc.stderr


# --- a whole trial -----------------------------------------------------------------------

TRIAL_ITERATIONS = 5


def bringup(bags: Path, trial: str, *extra: str, child_env: dict[str, str] | None = None
            ) -> list[dict[str, float]]:
    cmd = [sys.executable, "-m", "pm_bringup.bringup", "--case", "paper_case1",
           "--bags", str(bags), "--trial", trial, "--iterations", str(TRIAL_ITERATIONS),
           "--no-record", *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                          env=child_env or env())
    if proc.returncode != 0:
        logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}"
                         for p in sorted((bags / trial / "logs").glob("*.log")))
        pytest.fail(f"pm_bringup exited {proc.returncode}\nstderr:\n{proc.stderr[-3000:]}\n"
                    f"{logs}")
    with (bags / trial / "summary.csv").open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def test_a_trial_through_driver_and_emulator_learns_like_the_simulator(tmp_path):
    """``pm_bringup --plant rig --emulate``: realtime, from rest with the lead-in, 5 iterations.

    Compared with the simulator's table for the same scenario from rest: the
    offline run, which the lockstep simulator trial reproduces sample for sample
    (tests/ros/test_trial.py).  Tolerance: a realtime trial is not reproducible
    sample for sample -- when the controller takes over, which commands are
    late and held one more sample depend on the machine's load (the suite
    shares 2 cores), and the realtime simulator trial differs from the offline
    table just as much.  So the learned result, the last iteration's RMS e1,
    must lie within a factor of 4 of the simulator's (measured: 0.6x to 2x,
    driver and realtime simulator alike) and below half the first; and no
    iteration may exceed 4 times the simulator's largest.  A driver that loses,
    delays by many samples or misapplies commands does not learn (measured: RMS
    e1 of centimetres; the bound is 1.6e-3 m).  An iteration in between is not held
    to its own simulator value: beside five other test sessions on the 2 cores,
    a burst of late commands put iteration 2 at 8x the simulator's (1.0e-3 m)
    and the trial still learned to 1.2x at iteration 5.
    """
    from pm_description.scenario import load_scenario, paper_scenario_path
    from pm_ilc_controller.simulation import simulate
    import numpy as np

    # The controller's barrier, valve-range and constraint latches are off: on a loaded
    # machine the realtime take-over can touch kb2 in the lead-in (seen: |gamma2| =
    # 1.007 kb2) and late commands can drive u past the valve or x2 past k_s2 for a
    # moment; any latch would end the trial there.  What is compared here is learning.
    # PM_ILC_RT_PRIORITY (pm_ros_common.realtime.apply_realtime_priority, in the emulator too):
    # the loop's processes under SCHED_FIFO, as docs/rig.md recommends for a rig's PC.
    # Every process of this trial sleeps between samples (the emulator on its deadline,
    # the driver in select, the nodes in their executors), so none can starve the
    # machine; without it a saturated machine (load 5 on 2 cores) left the one more
    # process and the two pty hops of the rig path with 50-90 % late commands (measured).
    # Where SCHED_FIFO is refused the nodes say so and run normally.
    rig = bringup(tmp_path, "rig", "--plant", "rig", "--emulate",
                  *(f"--param=pm_ilc_controller:faults.{kind}=false"
                    for kind in ("barrier", "valve_range", "constraint")),
                  child_env=dict(env(), PM_ILC_RT_PRIORITY="10"))
    scenario = load_scenario(paper_scenario_path("paper_case1")).with_values(
        initial_state__mode="rest")
    offline = simulate(scenario, TRIAL_ITERATIONS)
    sim_rms = np.sqrt(np.mean(offline.signals["e1"] ** 2, axis=1))
    assert len(rig) == TRIAL_ITERATIONS
    table = "\n".join(f"{int(r['iteration']):4d}  simulator {s:.3e} m  driver+emulator "
                      f"{r['rms_e1_m']:.3e} m" for s, r in zip(sim_rms, rig))
    print("\nRMS e1 per iteration (paper_case1 from rest):\n" + table)
    assert sim_rms[-1] / 4 < rig[-1]["rms_e1_m"] < 4 * sim_rms[-1], table
    assert rig[-1]["rms_e1_m"] < rig[0]["rms_e1_m"] / 2, table
    assert max(r["rms_e1_m"] for r in rig) < 4 * max(sim_rms), table
    # realtime with the rig: the composed host by default (pm_bringup.bringup.default_host)
    status = (tmp_path / "rig" / "logs" / "pm_loop_host.log").read_text()
    assert "trial complete after" in status


# --- end to end: the controller goes safe on the driver's faults -------------------------

# The controller's watchdog.safe_pressure: recognisable (not P0, the board's own safe
# pressure) but close to it: 1 kPa off P0 moves the paper's plant by about 9.5 mm, and
# reset_fault is refused while the state is past a constraint (20 mm).
CONTROLLER_SAFE_PA = P0 + 500.0


@pytest.fixture
def stack(context, tmp_path):
    """Start the emulator, driver, pm_reference and pm_ilc_controller (realtime, from rest).

    The test node follows controller_status, pressure_command and sim_status.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from std_srvs.srv import Trigger

    from pm_description import interface as api

    node = Node("pm_driver_stack_test", context=context)
    executor = EventsExecutor(context=context)
    executor.add_node(node)
    seen = {"modes": [], "commands": [], "plant": []}

    def on_status(msg) -> None:
        for status in msg.status:
            mode = {kv.key: kv.value for kv in status.values}.get("mode")
            if mode and (not seen["modes"] or seen["modes"][-1] != mode):
                seen["modes"].append(mode)

    node.create_subscription(DiagnosticArray, api.CONTROLLER_STATUS.name, on_status,
                             qos_profile(api.CONTROLLER_STATUS))
    node.create_subscription(msg_type(PRESSURE_COMMAND), PRESSURE_COMMAND.name,
                             lambda m: seen["commands"].append((time.monotonic(),
                                                                m.fluid_pressure)),
                             qos_profile(PRESSURE_COMMAND))
    node.create_subscription(DiagnosticArray, SIM_STATUS.name,
                             lambda m: seen["plant"].append(m.status[0].level[0]),
                             qos_profile(SIM_STATUS))
    reset = node.create_client(Trigger, api.RESET_FAULT.client_name())
    procs: list = []
    emulator = Emulator(tmp_path)
    procs.append(emulator)
    params = ["--ros-args", "--params-file", str(PARAMS)]
    procs.append(Process("pm_rig_driver.driver_node", params + [
        "-p", f"serial.port:={emulator.link}", "-p", "start.min_subscribers:=2",
        "-p", "start.min_command_publishers:=1"], tmp_path))
    procs.append(Process("pm_reference.reference_node", params, tmp_path))
    # The controller's own barrier, constraint and valve-range faults are off and its
    # watchdog is 0.3 s: these tests are about the plant's fault path, and on a loaded
    # machine a realtime loop can touch a barrier, saturate the valve or pause for
    # 0.1 s by itself (seen with two other test suites running; the trial test above
    # covers learning).
    procs.append(Process("pm_ilc_controller.controller_node", params + [
        "-p", f"watchdog.safe_pressure:={CONTROLLER_SAFE_PA}", "-p", "watchdog.timeout:=0.3",
        "-p", "start.min_command_subscribers:=1", "-p", "faults.barrier:=false",
        "-p", "faults.constraint:=false", "-p", "faults.valve_range:=false"], tmp_path))

    def spin_until(cond: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            for p in procs:
                if p.proc.poll() is not None:
                    pytest.fail(f"{what}: a process exited with {p.proc.returncode}")
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout} s waiting for {what}; modes "
                            f"{seen['modes']}\n" + "\n".join(p.output()[-2500:] for p in procs))
            executor.spin_once(timeout_sec=0.01)

    def call_reset():
        assert reset.wait_for_service(timeout_sec=5.0)
        future = reset.call_async(Trigger.Request())
        spin_until(future.done, 5.0, "reset_fault")
        return future.result()

    try:
        spin_until(lambda: seen["modes"][-1:] == ["running"], 40.0, "the controller running")
        t_running = time.monotonic()
        spin_until(lambda: time.monotonic() > t_running + 1.0 and seen["modes"][-1] == "running",
                   10.0, "a second of running")
        yield emulator, seen, spin_until, call_reset
    finally:
        for p in reversed(procs):
            p.stop()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()


def test_the_controller_latches_a_board_fault_and_commands_its_safe_pressure(stack):
    emulator, seen, spin_until, call_reset = stack
    wait_ack(emulator, spin_until, "fault 7 supply pressure low")
    spin_until(lambda: seen["modes"][-1] == "fault", 10.0, "controller_status mode fault")
    latched = time.monotonic()
    # That the ERROR goes out at once (not at the 1 Hz beat) is a wall-clock property;
    # it is tested without one in tests/pure/test_rig_link.py (the status of the pump
    # that read the fault) and test_supervisor.py (the latch on that status).
    spin_until(lambda: time.monotonic() > latched + 0.5, 10.0, "half a second in the fault")
    after = [p for t, p in seen["commands"] if t > latched + 0.05]
    assert after and set(after) == {CONTROLLER_SAFE_PA}
    # Latched: still a fault while the board reports it, and a reset is refused then.
    refused = call_reset()
    assert not refused.success and "supply pressure low" in refused.message
    wait_ack(emulator, spin_until, "clear")
    spin_until(lambda: seen["plant"] and seen["plant"][-1] < PLANT_FAULT_LEVEL, 3.0,
               "the driver's fault to clear")
    assert seen["modes"][-1] == "fault", "the controller keeps the fault until reset_fault"
    # The reset is refused while the state is past a constraint: once the board's fault
    # clears, the controller's hold brings the muscle to rest; the operator tries again.
    deadline = time.monotonic() + 15.0
    while not call_reset().success:
        assert time.monotonic() < deadline, "reset_fault refused for 15 s after the clear"
        wait_until = time.monotonic() + 0.5
        spin_until(lambda: time.monotonic() > wait_until, 2.0, "the next reset attempt")
    spin_until(lambda: seen["modes"][-1] == "running", 10.0, "running again after the reset")


def test_the_controller_watchdog_covers_a_silent_board_and_resumes(stack):
    emulator, seen, spin_until, _reset = stack
    wait_ack(emulator, spin_until, "silent 0.6")
    spin_until(lambda: seen["modes"][-1] == "watchdog", 2.0, "controller_status mode watchdog")
    # silence (0.6 s) shorter than link.fault_after (1 s): no latched fault, the law resumes
    spin_until(lambda: seen["modes"][-1] == "running", 5.0, "running again")
    assert "fault" not in seen["modes"], seen["modes"]
