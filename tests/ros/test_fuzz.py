"""Hostile input on every subscribed topic of a running loop (issue 13, item 10).

A lockstep loop (pm_ilc_controller, pm_reference, pm_sim: real processes) is
attacked from this test process, as another participant on the DDS domain would:

1. before the trial's reference exists: every hostile ``reference_trajectory``
   variant (amplitude x100, empty points, NaN position, t0 + 1000 s, an uneven
   and another dt) and raw bytes that are no message; the controller and the
   simulator refuse each, then the real reference starts the trial;
2. while it runs: thousands of raw messages (``00 01 00 00``, empty, truncated
   real messages, length fields past the end, a big-endian flag, random bytes,
   random mutations) on ``joint_states``, ``reference_trajectory``,
   ``sim_status`` and ``pressure_command``, and typed hostile messages (a
   JointState with one name and two positions, a stamp 1e9 samples ahead, NaN;
   plant faults on ``sim_status``; a second commander answering every state
   with a pressure of its own and with NaN);
3. the hostile publishers leave; ``reset_fault`` and the loop learns on.

It runs twice: on paper case 1 as measured, and on the shipped length-sensor
scenario, where every sample goes through the state estimator (issue 12) and the
fault hold regulates on its estimate: no hostile byte may reach the filter.

Asserted: every process stays alive; the pressure the plant applies (``pressure``)
stays finite and inside the valve range and is never the hostile commander's;
every command not sent by this test is finite and inside the valve range;
``sim_status`` is ERROR naming the second commander while it is there; the
trial recovers (the hold keeps the muscle at rest through the faults, so after
the reset it runs again and closes two more iterations with no new fault).
"""

from __future__ import annotations

import math
import random
import struct
import time
from typing import Any, Callable

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from pm_description import interface as api  # noqa: E402
from pm_description.scenario import SIM_NODE, load_scenario, paper_scenario_path  # noqa: E402
from pm_ros_common.qos import msg_type, qos_profile, with_liveliness  # noqa: E402
from pm_ros_common.reference_codec import trajectory_to_message  # noqa: E402
from pm_ros_common.serialization import (decode_reference, deserialize_or_none,  # noqa: E402
                                         serialize_exact)
from pm_ros_common.stamps import set_stamp, stamp_ns  # noqa: E402

from support.fault_script import HOSTILE_REFERENCES, hostile_messages  # noqa: E402
from support.node_processes import DT_NS, PARAMS, Process  # noqa: E402

pytestmark = pytest.mark.ros

SCENARIO = load_scenario(PARAMS)
#: the same loop with the length-only estimator (issue 12): every sample through the filter
LENGTH_SENSOR = paper_scenario_path("paper_case1_length_sensor")
LOW, HIGH = SCENARIO.valve().min_pressure, SCENARIO.valve().max_pressure
assert (LOW, HIGH) == (load_scenario(LENGTH_SENSOR).valve().min_pressure,
                       load_scenario(LENGTH_SENSOR).valve().max_pressure)
HOSTILE_PA = HIGH - 1234.5          # inside the valve range: only its origin is wrong
SEED = 13
RANDOM_PER_TOPIC = 500              # random and mutated messages per topic (plus the crafted)


