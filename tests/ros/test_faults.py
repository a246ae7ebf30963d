"""The controller's safety behaviour through DDS (docs/faults.md, rows 1-5).

A real pm_ilc_controller process is fed by a scripted plant in this test process.

The wiring test: the rules themselves are the supervisor's, driven sample by sample
in tests/pure/test_supervisor.py; here each row is provoked once through the node's
topics, service and parameters.

The scripted plant publishes ``joint_states`` sample by sample (waiting for each
answer, as a lockstep plant does), the latched ``reference_trajectory`` (t0 = 0, no
lead-in) and ``sim_status``; it checks each ``pressure_command`` against the same law
object run here, and follows ``controller_status``.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import pytest

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from pm_description import interface as api  # noqa: E402
from pm_ros_common.qos import msg_type, qos_profile, with_liveliness  # noqa: E402
from pm_ros_common.stamps import set_stamp, stamp_ns  # noqa: E402
from pm_description.scenario import CONTROLLER_NODE  # noqa: E402
from pm_ilc_controller.hold import HoldSettings, SafeHold  # noqa: E402
from pm_ros_common.reference_codec import trajectory_to_message  # noqa: E402

from support.fault_script import (N, REFERENCE, SAFE_PA, SCENARIO, WATCHDOG_S,  # noqa: E402
                                  ExpectedLaw, state_of)
from support.node_processes import DT_NS, PARAMS, Process  # noqa: E402

pytestmark = pytest.mark.ros


class ScriptedPlant:
    """The plant side of the contract, driven by the test."""

    def __init__(self, context: Any) -> None:
        self.node = Node("pm_fault_test_plant", context=context)
        self.executor = EventsExecutor(context=context)
        self.executor.add_node(self.node)
        node = self.node
        self.state_pub = node.create_publisher(msg_type(api.STATE), api.STATE.name,
                                               qos_profile(api.STATE))
        self.trajectory_pub = node.create_publisher(
            msg_type(api.REFERENCE_TRAJECTORY), api.REFERENCE_TRAJECTORY.name,
            with_liveliness(qos_profile(api.REFERENCE_TRAJECTORY), api.REFERENCE_LIVELINESS_LEASE))
        self.status_pub = node.create_publisher(DiagnosticArray, api.SIM_STATUS.name,
                                                qos_profile(api.SIM_STATUS))
        self.commands: dict[int, list[float]] = {}
        self.command_log: list[tuple[int, float]] = []
        self.status: dict[str, str] = {}
        self.modes: list[str] = []
        node.create_subscription(msg_type(api.PRESSURE_COMMAND), api.PRESSURE_COMMAND.name,
                                 self._on_command, qos_profile(api.PRESSURE_COMMAND))
        node.create_subscription(DiagnosticArray, api.CONTROLLER_STATUS.name, self._on_status,
                                 qos_profile(api.CONTROLLER_STATUS), raw=True)
        self.reset_client = node.create_client(Trigger, api.RESET_FAULT.client_name())
        self.param_client = node.create_client(SetParameters,
                                               f"/{CONTROLLER_NODE}/set_parameters")
        self.procs: tuple[Process, ...] = ()

    def _on_command(self, msg: Any) -> None:
        t = stamp_ns(msg.header.stamp)
        self.commands.setdefault(t, []).append(msg.fluid_pressure)
        self.command_log.append((t, msg.fluid_pressure))

    def _on_status(self, data: bytes) -> None:
        from pm_ros_common.serialization import deserialize_or_none

        msg = deserialize_or_none(data, DiagnosticArray)   # raw: a test below sends garbage
        if msg is None or len(msg.status) != 1 or msg.status[0].name == "hostile":
            return
        (status,) = msg.status
        self.status = {kv.key: kv.value for kv in status.values}
        if not self.modes or self.modes[-1] != self.status["mode"]:
            self.modes.append(self.status["mode"])

    def spin_until(self, cond: Callable[[], bool], timeout: float, what: str) -> float:
        start = time.monotonic()
        deadline = start + timeout
        while not cond():
            for p in self.procs:
                if p.proc.poll() is not None:
                    pytest.fail(f"{what}: node exited with {p.proc.returncode}:\n{p.output()}")
            if time.monotonic() > deadline:
                logs = "\n".join(p.output() for p in self.procs)
                pytest.fail(f"timed out after {timeout} s waiting for {what}; status "
                            f"{self.status}\n{logs}")
            self.executor.spin_once(timeout_sec=0.01)
        return time.monotonic() - start

    def start(self, controller: Process) -> None:
        self.procs = (controller,)
        self.trajectory_pub.publish(trajectory_to_message(None, REFERENCE, 0))
        self.spin_until(lambda: self.state_pub.get_subscription_count() >= 1
                        and self.status.get("mode") == "running", 30.0, "controller running")

    def publish(self, n: int | None = None, x1: float | None = None, x2: float | None = None,
                names: list[str] | None = None, stamp_ns_: int | None = None) -> int:
        msg = msg_type(api.STATE)()
        msg.name = [api.JOINT_NAME] if names is None else names
        t = n * DT_NS if stamp_ns_ is None else stamp_ns_
        if x1 is None:
            x1, x2 = state_of(n)
        msg.position = [x1]
        msg.velocity = [x2]
        set_stamp(msg.header.stamp, t)
        self.state_pub.publish(msg)
        return t

    def step(self, n: int, x1: float | None = None, x2: float | None = None) -> float:
        """Publish sample n and wait for its answer; returns the commanded pressure."""
        t = self.publish(n, x1, x2)
        self.spin_until(lambda: t in self.commands, 10.0, f"the command for sample {n}")
        return self.commands[t][-1]

    def reset(self) -> Any:
        assert self.reset_client.wait_for_service(timeout_sec=5.0)
        future = self.reset_client.call_async(Trigger.Request())
        self.spin_until(future.done, 5.0, "reset_fault")
        return future.result()

    def set_parameters(self, **values: float) -> list[Any]:
        assert self.param_client.wait_for_service(timeout_sec=5.0)
        request = SetParameters.Request()
        request.parameters = [Parameter(name.replace("__", "."), value=v).to_parameter_msg()
                              for name, v in values.items()]
        future = self.param_client.call_async(request)
        self.spin_until(future.done, 5.0, "set_parameters")
        return future.result().results

    def plant_status(self, level: bytes, message: str) -> None:
        status = DiagnosticStatus(level=level, name="pm_sim", message=message,
                                  hardware_id="pm_sim",
                                  values=[KeyValue(key="clock_mode", value="lockstep")])
        msg = DiagnosticArray()
        msg.status = [status]
        self.status_pub.publish(msg)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


@pytest.fixture
def rig(context, tmp_path):
    """(plant, start_controller(*-p overrides)) with everything torn down afterwards."""
    plant = ScriptedPlant(context)
    procs: list[Process] = []

    def start_controller(*overrides: str) -> Process:
        # The scripted states are no plant's: a fault is answered with the plain safe
        # pressure so that each test names it; the hold has its own test (hold.mode:=regulate).
        args = ["--ros-args", "--params-file", str(PARAMS), "-p", f"watchdog.timeout:={WATCHDOG_S}",
                "-p", f"watchdog.safe_pressure:={SAFE_PA}", "-p", "hold.mode:=safe_pressure"]
        for o in overrides:
            args += ["-p", o]
        proc = Process("pm_ilc_controller.controller_node", args, tmp_path)
        procs.append(proc)
        plant.start(proc)
        return proc

    yield plant, start_controller
    for p in procs:
        p.stop()
    plant.close()


def test_bad_state_samples_are_rejected_counted_and_never_reach_the_law(rig):
    plant, start = rig
    controller = start("watchdog.timeout:=10.0")  # the waits below must not trip it
    expected = ExpectedLaw()
    bad = {   # after valid sample n: (rule, publish kwargs)
        20: ("non_finite", dict(x1=math.nan, x2=0.0)),
        21: ("non_finite", dict(x1=0.0, x2=math.inf)),
        30: ("out_of_range", dict(x1=0.5, x2=0.0)),
        40: ("wrong_joint", dict(x1=0.0, x2=0.0, names=["some_other_joint"])),
        50: ("stamp_repeated", dict(x1=0.0, x2=0.0, stamp_ns_=50 * DT_NS)),
        60: ("stamp_backwards", dict(x1=0.0, x2=0.0, stamp_ns_=10 * DT_NS)),
        70: ("off_grid", dict(x1=0.0, x2=0.0, stamp_ns_=70 * DT_NS + 400_000)),
    }
    counts: dict[str, int] = {}
    for n in range(100):
        x1, x2 = state_of(n)
        assert plant.step(n) == expected.pressure(n, x1, x2), f"sample {n}"
        if n in bad:
            rule, kwargs = bad[n]
            counts[rule] = counts.get(rule, 0) + 1
            plant.publish(None if "stamp_ns_" in kwargs else n + 1, **kwargs)
            # The controller keeps only the newest state (depth 1): wait until this one
            # is counted before the next goes out (controller_status, 1 Hz).
            total = sum(counts.values())
            plant.spin_until(lambda: int(plant.status.get("rejected_total", 0)) == total,
                             5.0, f"rejection {total} ({rule})")
    # Rejected samples are not answered: one command per valid stamp, none for the others.
    assert all(len(v) == 1 for v in plant.commands.values())
    assert sorted(plant.commands) == [n * DT_NS for n in range(100)]
    for rule, count in counts.items():
        assert int(plant.status[f"rejected_{rule}"]) == count, rule
    assert plant.status["mode"] == "running"
    log = controller.output()
    for rule in counts:
        assert f"rejected state sample ({rule}" in log
    assert "nan" in log and "0.5" in log and "some_other_joint" in log   # logged with the value


def test_bytes_that_are_no_joint_state_are_rejected_as_malformed_and_the_node_lives_on(rig):
    """Raw payloads rclpy cannot decode on joint_states: counted, never answered, no crash."""
    plant, start = rig
    controller = start("watchdog.timeout:=10.0")
    expected = ExpectedLaw()
    whole = serialize_message(msg_type(api.STATE)(name=[api.JOINT_NAME], position=[0.0],
                                                  velocity=[0.0]))
    # (an empty payload never reaches the subscriber: DDS sends no sample for it)
    garbage = [b"\x00\x01\x00\x00", whole[:len(whole) // 2],
               b"\x00\x01\x00\x00" + (10**9).to_bytes(4, "little") + b"x" * 16]
    sent = 0
    for n in range(40):
        x1, x2 = state_of(n)
        assert plant.step(n) == expected.pressure(n, x1, x2), f"sample {n}"
        if n % 8 == 3:
            plant.state_pub.publish(garbage[sent % len(garbage)])
            sent += 1
            plant.spin_until(lambda: int(plant.status.get("rejected_malformed", 0)) == sent,
                             5.0, f"malformed rejection {sent}")
    assert controller.proc.poll() is None
    assert sorted(plant.commands) == [n * DT_NS for n in range(40)]
    assert plant.status["mode"] == "running"
    assert "rejected state sample (malformed" in controller.output()


def test_watchdog_commands_the_safe_pressure_and_resumes_with_valid_samples(rig):
    plant, start = rig
    start()
    for n in range(50):
        plant.step(n)
    last_sent = time.monotonic()
    # Silence: the watchdog trips within its deadline (plus one check period, timeout/5).
    plant.spin_until(lambda: plant.status.get("mode") == "watchdog", 5.0, "watchdog")
    noticed = time.monotonic() - last_sent
    assert noticed >= WATCHDOG_S
    assert "no valid joint_states for" in plant.status["reason"]
    silence = float(plant.status["reason"].split(" for ")[1].split(" s")[0])
    assert WATCHDOG_S <= silence    # never early; how late is a figure of bench/latency.py
    plant.spin_until(lambda: plant.command_log[-1][1] == SAFE_PA, 2.0, "the safe command")
    safe_stamp = plant.command_log[-1][0]
    assert safe_stamp == 49 * DT_NS   # the newest sample answered: a plant takes it as a re-answer
    # Bad samples do not end it: only valid ones do.
    plant.publish(50, x1=math.nan, x2=0.0)
    plant.spin_until(lambda: int(plant.status.get("watchdog_trips", 0)) == 1, 2.0, "status")
    assert plant.status["mode"] == "watchdog"
    n = 50 + round(noticed / 1e-3) + 5      # the plant's clock went on
    pressure = plant.step(n)
    assert pressure != SAFE_PA
    plant.spin_until(lambda: plant.status.get("mode") == "running", 2.0, "running again")
    assert plant.status["reason"] == "valid samples returned"


def test_a_constraint_breach_latches_until_reset_and_resumes_at_the_boundary(rig):
    plant, start = rig
    controller = start()
    for n in range(100):
        plant.step(n)
    x1 = SCENARIO.position_limit * 1.01            # past k_s1, within the sensor's range
    assert plant.step(100, x1, 0.0) == SAFE_PA
    plant.spin_until(lambda: plant.status.get("mode") == "fault", 2.0, "fault")
    assert plant.status["fault_kind"] == "constraint"
    assert repr(x1) in plant.status["reason"]
    for n in range(101, 150):                        # latched: valid samples get the safe P
        assert plant.step(n) == SAFE_PA
    # A reset while the samples have stopped is refused (its cause can't be judged) ...
    t_quiet = time.monotonic()
    plant.spin_until(lambda: time.monotonic() - t_quiet > WATCHDOG_S * 1.5, 2.0, "quiet")
    refused = plant.reset()
    assert not refused.success and "no valid state" in refused.message
    # ... as it is while the state is still past the constraint ...
    plant.step(150, x1, 0.0)
    refused = plant.reset()
    assert not refused.success and "still at or past a constraint" in refused.message
    # ... and accepted once valid samples inside the constraints flow again.
    plant.step(151)
    accepted = plant.reset()
    assert accepted.success, accepted.message
    plant.spin_until(lambda: plant.status.get("mode") == "resuming", 2.0, "resuming")
    for n in range(152, N):                          # the safe pressure until the boundary
        assert plant.step(n) == SAFE_PA
    # At the boundary the state is on the orbit: no lead-in; learning resumes from the last
    # finished buffers (none finished: zeros), iteration 1 again.
    p = plant.step(N, float(REFERENCE.x1[0]), float(REFERENCE.x2[0]))
    assert p != SAFE_PA
    plant.spin_until(lambda: plant.status.get("mode") == "running", 2.0, "running")
    assert plant.status["faults_latched"] == "1"
    assert "FAULT (constraint)" in controller.output()


def test_the_hold_answers_a_fault_and_a_reset_returns_to_the_law(rig):
    plant, start = rig
    start("hold.mode:=regulate")
    for n in range(100):
        plant.step(n)
    valve = SCENARIO.valve()
    hold = SafeHold(HoldSettings(), SCENARIO.plant(), SCENARIO.nominal_pressure,
                    (valve.min_pressure, valve.max_pressure), DT_NS * 1e-9, REFERENCE.period,
                    SCENARIO.position_limit)
    x1 = SCENARIO.position_limit * 1.01            # past k_s1
    hold.start(x1)
    assert plant.step(100, x1, 0.05) == pytest.approx(hold.command(x1, 0.05), rel=1e-9)
    plant.spin_until(lambda: plant.status.get("mode") == "fault", 2.0, "fault")
    assert plant.status["fault_kind"] == "constraint"
    # Latched: every sample is answered by the hold (it brakes the velocity, ramps to rest).
    for n in range(101, 150):
        x = (x1 * (150 - n) / 50, 0.05 * (150 - n) / 50)
        pressure = plant.step(n, *x)
        assert pressure == pytest.approx(hold.command(*x), rel=1e-9) and pressure != SAFE_PA
    assert plant.step(150, 0.0, 0.0) == pytest.approx(hold.command(0.0, 0.0), rel=1e-9)
    accepted = plant.reset()
    assert accepted.success, accepted.message
    plant.spin_until(lambda: plant.status.get("mode") == "resuming", 2.0, "resuming")
    for n in range(151, N):                          # the hold until the boundary
        assert plant.step(n, 0.0, 0.0) == pytest.approx(hold.command(0.0, 0.0), rel=1e-9)
    # At the boundary, at rest: a one-period lead-in, then learning at the next boundary.
    plant.step(N, 0.0, 0.0)
    plant.spin_until(lambda: plant.status.get("mode") == "running", 2.0, "running")
    assert f"lead-in of {N} samples" in plant.status["reason"]


def test_a_barrier_crossing_latches_a_fault_and_is_answered_with_the_safe_pressure(rig):
    plant, start = rig
    start()
    for n in range(10):
        plant.step(n)
    settings = SCENARIO.controller()
    x1 = float(REFERENCE.x1[10]) + settings.kb1 * 1.02   # |e1| >= kb1, |x1| < k_s1
    assert abs(x1) < SCENARIO.position_limit
    assert plant.step(10, x1, float(REFERENCE.x2[10])) == SAFE_PA
    plant.spin_until(lambda: plant.status.get("mode") == "fault", 2.0, "fault")
    assert plant.status["fault_kind"] == "barrier"
    assert plant.step(11) == SAFE_PA


def test_a_command_outside_the_valve_range_latches_a_fault(rig):
    plant, start = rig
    # A valve that can give only P0 +- 200 Pa: the law's first sizeable command is outside.
    p0 = SCENARIO.nominal_pressure
    start(f"valve.min_pressure:={p0 - 200.0}", f"valve.max_pressure:={p0 + 200.0}",
          f"watchdog.safe_pressure:={p0}")
    pressures = [plant.step(n) for n in range(50)]
    assert pressures[-1] == p0
    plant.spin_until(lambda: plant.status.get("mode") == "fault", 2.0, "fault")
    assert plant.status["fault_kind"] == "valve_range"
    assert "outside the valve range" in plant.status["reason"]


def test_a_plant_fault_latches_and_reset_is_refused_while_the_plant_still_reports_it(rig):
    plant, start = rig
    start()
    for n in range(20):
        plant.step(n)
    plant.plant_status(DiagnosticStatus.ERROR, "board: pressure sensor fault")
    plant.spin_until(lambda: plant.status.get("mode") == "fault", 2.0, "fault")
    assert plant.status["fault_kind"] == "plant"
    assert "board: pressure sensor fault" in plant.status["reason"]
    plant.spin_until(lambda: plant.command_log[-1][1] == SAFE_PA, 2.0, "the safe command")
    plant.step(20)
    refused = plant.reset()
    assert not refused.success and "still reports a fault" in refused.message
    plant.plant_status(DiagnosticStatus.OK, "")
    plant.step(21)
    plant.spin_until(lambda: plant.reset().success, 5.0, "reset accepted")
    assert plant.status["mode"] in ("resuming", "fault")
    plant.spin_until(lambda: plant.status.get("mode") == "resuming", 2.0, "resuming")


def test_runtime_parameters_are_checked_and_take_effect_at_the_next_iteration(rig):
    plant, start = rig
    controller = start()
    old = SCENARIO.controller()
    expected = ExpectedLaw(old)
    for n in range(300):
        x1, x2 = state_of(n)
        assert plant.step(n) == expected.pressure(n, x1, x2)
    # Remark 2: kb1 < ks1 - sup|x1r| = 5 mm.  Refused, naming the rule and the value.
    (result,) = plant.set_parameters(bounds__kb1=0.006)
    assert not result.successful
    assert "Remark 2" in result.reason and "0.006" in result.reason
    (result,) = plant.set_parameters(controller__law="pd")
    assert not result.successful and "cannot change while the node runs" in result.reason
    (result,) = plant.set_parameters(gains__k2=70.0)
    assert result.successful   # (rclpy passes no reason on success: the log says when)
    assert "accepted gains.k2 = 70.0: applied at the next iteration boundary" in \
        controller.output()
    # The rest of iteration 1 still runs the old gains ...
    for n in range(300, N):
        x1, x2 = state_of(n)
        assert plant.step(n) == expected.pressure(n, x1, x2), f"sample {n}"
    # ... and iteration 2 the new ones, from the same learned buffers.
    expected.law.finish_iteration()
    expected.law.update_settings(SCENARIO.with_values(gains__k2=70.0).controller())
    expected.law.start_iteration()
    expected.iteration = 1
    for n in range(N, N + 200):
        x1, x2 = state_of(n)
        assert plant.step(n) == expected.pressure(n, x1, x2), f"sample {n}"


def test_pm_ilc_ctl_shows_the_status_resets_and_sets_parameters_from_a_terminal(rig):
    import subprocess
    import sys
    import threading

    from support.node_processes import child_env

    plant, start = rig
    start("watchdog.timeout:=30.0")
    for n in range(10):
        plant.step(n)
    x1 = SCENARIO.position_limit * 1.01
    plant.step(10, x1, 0.0)
    plant.spin_until(lambda: plant.status.get("mode") == "fault", 2.0, "fault")
    env = child_env()

    def ctl(*args: str) -> subprocess.CompletedProcess[str]:
        """Run pm_ilc_ctl while this process keeps answering the graph (spinning)."""
        box: list[subprocess.CompletedProcess[str]] = []
        thread = threading.Thread(target=lambda: box.append(subprocess.run(
            [sys.executable, "-m", "pm_bringup.ctl_cli", *args], capture_output=True,
            text=True, env=env, timeout=60)))
        thread.start()
        plant.spin_until(lambda: not thread.is_alive(), 60.0, f"pm_ilc_ctl {args}")
        return box[0]

    status = ctl("status")
    assert status.returncode == 0, status.stderr
    assert status.stdout.startswith("fault: constraint:") and "mode: fault" in status.stdout
    refused = ctl("set", "bounds.kb1=0.006")
    assert refused.returncode == 1 and "Remark 2" in refused.stdout
    accepted = ctl("set", "gains.k2=55.0")
    assert accepted.returncode == 0 and "accepted" in accepted.stdout
    refused_reset = ctl("reset")
    assert refused_reset.returncode == 1 and "still at or past a constraint" in refused_reset.stdout
    plant.step(11)                                   # back inside the constraints
    reset = ctl("reset")
    assert reset.returncode == 0 and "cleared" in reset.stdout, reset.stdout + reset.stderr
    again = ctl("reset")
    assert again.returncode == 1 and "no latched fault" in again.stdout
    bad = ctl("set", "gains.k2")
    assert bad.returncode == 2 and "NAME=VALUE" in bad.stderr


def test_pm_ilc_ctl_status_survives_hostile_bytes_on_controller_status(rig):
    """Bytes that are no DiagnosticArray, and an array of two statuses, are skipped.

    pm_ilc_ctl starts first, while only the hostile messages are on the topic; it must
    wait for the controller's status instead of dying on them.
    """
    import subprocess
    import sys
    import threading

    from support.node_processes import child_env

    plant, start = rig
    hostile = plant.node.create_publisher(DiagnosticArray, api.CONTROLLER_STATUS.name,
                                          qos_profile(api.CONTROLLER_STATUS))
    two = DiagnosticArray(status=[DiagnosticStatus(name="hostile"),
                                  DiagnosticStatus(name="hostile")])
    payloads = [b"\x00\x01\x00\x00", b"\x00\x01\x00\x00\xff\xff\xff\x7f", two]
    timer = plant.node.create_timer(0.005, lambda: hostile.publish(payloads[
        int(time.monotonic() * 1000) % len(payloads)]))
    box: list[subprocess.CompletedProcess[str]] = []
    thread = threading.Thread(target=lambda: box.append(subprocess.run(
        [sys.executable, "-m", "pm_bringup.ctl_cli", "--timeout", "30", "status"],
        capture_output=True, text=True, env=child_env(), timeout=60)))
    thread.start()
    until = time.monotonic() + 1.5                    # only hostile messages so far
    plant.spin_until(lambda: time.monotonic() > until or not thread.is_alive(), 10.0,
                     "pm_ilc_ctl reading the hostile messages")
    assert thread.is_alive(), box[0].stdout + box[0].stderr
    start("watchdog.timeout:=30.0")
    plant.spin_until(lambda: not thread.is_alive(), 60.0, "pm_ilc_ctl status")
    plant.node.destroy_timer(timer)
    (status,) = box
    assert status.returncode == 0, status.stdout + status.stderr
    assert "mode: " in status.stdout and "Traceback" not in status.stderr