def raw_payloads(template: bytes, rng: random.Random, count: int, mutate: bool = True
                 ) -> list[bytes]:
    """Return crafted and random byte strings around a real message's CDR ``template``.

    ``mutate = False``: only bytes that cannot decode as a valid message (before the
    trial's reference is known, a plausible mutation would be a plausible reference).
    """
    out = [b"\x00\x01\x00\x00", b"\x00", b"\x00\x01", template[:4],
           b"\x00\x00\x00\x00" + template[4:],          # the big-endian encapsulation flag
           template[:-1]]
    step = max(1, len(template) // 60)
    out += [template[:n] for n in range(1, len(template), step)]     # truncated
    out += [rng.randbytes(rng.randrange(0, 300)) for _ in range(count // 2 if mutate else count)]
    if mutate:
        out.append(template + b"\xff" * 7)                          # trailing bytes
        offsets = list(range(4, len(template) - 4, 4))
        for offset in rng.sample(offsets, min(len(offsets), 60)):   # lengths past the end
            for length in (0x7FFFFFF0, len(template), 0xFFFFFFFF):
                data = bytearray(template)
                data[offset:offset + 4] = struct.pack("<I", length)
                out.append(bytes(data))
        for _ in range(count - count // 2):
            data = bytearray(template)
            for _ in range(rng.randrange(1, 6)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            out.append(bytes(data))
    return out


class Attacker:
    """Another participant on the domain: hostile publishers, and an eye on the loop."""

    def __init__(self, context: Any) -> None:
        self.node = node = Node("pm_fuzz", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(node)
        self.state_type = msg_type(api.STATE)
        self.command_type = msg_type(api.PRESSURE_COMMAND)
        self.pubs = {
            "joint_states": node.create_publisher(self.state_type, api.STATE.name,
                                                  qos_profile(api.STATE)),
            "reference_trajectory": node.create_publisher(
                msg_type(api.REFERENCE_TRAJECTORY), api.REFERENCE_TRAJECTORY.name,
                with_liveliness(qos_profile(api.REFERENCE_TRAJECTORY),
                                api.REFERENCE_LIVELINESS_LEASE)),
            "sim_status": node.create_publisher(DiagnosticArray, api.SIM_STATUS.name,
                                                qos_profile(api.SIM_STATUS)),
        }
        self.sent_commands: set[bytes] = set()        # raw bytes this test put on the topic
        self.sent_states: set[bytes] = set()
        #: typed hostile states, each sent the moment a real state is seen (stamped as the
        #: next sample, so that it races the plant's own and reaches the content rules)
        self.pending_states: list[Any] = []
        self.applied: list[float] = []                # pm_sim's `pressure`
        self.foreign_ok: list[float] = []             # commands not from this test
        self.newest_state = 0
        self.answer = False                           # the second commander is on
        self.plant_status: dict[str, str] = {}
        self.plant_levels: list[tuple[int, str]] = []
        self.controller: dict[str, str] = {}
        self.modes: list[str] = []
        self.summaries: list[int] = []
        self.answered = 0
        node.create_subscription(msg_type(api.PRESSURE), api.PRESSURE.name, self._on_pressure,
                                 qos_profile(api.LOOP_CONSUMER_QOS))
        node.create_subscription(self.command_type, api.PRESSURE_COMMAND.name, self._on_command,
                                 qos_profile(api.LOOP_CONSUMER_QOS), raw=True)
        node.create_subscription(self.state_type, api.STATE.name, self._on_state,
                                 qos_profile(api.LOOP_CONSUMER_QOS), raw=True)
        node.create_subscription(DiagnosticArray, api.SIM_STATUS.name, self._on_sim_status,
                                 qos_profile(api.SIM_STATUS), raw=True)
        node.create_subscription(DiagnosticArray, api.CONTROLLER_STATUS.name,
                                 self._on_controller, qos_profile(api.CONTROLLER_STATUS))
        node.create_subscription(DiagnosticArray, api.ITERATION_SUMMARY.name,
                                 self._on_summary, qos_profile(api.ITERATION_SUMMARY))
        self.reset_client = node.create_client(Trigger, api.RESET_FAULT.client_name())

    # -- what the loop does ------------------------------------------------------------
    def _on_pressure(self, msg: Any) -> None:
        self.applied.append(msg.fluid_pressure)

    def _on_command(self, data: bytes) -> None:
        if data in self.sent_commands:
            return
        msg = deserialize_or_none(data, self.command_type)
        assert msg is not None, f"{len(data)} undecodable bytes on pressure_command not ours"
        self.foreign_ok.append(msg.fluid_pressure)

    def _on_state(self, data: bytes) -> None:
        if data in self.sent_states:
            return
        msg = deserialize_or_none(data, self.state_type)
        if msg is None or list(msg.name) != [api.JOINT_NAME]:
            return
        stamp = stamp_ns(msg.header.stamp)
        self.newest_state = max(self.newest_state, stamp)
        if self.pending_states:
            hostile, lead = self.pending_states.pop()
            set_stamp(hostile.header.stamp, stamp + lead * DT_NS)
            self.send("joint_states", hostile)
        if self.answer:        # the second commander answers every state, as the controller
            command = self.command_type()
            command.header.stamp = msg.header.stamp
            command.fluid_pressure = HOSTILE_PA if self.answered % 2 == 0 else math.nan
            self.answered += 1
            self.send("pressure_command", command)

    def _on_sim_status(self, data: bytes) -> None:
        msg = deserialize_or_none(data, DiagnosticArray)
        if msg is None:
            return
        for status in msg.status:
            if status.name == SIM_NODE and status.hardware_id == SIM_NODE:
                self.plant_status = {kv.key: kv.value for kv in status.values}
                self.plant_levels.append((ord(status.level), status.message))

    def _on_controller(self, msg: Any) -> None:
        (status,) = msg.status
        self.controller = {kv.key: kv.value for kv in status.values}
        if not self.modes or self.modes[-1] != self.controller["mode"]:
            self.modes.append(self.controller["mode"])

    def _on_summary(self, msg: Any) -> None:
        (status,) = msg.status
        values = {kv.key: kv.value for kv in status.values}
        self.summaries.append(int(values["iteration"]))

    # -- attacks ------------------------------------------------------------------------
    def second_commander(self) -> None:
        """Appear on pressure_command (from then on the plant has two publishers)."""
        self.pubs["pressure_command"] = self.node.create_publisher(
            self.command_type, api.PRESSURE_COMMAND.name, qos_profile(api.PRESSURE_COMMAND))

    def send(self, topic: str, msg: Any) -> None:
        """Publish a message or raw bytes on ``topic`` (bytes on pressure_command remembered)."""
        if topic in ("pressure_command", "joint_states"):   # as bytes: what goes on the wire
            msg = msg if isinstance(msg, bytes) else serialize_message(msg)
            (self.sent_commands if topic == "pressure_command" else self.sent_states).add(msg)
        self.pubs[topic].publish(msg)

    def send_empty(self, topic: str) -> None:
        """Publish an empty payload from a publisher of its own, then drop that publisher.

        Fast DDS never delivers a 0-byte payload to another process, and the writer that
        sent one delivers nothing more after it: the other attacks keep their writer.
        """
        pub = self.pubs[topic]
        throwaway = self.node.create_publisher(pub.msg_type, pub.topic_name, pub.qos_profile)
        throwaway.publish(b"")
        self.node.destroy_publisher(throwaway)

    def burst(self, topic: str, payloads: list[Any], procs: tuple[Process, ...]) -> None:
        """Send ``payloads`` a few at a time, spinning in between.

        Paced: the loop's readers keep the newest message only (keep-last 1), so a
        burst all at once would reach them as one message.
        """
        for i, payload in enumerate(payloads):
            self.send(topic, payload)
            if i % 4 == 3:
                self.spin(0.002, procs)

    def spin(self, seconds: float, procs: tuple[Process, ...]) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.005)
        alive(procs)

    def spin_until(self, cond: Callable[[], bool], timeout: float, what: str,
                   procs: tuple[Process, ...]) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            alive(procs)
            if time.monotonic() > deadline:
                logs = "\n".join(f"--- {p.out_path.name}\n{p.output()[-2500:]}" for p in procs)
                pytest.fail(f"timed out after {timeout} s waiting for {what}; controller "
                            f"{self.controller}; plant {self.plant_levels[-3:]}\n{logs}")
            self.executor.spin_once(timeout_sec=0.01)

    def reset(self, procs: tuple[Process, ...]) -> Any:
        assert self.reset_client.wait_for_service(timeout_sec=5.0)
        future = self.reset_client.call_async(Trigger.Request())
        self.spin_until(future.done, 5.0, "reset_fault", procs)
        return future.result()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


def alive(procs: tuple[Process, ...]) -> None:
    for p in procs:
        if p.proc.poll() is not None:
            pytest.fail(f"{p.out_path.name}: the node exited with {p.proc.returncode}:\n"
                        f"{p.output()[-4000:]}")


def hostile_states() -> list[tuple[Any, int]]:
    """Return typed hostile JointStates, each with its lead (samples after a real one)."""
    out = []
    for names, position, velocity, lead in (
            ([api.JOINT_NAME], [0.0, 0.0], [0.0], 1),     # one name, two positions
            ([api.JOINT_NAME], [0.0], [0.0], 10**9),      # 1e9 samples ahead
            ([api.JOINT_NAME], [math.nan], [0.0], 1),
            ([api.JOINT_NAME], [0.0], [math.inf], 1),
            (["another_joint"], [0.0], [0.0], 1),
            ([], [], [], 1),
            ([api.JOINT_NAME], [0.5], [0.0], 1)):         # beyond the sensor's range
        out.append((msg_type(api.STATE)(name=names, position=position, velocity=velocity),
                    lead))
    return out


def hostile_status(level: int, text: str) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.status = [DiagnosticStatus(level=bytes((level,)), name="pm_fuzz_status", message=text,
                                   hardware_id="pm_fuzz",
                                   values=[KeyValue(key="x" * 300, value="\x00" * 10)])]
    return msg


@pytest.fixture(params=[PARAMS, LENGTH_SENSOR], ids=["as_measured", "length_estimator"])
def loop(request, context, tmp_path):
    """start(module, *-p overrides) -> Process; the attacker; the scenario; torn down by PID."""
    attacker = Attacker(context)
    procs: list[Process] = []
    params = request.param

    def start(module: str, *overrides: str) -> Process:
        args = ["--ros-args", "--params-file", str(params)]
        for o in overrides:
            args += ["-p", o]
        folder = tmp_path / f"logs{len(procs)}"
        folder.mkdir()
        proc = Process(module, args, folder)
        procs.append(proc)
        return proc

    yield start, attacker, load_scenario(params)
    for p in procs:
        p.stop()
    attacker.close()


def test_hostile_input_on_every_topic_crashes_nothing_moves_nothing_and_the_trial_recovers(
        loop, tmp_path):
    start, attacker, scenario = loop
    rng = random.Random(SEED)
    began = time.monotonic()

    def phase(name: str) -> None:     # how long each phase took (-s shows it)
        print(f"[test_fuzz] {time.monotonic() - began:6.1f} s: {name}", flush=True)

    ctl = start("pm_ilc_controller.controller_node", "watchdog.timeout:=1.0",
                "clock_mode:=lockstep", f"buffers.directory:={tmp_path / 'buffers'}")
    # joint_states readers before sample 0: the controller, pm_reference and this test
    # (a flood can push the awaited sample out of the controller's keep-last-1 reader: the
    # simulator resends it after lockstep.stall_warning)
    sim = start("pm_sim_node.sim_node", "clock_mode:=lockstep", "start.min_subscribers:=3",
                "start.min_command_publishers:=1", "lockstep.stall_warning:=1.0")
    procs = (ctl, sim)
    attacker.spin_until(lambda: attacker.pubs["reference_trajectory"].get_subscription_count()
                        >= 2 and attacker.controller.get("mode") == "waiting", 30.0,
                        "the controller and the simulator", procs)

    phase("controller and simulator up")
    # 1. hostile references before the real one: each refused, nothing crashes
    # stamped at the trial's time (pm_sim's epoch is the wall clock's): "t0 + 1000 s" is ahead
    dt_ns = api.sample_period_ns(scenario.sample_rate)
    messages = hostile_messages(time.time_ns() // dt_ns * dt_ns)
    for variant in HOSTILE_REFERENCES:     # one at a time: the latched reader keeps the last
        for proc in procs:
            before = proc.output().count("refused reference_trajectory")
            attacker.send("reference_trajectory", messages[variant])
            attacker.spin_until(lambda: proc.output().count("refused reference_trajectory")
                                > before, 10.0, f"{variant} refused", procs)
    # (rclpy's serialize_message can leave stale bytes after the message, so a prefix may
    # still decode: the real reference, which must not come from here; only bytes that do
    # not decode are sent before the real one)
    real = serialize_message(trajectory_to_message(None, scenario.reference(), 0))
    reference_type = msg_type(api.REFERENCE_TRAJECTORY)
    undecodable = [p for p in raw_payloads(real, rng, 100, mutate=False)
                   if isinstance(decode_reference(p, reference_type), str)]
    assert len(undecodable) > 100, len(undecodable)
    attacker.burst("reference_trajectory", undecodable, procs)
    attacker.spin_until(lambda: int(attacker.controller.get("references_refused", 0))
                        >= len(HOSTILE_REFERENCES), 20.0, "the controller's refusals", procs)
    assert attacker.controller["mode"] == "waiting"
    for variant, words in (("amplitude x100", "not inside the constraint"),
                           ("t0 + 1000 s", "after the newest state stamp"),
                           ("NaN position", "is not finite")):
        assert "refused reference_trajectory" in ctl.output() and words in ctl.output(), variant
    assert "refused reference_trajectory" in sim.output()

    phase("hostile references refused")
    # the real reference node: the trial starts
    ref = start("pm_reference.reference_node", "liveliness.lease:=1.0")
    procs = (ctl, sim, ref)
    attacker.spin_until(lambda: len(attacker.summaries) >= 1, 60.0, "iteration 1", procs)
    assert int(attacker.plant_status.get("references_refused", 0)) >= len(HOSTILE_REFERENCES)

    phase("iteration 1 closed")
    # 2. thousands of raw messages and typed hostile ones while the trial runs
    templates = {
        "joint_states": serialize_exact(hostile_states()[6][0]),
        "reference_trajectory": real,
        "sim_status": serialize_exact(hostile_status(0, "ok")),
        "pressure_command": serialize_exact(attacker.command_type(fluid_pressure=HOSTILE_PA)),
    }
    sent = 0
    for topic, template in templates.items():
        if topic == "pressure_command":      # last: from here the plant has two commanders
            attacker.second_commander()
            attacker.spin_until(lambda: attacker.pubs["pressure_command"]
                                .get_subscription_count() >= 1, 10.0, "the plant matched", procs)
        payloads = raw_payloads(template, rng, RANDOM_PER_TOPIC)
        attacker.send_empty(topic)
        attacker.burst(topic, payloads, procs)
        sent += len(payloads)
        phase(f"{len(payloads)} raw messages on {topic}")
        if topic == "joint_states":
            attacker.pending_states += hostile_states()
            attacker.spin_until(lambda: not attacker.pending_states, 20.0,
                                "the hostile states sent", procs)
        if topic == "sim_status":
            for variant in HOSTILE_REFERENCES:
                attacker.send("reference_trajectory", messages[variant])
            attacker.send("sim_status", hostile_status(api.PLANT_FAULT_LEVEL, "hostile fault"))
            attacker.send("sim_status", hostile_status(255, "level 255"))
        attacker.spin(0.1, procs)
    assert sent >= 2000, sent
    # the second commander also answers each state with a pressure of its own, then NaN; a
    # lockstep plant waits meanwhile (it resends its sample every lockstep.stall_warning)
    attacker.answer = True
    # (the graph may not know this node's name yet when the plant looks: its endpoint id is
    # named either way)
    attacker.spin_until(lambda: any(level == api.PLANT_FAULT_LEVEL and "second commander" in text
                                    and text.count("(gid ") == 2 for level, text
                                    in attacker.plant_levels), 20.0,
                        "sim_status ERROR naming both publishers", procs)
    attacker.spin_until(lambda: attacker.answered >= 2, 20.0, "hostile answers", procs)
    attacker.answer = False
    attacker.spin_until(lambda: int(attacker.plant_status.get("foreign_commands", 0)) >= 50
                        and int(attacker.plant_status.get("malformed_commands", 0)) > 0, 10.0,
                        "sim_status counting the refused commands", procs)   # (1 Hz status)

    phase("the second commander refused")
    # 3. the attackers leave; the trial recovers
    for topic in list(attacker.pubs):
        attacker.node.destroy_publisher(attacker.pubs.pop(topic))
    attacker.spin_until(lambda: attacker.plant_levels
                        and attacker.plant_levels[-1][0] != api.PLANT_FAULT_LEVEL, 20.0,
                        "sim_status without the ERROR", procs)
    attacker.spin_until(lambda: attacker.controller.get("mode") in ("fault", "running"), 10.0,
                        "the controller's mode", procs)
    if attacker.controller["mode"] == "fault":
        deadline = time.monotonic() + 10.0
        while not attacker.reset(procs).success:
            assert time.monotonic() < deadline, attacker.controller
            attacker.spin(0.5, procs)
    # resuming, then at the next iteration boundary a lead-in from the measured state and
    # the law again.  The hold (issue 12) kept the muscle at rest through the faults, so
    # the lead-in starts from rest and the loop learns on: two more iterations, no new fault.
    modes_before = len(attacker.modes)
    summaries_before = len(attacker.summaries)
    attacker.spin_until(lambda: "running" in attacker.modes[modes_before:], 20.0,
                        "running again", procs)
    applied = len(attacker.applied)
    attacker.spin_until(lambda: len(attacker.applied) >= applied + 1000, 30.0,
                        "1000 more samples", procs)
    attacker.spin_until(lambda: len(attacker.summaries) >= summaries_before + 2, 30.0,
                        "two more iterations closed", procs)
    assert "fault" not in attacker.modes[modes_before:], attacker.modes
    if scenario.controller().estimator == "kalman":
        assert "state from a steady-state Kalman filter (length only)" in ctl.output()

    phase("recovered")
    assert attacker.applied and all(math.isfinite(p) and LOW <= p <= HIGH
                                    for p in attacker.applied)
    assert HOSTILE_PA not in attacker.applied, "the plant applied the second commander's"
    assert attacker.foreign_ok and all(math.isfinite(p) and LOW <= p <= HIGH
                                       for p in attacker.foreign_ok)
    # what the controller refused (the typed hostile states race the plant's own samples for
    # a keep-last-1 reader, so which rules they reach varies; each rule has its own tests)
    rejected = {k: int(v) for k, v in attacker.controller.items() if k.startswith("rejected_")}
    print(f"[test_fuzz] controller: {sorted(rejected.items())}; plant: "
          f"{ {k: v for k, v in attacker.plant_status.items() if k.endswith('_commands')} }")
    assert rejected["rejected_malformed"] > 0 and rejected["rejected_total"] >= 100, rejected
    alive(procs)
