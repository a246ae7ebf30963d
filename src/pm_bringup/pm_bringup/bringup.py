"""``pm_bringup``: run a recorded trial -- every node its own process (no launch).

Starts the recorder, the controller, the reference and the simulator (in that
order, so every subscriber is up before the first sample), shows progress per
iteration, stops every process cleanly after N learning iterations, and prints
where the bag and the summary are::

    pm_bringup --case paper_case1 --iterations 20 --clock-mode lockstep

Everything of a trial goes into ``bags/<trial>/``, which is the rosbag2 bag
(``metadata.yaml`` + ``<trial>_0.mcap``; ``ros2 bag info bags/<trial>`` reads
it) and also holds ``params.yaml`` (the full scenario as run),
``summary.csv`` (the per-iteration table), ``buffers/`` (the learning buffers
of every finished iteration) and ``logs/`` (each node's output).

The nodes run on the sample stamps, not on ROS time, so none of them needs
``use_sim_time``; in lockstep the simulator still publishes ``/clock`` for
tools that do.  DDS discovery stays on this machine by default: when
``ROS_AUTOMATIC_DISCOVERY_RANGE`` is unset, the trial runs with ``LOCALHOST``
(:func:`trial_environment`); ``scripts/rosns`` also keeps its traffic off the network.
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence


from pm_description.scenario import PAPER_CASES, Scenario, ScenarioError, load_scenario, \
    paper_scenario_path, parse_overrides
from pm_description.trajectory import TrajectoryError

from pm_ilc_controller.preconditions import check_preconditions
from pm_ilc_controller.metrics import COLUMNS, Limits, format_table, true_error_rms, \
    write_csv, summary_rows as metric_summary_rows
from pm_ros_common.realtime import PRIORITY_ENV

from .trial_lock import TrialLock
from .checks import check_iterations, check_node_params, check_trial_name, trial_namespace, \
    with_absolute_files

__all__ = ["main", "TrialProcesses", "NodeProcess", "node_command", "trial_environment",
           "discovery_report"]

#: The variable with which ROS 2 (Jazzy) bounds automatic discovery, and bring-up's default.
DISCOVERY_RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
DEFAULT_DISCOVERY_RANGE = "LOCALHOST"

#: how long bring-up waits, once the plant or the learned count says the trial is over, for
#: the controller's summaries while this process has not discovered their publisher yet
#: (a loaded machine); once it has, 2 s (the plant is complete) or 5 s (it is not) suffice
SUMMARY_GRACE_S = 10.0
#: how often bring-up looks for a second publisher of the loop's topics in its namespace [s]
GRAPH_CHECK_PERIOD_S = 0.5
#: before starting its nodes, how long bring-up listens for nodes already in its namespace [s]
NAMESPACE_CHECK_S = 1.5
#: how long bring-up waits for discovery to name a second publisher it found, for the line
#: that stops the trial [s]
INTRUDER_NAMING_S = 3.0
#: when another bring-up on this machine holds the trial's lock (trial_lock.py), how long
#: discovery is given to name its nodes for the refusal [s]
NAMING_WAIT_S = 10.0
#: controller modes whose start and end bring-up prints with the reason (controller_status)
NOTABLE_MODES = ("watchdog", "fault", "resuming")
#: the controller's fault_kind for a learning-buffer save that failed
BUFFER_SAVE_FAULT = "buffer_save"

NODE_MODULES = {
    "pm_recorder": "pm_bag.recorder_node",
    "pm_ilc_controller": "pm_ilc_controller.controller_node",
    "pm_reference": "pm_reference.reference_node",
    "pm_sim": "pm_sim_node.sim_node",
    "pm_rig_driver": "pm_rig_driver.driver_node",
    "pm_foxglove_bridge": "pm_foxglove_bridge.bridge_node",
}
#: nodes that stay on the normal scheduler under --rt-priority: they are not the loop
_OFF_LOOP_NODES = ("pm_recorder", "pm_foxglove_bridge")
PLANTS = ("sim", "rig")   # --plant: the simulator, or the rig driver (docs/rig.md)
#: --host: every node its own process, or the plant, the reference and the controller in one
#: (loop_host.py)
HOSTS = ("separate", "composed")
#: the composed host's process (the plant, pm_reference and pm_ilc_controller on one executor)
LOOP_HOST = "pm_loop_host"
_PLANT_NODES = ("pm_sim", "pm_rig_driver", "pm_board_emulator", LOOP_HOST)
#: Safety settings for lockstep trials: a simulated plant waits for its command, so a
#: pause of the loop (a loaded machine) is no danger, and a short watchdog would
#: only interrupt a deterministic trial; a dead peer is still noticed within 1 s, and
#: the controller's clock_mode keeps the wall clock (watchdog, liveliness) from commanding.
LOCKSTEP_SAFETY = {"pm_ilc_controller": {"watchdog.timeout": 1.0, "clock_mode": "lockstep"},
                   "pm_reference": {"liveliness.lease": 1.0}}


def trial_environment(environ: Mapping[str, str]) -> dict[str, str]:
    """Return the environment of a trial's processes: *environ* with local-only discovery.

    Where :data:`DISCOVERY_RANGE` is unset (or empty, which ROS 2 reads as unset) it
    becomes :data:`DEFAULT_DISCOVERY_RANGE`, so a trial on a fresh machine never meets
    the nodes of another host; a value the user set (``SUBNET``, or ``LOCALHOST`` with
    ``ROS_STATIC_PEERS`` for two hosts, docs/rig.md) is kept.  *environ* is not changed.
    """
    env = dict(environ)
    if not env.get(DISCOVERY_RANGE):
        env[DISCOVERY_RANGE] = DEFAULT_DISCOVERY_RANGE
    return env


def discovery_report(environ: Mapping[str, str], env: Mapping[str, str]) -> str:
    """Return the line that says which discovery range the trial in *env* uses, and why."""
    chosen = env[DISCOVERY_RANGE]
    if environ.get(DISCOVERY_RANGE):
        origin = f"{DISCOVERY_RANGE} as set"
    else:
        origin = f"the default ({DISCOVERY_RANGE} was unset; export it to change)"
    peers = env.get("ROS_STATIC_PEERS")
    return (f"[pm_bringup] DDS discovery range: {chosen}, {origin}"
            + (f"; static peers {peers}" if peers else ""))


#: prctl(2) option: the signal the kernel sends a process when its parent dies
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> Callable[[], None]:
    """Return a ``preexec_fn`` that makes the child get ``sig`` when bring-up dies.

    The kernel sends it on any death of the parent, SIGKILL included, so no node
    outlives its trial; SIGTERM (not SIGKILL) lets a node close cleanly -- the
    recorder finishes its bag -- and a node stuck in teardown is ended by its own
    grace alarm (pm_ros_common.node_runner).  The parent may die between the fork
    and the prctl: the child then sees another parent and sends itself ``sig``.
    libc is resolved here, in the parent, so the child only makes the call.
    """
    prctl = ctypes.CDLL(None, use_errno=True).prctl

    def arm() -> None:
        prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent_pid:
            os.kill(os.getpid(), sig)     # what the kernel would have sent
    return arm


def namespaced_params(text: str, namespace: str) -> str:
    """Return a ROS params file whose node sections also match under ``namespace``.

    rcl matches a section ``pm_sim:`` only to ``/pm_sim``; a trial's nodes run as
    ``/<trial>/pm_sim``, so each node section is keyed ``/<trial>/pm_sim`` (the
    ``/**`` section matches everywhere as it is).  The trial's ``params.yaml`` (the
    scenario, for the bag and the tools) is left as it is; this is what the nodes read.
    """
    import yaml

    doc = yaml.safe_load(text) or {}
    prefix = namespace.rstrip("/")
    return yaml.safe_dump({(key if key.startswith("/") else f"{prefix}/{key}"): value
                           for key, value in doc.items()}, sort_keys=False,
                          default_flow_style=False)


def node_command(node: str, params_file: Path, overrides: dict[str, Any],
                 namespace: str | None = None) -> list[str]:
    """Return the command line that starts ``node`` with the params file and ``-p`` overrides.

    With ``namespace`` the node runs in it (``-r __ns:=``): its relative topics, services
    and parameters' node name move with it.
    """
    cmd = [sys.executable, "-m", NODE_MODULES[node], "--ros-args"]
    if namespace is not None:
        cmd += ["-r", f"__ns:={namespace}"]
    cmd += ["--params-file", str(params_file)]
    for name, value in overrides.items():
        if isinstance(value, bool):
            text = "true" if value else "false"
        else:
            text = str(value)
        cmd += ["-p", f"{name}:={text}"]
    return cmd


@dataclass
class NodeProcess:
    name: str
    command: list[str]
    log_path: Path
    process: subprocess.Popen[bytes] | None = None
    _log: Any = None
    #: the signal that finally ended the process in :meth:`stop` (None: it ended by itself)
    ended_by: str | None = None

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("wb")
        self.process = subprocess.Popen(self.command, stdout=self._log, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, env=env,
                                        preexec_fn=die_with_parent(os.getpid()))

    def poll(self) -> int | None:
        return None if self.process is None else self.process.poll()

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def stop(self, timeout: float = 5.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code."""
        proc = self.process
        if proc is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 1.0), (signal.SIGKILL, 2.0)):
            if proc.poll() is not None:
                break
            proc.send_signal(sig)
            self.ended_by = sig.name
            try:
                proc.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        if self._log is not None:
            self._log.close()
        return proc.poll()


@dataclass
class TrialProcesses:
    """The node processes of one trial, stopped in reverse start order."""

    nodes: list[NodeProcess] = field(default_factory=list)
    #: after :meth:`stop`: the nodes that did not stop on SIGINT in time -> the signal that did
    forced: dict[str, str] = field(default_factory=dict)

    def start(self, env: dict[str, str], rt_priority: int = 0) -> None:
        """Start every node.

        With ``rt_priority`` the loop's nodes (not the recorder, which has a 10 s
        history to catch up with) run under SCHED_FIFO (pm_ros_common.realtime).
        """
        for node in self.nodes:
            node_env = env
            if rt_priority and node.name not in _OFF_LOOP_NODES:
                node_env = {**env, PRIORITY_ENV: str(rt_priority)}
            node.start(node_env)

    def exited(self) -> NodeProcess | None:
        for node in self.nodes:
            if node.poll() is not None:
                return node
        return None

    def stop(self, plant_grace: float = 0.2, timeout: float = 3.0) -> dict[str, int | None]:
        """Stop every process, within well under a second when they answer SIGINT.

        The plant first (no more samples; ``plant_grace`` s for its last messages to be
        recorded), then all the others at once; a process that has not exited after
        ``timeout`` s gets SIGTERM, then SIGKILL (NodeProcess.stop).
        """
        plants = [n for n in self.nodes if n.name in _PLANT_NODES]
        others = [n for n in self.nodes if n.name not in _PLANT_NODES]
        for group, grace in ((plants, plant_grace), (others, timeout)):
            for node in group:
                if node.poll() is None and node.process is not None:
                    node.process.send_signal(signal.SIGINT)
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(n.poll() is None for n in group):
                time.sleep(0.01)
        stuck = [node for node in self.nodes if node.poll() is None and node.process is not None]
        codes = {node.name: node.stop(timeout=0.0) for node in self.nodes}
        self.forced = {node.name: node.ended_by or "" for node in stuck}
        return codes

    def memory_kib(self) -> dict[str, int]:
        """Resident memory (VmRSS) of each running node process, KiB (Linux /proc)."""
        rss = {}
        for node in self.nodes:
            if node.process is None or node.poll() is not None:
                continue
            try:
                for line in Path(f"/proc/{node.process.pid}/status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        rss[node.name] = int(line.split()[1])
            except OSError:
                pass
        return rss


def bag_losses(counts: Mapping[str, int], status: Mapping[str, str], namespace: str
               ) -> list[str]:
    """Return what the bag lacks (or has too much of) against the plant's final count.

    The plant publishes one ``joint_states`` and one ``pressure`` per sample and says
    how many in its final ``sim_status`` (``samples_published``, ``trial_complete``);
    without a final status there is nothing to compare with (an interrupted trial).
    """
    if status.get("trial_complete") != "true":
        return []
    try:
        samples = int(status["samples_published"])
    except (KeyError, ValueError):
        return []
    from pm_description import interface as api

    out = []
    trajectory = f"{namespace.rstrip('/')}/{api.REFERENCE_TRAJECTORY.name}"
    if counts.get(trajectory, 0) < 1:
        out.append(f"the bag lacks {trajectory} (the trial's t0 and reference; the analysis "
                   "needs it)")
    for spec in (api.STATE, api.PRESSURE):
        topic = f"{namespace.rstrip('/')}/{spec.name}"
        got = counts.get(topic, 0)
        if got < samples:
            out.append(f"the bag lost {samples - got} of the {samples} {topic} messages the "
                       f"plant published (it holds {got})")
        elif got > samples:
            out.append(f"the bag holds {got} {topic} messages, {got - samples} more than the "
                       f"{samples} the plant published: a second publisher?")
    return out


def recorded_losses(folder: Path, status: Mapping[str, str], namespace: str) -> list[str]:
    """Return :func:`bag_losses` for the trial's bag (or why it cannot be read)."""
    from pm_bag import bag_info

    try:
        info = bag_info(folder)
    except Exception as exc:  # noqa: BLE001 -- any unreadable bag is reported, never raised
        return [f"the bag {folder} cannot be read: {type(exc).__name__}: {exc}"]
    lost = [] if info.get("complete") else [
        f"the bag {folder} is incomplete (no summary): python -m pm_bag recover {folder}"]
    return lost + bag_losses({t: v["message_count"] for t, v in info["topics"].items()},
                             status, namespace)


def summary_rows(msg: Any) -> Iterator[dict[str, Any]]:
    """Yield the complete per-iteration rows of one ``iteration_summary`` DiagnosticArray.

    Parsed by :func:`pm_ilc_controller.metrics.summary_rows` (anything unreadable
    skipped); a row lacking a column of the table is skipped too.
    """
    for row in metric_summary_rows(msg.status):
        if all(name in row for name, *_ in COLUMNS):
            yield {**row, "iteration": int(row["iteration"]),
                   "barrier_samples": int(row.get("barrier_samples", 0.0))}


def recorded_summaries(folder: Path, namespace: str = "/") -> dict[int, dict[str, Any]]:
    """Return the iteration summaries the recorder wrote to the trial's bag (iteration -> row).

    Bring-up's own listener can miss the latched summaries when it discovers the
    controller late on a loaded machine; the bag is the trial's record.  A bag
    that cannot be read gives no rows (the caller reports what is missing).
    """
    from pm_bag.decode import iter_decoded
    from pm_description import interface as api

    rows: dict[int, dict[str, Any]] = {}
    try:
        topic = f"{namespace.rstrip('/')}/{api.ITERATION_SUMMARY.name.lstrip('/')}"
        for item in iter_decoded(folder, topic):
            for row in summary_rows(item.message):
                rows[row["iteration"]] = row
    except Exception as exc:  # noqa: BLE001 -- any unreadable bag is reported, never raised
        print(f"[pm_bringup] could not read the iteration summaries from the bag {folder}: "
              f"{type(exc).__name__}: {exc}", file=sys.stderr)
    return rows


def recorded_true_errors(folder: Path, scenario: Scenario, simulated: bool,
                         namespace: str = "/") -> dict[int, float]:
    """Return ``rms_e1_true`` per iteration from the trial's bag (iteration -> m).

    The true state is the topic :func:`pm_description.interface.true_state_spec`
    names (``pm_sim/true_joint_states`` with sensor noise, else ``joint_states``;
    none for a rig: ``{}``), on the grid of the first ``reference_trajectory``'s
    t0, by :func:`pm_ilc_controller.metrics.true_error_rms` (the analysis' too).
    A bag that cannot be read gives none (said on stderr).
    """
    from pm_bag.decode import iter_decoded
    from pm_description import interface as api

    spec = api.true_state_spec(simulated, scenario.noise().enabled)
    if spec is None:
        return {}
    prefix = namespace.rstrip("/")
    true_topic = f"{prefix}/{spec.name}"
    trajectory_topic = f"{prefix}/{api.REFERENCE_TRAJECTORY.name}"
    stamps: list[int] = []
    x1: list[float] = []
    t0: int | None = None
    try:
        for item in iter_decoded(folder, [true_topic, trajectory_topic]):
            stamp = item.message.header.stamp
            t = int(stamp.sec) * api.NANOSECONDS_PER_SECOND + int(stamp.nanosec)
            if item.topic == trajectory_topic:
                t0 = t if t0 is None else t0
            elif list(item.message.name) == [api.JOINT_NAME] and len(item.message.position):
                stamps.append(t)
                x1.append(float(item.message.position[0]))
        if t0 is None or not stamps:
            return {}
        return true_error_rms(stamps, x1, t0, api.sample_period_ns(scenario.sample_rate),
                              scenario.reference().x1)
    except Exception as exc:  # noqa: BLE001 -- any unreadable bag is reported, never raised
        print(f"[pm_bringup] could not read the true state from the bag {folder}: "
              f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return {}


class _SummaryListener:
    """A small rclpy node in the bring-up that follows ``iteration_summary``."""

    def __init__(self, namespace: str = "/") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        from pm_description import interface as api
        from pm_ros_common.qos import qos_profile

        from rclpy.signals import SignalHandlerOptions

        # No rclpy signal handlers here: SIGINT must reach run_trial as KeyboardInterrupt
        # (with rclpy's, spin_once raised ExternalShutdownException and the trial's
        # nodes were left to the finally clause without the "interrupted" report).
        rclpy.init(args=["--ros-args", "--disable-rosout-logs"],
                   signal_handler_options=SignalHandlerOptions.NO)
        self._rclpy = rclpy
        self.node = rclpy.create_node("pm_bringup", namespace=namespace)
        self.rows: dict[int, dict[str, Any]] = {}
        self.sim_status: dict[str, str] = {}
        self._summary_topic = api.ITERATION_SUMMARY.name
        self._exclusive_topics = [self.node.resolve_topic_name(spec.name) for spec in (
            api.STATE, api.PRESSURE_COMMAND, api.ITERATION_SUMMARY)]
        # Raw: bytes from the domain are anyone's, and rclpy's own decoding raises inside
        # the executor; what does not decode, or is no summary, is counted and dropped.
        self.malformed = 0
        self._kind = DiagnosticArray
        self._summaries = self.node.create_subscription(
            DiagnosticArray, api.ITERATION_SUMMARY.name, self._on_summary,
            qos_profile(api.ITERATION_SUMMARY), raw=True)
        self.node.create_subscription(DiagnosticArray, api.SIM_STATUS.name, self._on_sim_status,
                                      qos_profile(api.SIM_STATUS), raw=True)
        #: the controller's mode changes worth a console line: (mode, fault_kind, reason)
        self.controller_events: list[tuple[str, str, str]] = []
        self._controller_mode = ""
        self.node.create_subscription(DiagnosticArray, api.CONTROLLER_STATUS.name,
                                      self._on_controller_status,
                                      qos_profile(api.CONTROLLER_STATUS), raw=True)

    def _on_controller_status(self, data: bytes) -> None:
        msg = self._decoded(data)
        for status in msg.status if msg is not None else ():
            values = {kv.key: kv.value for kv in status.values}
            mode = values.get("mode", "")
            if mode != self._controller_mode:
                if mode in NOTABLE_MODES or self._controller_mode in NOTABLE_MODES:
                    self.controller_events.append((mode, values.get("fault_kind", ""),
                                                   values.get("reason", "")))
                self._controller_mode = mode

    def _decoded(self, data: bytes) -> Any:
        from pm_ros_common.serialization import deserialize_or_none

        msg = deserialize_or_none(data, self._kind)
        if msg is None:
            self.malformed += 1
        return msg

    def _on_summary(self, data: bytes) -> None:
        msg = self._decoded(data)
        try:
            rows = list(summary_rows(msg)) if msg is not None else []
        except (KeyError, ValueError):     # a DiagnosticArray, but no iteration summary
            self.malformed += 1
            return
        for row in rows:
            self.rows[row["iteration"]] = row

    def _on_sim_status(self, data: bytes) -> None:
        msg = self._decoded(data)
        for status in msg.status if msg is not None else ():
            self.sim_status = {kv.key: kv.value for kv in status.values}

    def summary_publisher_matched(self) -> bool:
        """Return True once the controller's iteration_summary writer is matched (DDS level).

        The graph (``count_publishers``) can know the publisher before the reader is
        matched with it; only a match delivers the latched summaries.
        """
        return self._summaries.get_publisher_count() > 0

    def other_publishers(self) -> str:
        """Say who publishes a loop topic of this trial besides its one node ('' if no one).

        A trial's plant is the only publisher of joint_states and its controller the only
        one of pressure_command and iteration_summary: a second one in the namespace is a
        second trial of the same name (or a stray node), whose samples would mix with
        these.  Read from the graph (discovery), nothing per sample.
        """
        for topic in self._exclusive_topics:
            infos = self.node.get_publishers_info_by_topic(topic)
            if len(infos) > 1:
                # Found: before saying so, give discovery a moment to name the nodes (a
                # writer is matched before its node's name arrives); the stop waits for it.
                deadline = time.monotonic() + INTRUDER_NAMING_S
                while any("UNKNOWN" in i.node_name for i in infos) and \
                        time.monotonic() < deadline:
                    self._rclpy.spin_once(self.node, timeout_sec=0.05)
                    infos = self.node.get_publishers_info_by_topic(topic) or infos
                names = ", ".join(sorted(
                    f"{i.node_namespace.rstrip('/')}/{i.node_name}"
                    if "UNKNOWN" not in i.node_name else "a node not yet named in the graph"
                    for i in infos))
                return f"{len(infos)} publishers on {topic}: {names}"
        return ""

    def nodes_in_namespace(self, listen_s: float, settle_s: float = 1.0,
                           longest_s: float = 3.0 * NAMESPACE_CHECK_S,
                           until_found: bool = False) -> list[str]:
        """Return the other nodes of this namespace seen within ``listen_s`` of discovery.

        While the graph still grows, listening goes on until it has been still for
        ``settle_s``, at most ``longest_s`` in all (or ``listen_s`` if longer): on a
        loaded machine discovery names a running trial's nodes one by one, over
        seconds.  ``until_found``: return as soon as one is named.
        """
        started = time.monotonic()
        deadline = started + listen_s
        longest = started + max(listen_s, longest_s)
        seen = 0
        found = self._others()
        while not (until_found and found) and time.monotonic() < deadline:
            self._rclpy.spin_once(self.node, timeout_sec=0.05)
            known = len(self.node.get_node_names_and_namespaces())
            if known != seen:
                seen = known
                deadline = min(max(deadline, time.monotonic() + settle_s), longest)
            found = self._others()
        return found

    def _others(self) -> list[str]:
        """Return the nodes of this namespace in the graph, this listener left out."""
        mine = self.node.get_namespace()
        found = sorted(f"{ns.rstrip('/')}/{name}"
                       for name, ns in self.node.get_node_names_and_namespaces() if ns == mine)
        me = self.node.get_fully_qualified_name()
        if me in found:          # the graph lists this listener too: once
            found.remove(me)
        return found

    def discovery_state(self) -> str:
        """Say what this listener knows of the summaries' publisher (for a loss report)."""
        return (f"iteration_summary publishers in the graph: "
                f"{self.node.count_publishers(self._summary_topic)}, matched: "
                f"{self._summaries.get_publisher_count()}")

    def spin_once(self, timeout: float) -> None:
        self._rclpy.spin_once(self.node, timeout_sec=timeout)

    def close(self) -> None:
        self.node.destroy_node()
        self._rclpy.try_shutdown()


def _nested(values: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1}`` as a params file nests it: ``{"a": {"b": 1}}``."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        node = out
        *parents, leaf = name.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def _plant_nodes(plant: str, folder: Path, params: Path, overrides: dict[str, Any],
                 clock_mode: str, rig: dict[str, Any], namespace: str,
                 scenario_file: Path, composed: dict[str, dict[str, Any]] | None = None
                 ) -> list[NodeProcess]:
    """Return the plant's processes: ``pm_sim``, or ``pm_rig_driver`` (+ the board emulator).

    ``params``: the nodes' (namespaced) params file; ``scenario_file``: the trial's
    scenario.  ``composed`` (the other nodes' bring-up settings, by node name): the
    plant runs in the loop host with them (:func:`composed_host`).
    """
    import yaml

    logs = folder / "logs"
    if plant == "sim":
        settings = {"clock_mode": clock_mode, **overrides}
        if composed is not None:
            return [composed_host(plant, {**composed, "pm_sim": settings}, [], folder, params,
                                  namespace)]
        return [NodeProcess("pm_sim", node_command("pm_sim", params, settings, namespace),
                            logs / "pm_sim.log")]
    nodes = []
    port = rig.get("port")
    if rig.get("emulate"):
        port = str(folder / "board.pty")   # the emulator's pty, as a symlink
        nodes.append(NodeProcess("pm_board_emulator", [
            sys.executable, "-m", "pm_rig_driver.board_emulator", "--scenario",
            str(scenario_file),
            "--link", port], logs / "pm_board_emulator.log"))
    if port:
        overrides = {**overrides, "serial.port": port}
    files = []
    if rig.get("params"):     # the driver's own params file, after the scenario's
        rig_params = folder / "rig_params.yaml"
        rig_params.write_text(namespaced_params(Path(rig["params"]).read_text(), namespace))
        files.append(rig_params)
    if composed is not None:
        return nodes + [composed_host(plant, {**composed, "pm_rig_driver": overrides}, files,
                                      folder, params, namespace)]
    # In a params file of their own, last and keyed by the node: they win over the
    # pm_rig_driver section of --rig-params (a node-qualified -p cannot name a namespace).
    command = node_command("pm_rig_driver", params, {}, namespace)
    forced = folder / "rig_overrides.yaml"
    forced.write_text(yaml.safe_dump({f"{namespace.rstrip('/')}/pm_rig_driver": {
        "ros__parameters": _nested(overrides)}}, sort_keys=False))
    files.append(forced)
    for file in files:
        command += ["--params-file", str(file)]
    nodes.append(NodeProcess("pm_rig_driver", command, logs / "pm_rig_driver.log"))
    return nodes


def composed_host(plant: str, settings: dict[str, dict[str, Any]], files: list[Path],
                  folder: Path, params: Path, namespace: str) -> NodeProcess:
    """Return the one process that runs the plant, pm_reference and pm_ilc_controller.

    (:mod:`pm_bringup.loop_host`, ``--plant sim|rig``.)  Each node's bring-up
    ``settings`` (node name -> values) go in a params file of their own, keyed by
    the node's full name (a ``-p`` would reach every node), after ``params`` and
    ``files`` (the rig's own params file), so they win.
    """
    import yaml

    prefix = namespace.rstrip("/")
    forced = folder / "logs" / "host_overrides.yaml"
    forced.parent.mkdir(parents=True, exist_ok=True)
    forced.write_text(yaml.safe_dump({f"{prefix}/{node}": {"ros__parameters": _nested(values)}
                                      for node, values in settings.items()}, sort_keys=False))
    command = [sys.executable, "-m", "pm_bringup.loop_host", "--plant", plant, "--ros-args",
               "-r", f"__ns:={namespace}", "--params-file", str(params)]
    for file in [*files, forced]:
        command += ["--params-file", str(file)]
    return NodeProcess(LOOP_HOST, command, folder / "logs" / f"{LOOP_HOST}.log")


def default_host(clock_mode: str) -> str:
    """Return ``--host``'s default: composed in realtime (the rig too), separate in lockstep.

    Realtime, measured side by side (docs/performance.md, bench/realtime.py): the
    composed host answers in-process (no late commands where separate processes had
    131 in 20 s; latency p99 178 against 551 us) and takes over at the first sample.
    Lockstep gives the same result either way; every node its own process keeps
    each node's log and process apart, as a reproduction is read.
    """
    return "composed" if clock_mode == "realtime" else "separate"


def _sigterm_as_interrupt(signum: int, frame: Any) -> None:
    """SIGTERM stops a trial as Ctrl-C does: every node stopped, the bag closed."""
    raise KeyboardInterrupt


class _DeferredInterrupts:
    """A SIGINT/SIGTERM handler that only counts: the trial's stop must not be cut short."""

    def __init__(self) -> None:
        self.count = 0

    def __call__(self, signum: int, frame: Any) -> None:
        self.count += 1


def _write_memory(memory: dict[int, dict[str, int]], path: Path, log: Any) -> None:
    """Write memory.csv, each node's resident memory at each iteration end.

    Print the first and the last iteration's (and iteration 10 when there are more).
    """
    nodes = sorted({name for row in memory.values() for name in row})
    lines = ["iteration," + ",".join(f"{name}_rss_kib" for name in nodes)]
    for i in sorted(memory):
        lines.append(f"{i}," + ",".join(str(memory[i].get(name, "")) for name in nodes))
    path.write_text("\n".join(lines) + "\n")
    shown = sorted({min(memory), max(memory)} | ({10} if 10 in memory else set()))
    text = "; ".join(f"iteration {i}: " + ", ".join(f"{name} {memory[i][name] / 1024:.1f}"
                                                    for name in nodes if name in memory[i])
                     for i in shown)
    print(f"[pm_bringup] resident memory (MiB): {text} ({path.name})", file=log)


def run_trial(scenario: Scenario, scenario_path: Path, iterations: int, clock_mode: str,
              bags: Path, trial: str, record: bool, timeout: float,
              log: Any = sys.stderr, plant: str = "sim",
              rig: dict[str, Any] | None = None,
              node_params: dict[str, dict[str, Any]] | None = None,
              rt_priority: int = 0, losses: list[str] | None = None,
              host: str = "separate", foxglove_port: int | None = None
              ) -> tuple[Path, list[dict[str, Any]]]:
    """Run one trial; returns its folder and the per-iteration rows.

    ``losses`` (if given) receives one line for each thing the trial lost that its
    rows do not show: a file that could not be written, a learning-buffer save that
    failed, samples the bag lacks (:func:`recorded_losses`).

    ``node_params`` (node name -> {parameter: value}) are passed as ``-p`` to that
    node after bring-up's own settings (so they win); in lockstep
    :data:`LOCKSTEP_SAFETY` comes first.  ``host`` 'composed' runs the plant (simulator
    or rig driver), the reference and the controller in one process (:func:`composed_host`).
    ``foxglove_port``: also start the live view (pm_foxglove_bridge) on that port
    (docs/live_view.md).
    """
    if host not in HOSTS:
        raise ScenarioError(f"--host {host!r} must be one of {', '.join(HOSTS)}")
    extra: dict[str, dict[str, Any]] = {}
    for source in ((LOCKSTEP_SAFETY if clock_mode == "lockstep" else {}), node_params or {}):
        for node, values in source.items():
            extra.setdefault(node, {}).update(values)
    folder = bags / trial
    if folder.exists() and any(folder.iterdir()):
        raise ScenarioError(f"trial folder '{folder}' exists and is not empty; choose another "
                            "--trial name")
    folder.mkdir(parents=True, exist_ok=True)
    scenario_file = folder / "params.yaml"
    scenario_file.write_text(f"# pm_bringup: scenario '{scenario.name}' from {scenario_path}\n"
                             + scenario.to_yaml())
    # Every node of the trial runs in its namespace: two trials on one domain never meet.
    namespace = trial_namespace(trial)
    params = folder / "logs" / "ros_params.yaml"
    params.parent.mkdir(parents=True, exist_ok=True)
    params.write_text(f"# pm_bringup: params.yaml for the nodes in {namespace}\n"
                      + namespaced_params(scenario.to_yaml(), namespace))
    buffers = folder / "buffers"
    # The start gates count every subscriber of the loop's topics, the bridge's too: a gate
    # that counted only the recorder would open as soon as the bridge matched, and the
    # recorder would miss the first samples (seen: 156 joint_states lost).
    bridge = int(foxglove_port is not None)
    watchers = int(record) + bridge                     # recorder and bridge, on every topic
    # controller, reference (+ recorder, bridge) on joint_states; composed, the first two
    # take the states in-process
    subscribers = (2 if host == "separate" else 0) + watchers
    nodes: list[NodeProcess] = []
    if record:
        nodes.append(NodeProcess("pm_recorder", node_command("pm_recorder", params, {
            "bag.folder": str(folder), "bag.trial": trial, "bag.plant": plant,
            "scenario_file": str(scenario_file),
            "clock_mode": clock_mode, **extra.get("pm_recorder", {})}, namespace),
            folder / "logs" / "pm_recorder.log"))
    if foxglove_port is not None:
        nodes.append(NodeProcess("pm_foxglove_bridge", node_command("pm_foxglove_bridge", params, {
            "port": foxglove_port, "scenario_file": str(scenario_file),
            **extra.get("pm_foxglove_bridge", {})}, namespace),
            folder / "logs" / "pm_foxglove_bridge.log"))
    controller = {
        "trial.iterations": iterations, "buffers.directory": str(buffers),
        "start.min_command_subscribers": 1 + watchers,
        "start.min_state_subscribers": watchers, **extra.get("pm_ilc_controller", {})}
    if host == "separate":
        nodes.append(NodeProcess("pm_ilc_controller", node_command(
            "pm_ilc_controller", params, controller, namespace),
            folder / "logs" / "pm_ilc_controller.log"))
    # reference_trajectory is sent once: every reader of it (the controller, the plant, the
    # recorder, the bridge) matched first, or a fast trial ends before a late one gets it
    reference = {"start.min_reference_subscribers": watchers,
                 "start.min_trajectory_subscribers": 2 + watchers, **extra.get("pm_reference", {})}
    if host == "separate":
        nodes.append(NodeProcess("pm_reference", node_command(
            "pm_reference", params, reference, namespace), folder / "logs" / "pm_reference.log"))
    plant_settings = {
        "start.min_subscribers": subscribers,
        "start.min_pressure_subscribers": watchers,
        "start.min_command_publishers": 1,
        "trial.iterations": iterations,
        **extra.get("pm_sim" if plant == "sim" else "pm_rig_driver", {})}
    nodes += _plant_nodes(plant, folder, params, plant_settings, clock_mode, rig or {},
                          namespace, scenario_file,
                          {"pm_ilc_controller": controller, "pm_reference": reference}
                          if host == "composed" else None)
    processes = TrialProcesses(nodes)
    env = trial_environment(os.environ)
    print(discovery_report(os.environ, env), file=log)
    # This process's own listener must discover the nodes under the same range (rclpy reads
    # it from the environment at init); the caller's environment is restored after the trial.
    caller_range = os.environ.get(DISCOVERY_RANGE)
    os.environ[DISCOVERY_RANGE] = env[DISCOVERY_RANGE]
    listener = _SummaryListener(namespace)
    lock = TrialLock(env.get("ROS_DOMAIN_ID", "0"), namespace)
    started = time.monotonic()
    interrupted = False
    failed: NodeProcess | None = None
    shown = 0
    reported = 0
    next_graph_check = 0.0
    finished_at: float | None = None
    arrivals: dict[int, float] = {}
    memory: dict[int, dict[str, int]] = {}
    previous_sigterm = signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    # Explicitly: a process started in the background by a non-interactive shell inherits
    # SIGINT ignored, and rclpy's own handlers are off in this process (_SummaryListener).
    previous_sigint = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        try:
            holder = lock.acquire()
            # Held here: discovery is given the time it needs to name the holder's nodes.
            in_use = listener.nodes_in_namespace(
                NAMESPACE_CHECK_S if holder is None else NAMING_WAIT_S,
                until_found=holder is not None)
            if in_use or holder is not None:
                by = ", ".join(in_use) or "nodes discovery has not named yet"
                if holder:
                    by += f" (pm_bringup, pid {holder}, on this machine)"
                raise RuntimeError(f"the namespace {namespace} of trial '{trial}' is in use by "
                                   f"{by}: another pm_bringup --trial {trial} is running on "
                                   "this domain; choose another --trial name")
            processes.start(env, rt_priority)
            print(f"[pm_bringup] trial '{trial}' (namespace {namespace}): {iterations} "
                  f"iterations of {scenario.name}, "
                  f"{clock_mode} clock, {'recording' if record else 'not recording'}"
                  + (", plant: rig driver ("
                     + ("emulated board" if (rig or {}).get("emulate") else "board") + ")"
                     if plant == "rig" else ""), file=log)
            while True:
                listener.spin_once(0.05)
                for mode, kind, reason in listener.controller_events[reported:]:
                    print(f"[pm_bringup] controller: {mode}" + (f" ({kind})" if kind else "")
                          + (f": {reason}" if reason else ""), file=log, flush=True)
                reported = len(listener.controller_events)
                rows = listener.rows
                new = sorted(i for i in rows if i > shown)
                for i in new:
                    r = rows[i]
                    arrivals[i] = time.monotonic()
                    memory[i] = processes.memory_kib()
                    print(f"[pm_bringup] iteration {i:3d}  rms e1 {r['rms_e1']:.3e} m  "
                          f"max|gamma2| {r['max_gamma2']:.3e} m/s  "
                          f"({time.monotonic() - started:.1f} s)", file=log, flush=True)
                    shown = i
                complete = listener.sim_status.get("trial_complete") == "true"
                if len(rows) >= iterations or complete:
                    # Wait for the plant's final status (its late/missing counts), or for the
                    # summaries still missing when the plant finished first: a fault can cost
                    # iterations (the plant ends on time, not on the learned count), and on a
                    # loaded machine this process can discover the controller only after the
                    # trial -- the summaries are latched (transient_local), so they still come.
                    if finished_at is None:
                        finished_at = time.monotonic()
                    grace = ((2.0 if complete else 5.0) if listener.summary_publisher_matched()
                             else SUMMARY_GRACE_S)
                    if ((complete and len(rows) >= iterations)
                            or time.monotonic() - finished_at > grace):
                        break
                failed = processes.exited()
                if failed is not None:
                    break
                if time.monotonic() - started > timeout:
                    raise TimeoutError(f"trial did not finish {iterations} iterations in "
                                       f"{timeout:g} s")
                if time.monotonic() >= next_graph_check:
                    next_graph_check = time.monotonic() + GRAPH_CHECK_PERIOD_S
                    intruders = listener.other_publishers()
                    if intruders:
                        raise RuntimeError(
                            f"a second trial in this trial's namespace {namespace} ({intruders}"
                            f"): another pm_bringup --trial {trial}? Stopped: neither trial's "
                            "record can be trusted")
        except KeyboardInterrupt:
            interrupted = True
        finally:
            # From here on a signal is noted, not raised: the nodes are stopped and the
            # summary written whatever the user presses (restored at the end).
            deferred = _DeferredInterrupts()
            signal.signal(signal.SIGINT, deferred)
            signal.signal(signal.SIGTERM, deferred)
            codes = processes.stop()
            discovery = listener.discovery_state()
            listener.close()
            lock.release()
            if caller_range is None:
                os.environ.pop(DISCOVERY_RANGE, None)
            else:
                os.environ[DISCOVERY_RANGE] = caller_range
        live = dict(listener.rows)
        if len(live) < iterations:
            recorded = recorded_summaries(folder, namespace) if record else {}
            added = sorted(set(recorded) - set(live))
            live.update({i: recorded[i] for i in added})
            print(f"[pm_bringup] {len(live) - len(added)} of {iterations} iteration summaries "
                  f"arrived here live ({discovery})"
                  + (f"; iterations {', '.join(map(str, added))} read from the bag"
                     if added else "")
                  + (f"; the trial has {len(live)} of {iterations}" if len(live) < iterations
                     else ""), file=log)
        rows = [dict(live[i]) for i in sorted(live)]
        if rows and record and plant == "sim":
            # The controller cannot know the plant's true state; the simulator's is in the bag.
            true = recorded_true_errors(folder, scenario, True, namespace)
            for row in rows:
                row["rms_e1_true"] = true.get(row["iteration"], math.nan)
        lost = losses if losses is not None else []
        outputs: list[tuple[Path, Callable[[Path], None]]] = []
        if rows:
            outputs.append((folder / "summary.csv", lambda path: write_csv(rows, path)))
        if memory:
            outputs.append((folder / "memory.csv", lambda path: _write_memory(memory, path, log)))
        for path, write in outputs:
            try:
                write(path)
            except OSError as exc:
                lost.append(f"could not write {_os_error_text(exc)}")
                try:
                    path.unlink()    # no empty or half file that looks like a result
                except OSError:
                    pass
        for mode, kind, reason in listener.controller_events:
            if kind == BUFFER_SAVE_FAULT and mode == "fault":
                lost.append(f"the controller could not save its learning buffers: {reason}")
                break
        if record and failed is None:
            lost += recorded_losses(folder, listener.sim_status, namespace)
        done = sorted(arrivals)
        plant_rate = listener.sim_status.get("loop_samples_per_s")
        if plant_rate is not None:
            # The plant's own figure (lockstep): arrival times of the summaries here can bunch
            # up when this process is slow to discover a fast trial.
            print(f"[pm_bringup] loop throughput: {plant_rate} samples/s over "
                  f"{listener.sim_status.get('loop_samples')} samples from iteration 2 on "
                  f"({clock_mode}, {'recording' if record else 'not recording'}, measured by the "
                  "plant)", file=log)
        elif len(done) >= 2:
            # Between the first and the last iteration end: start-up excluded.
            span = arrivals[done[-1]] - arrivals[done[0]]
            samples = (len(done) - 1) * scenario.reference().samples
            print(f"[pm_bringup] loop throughput: {samples} samples in {span:.2f} s = "
                  f"{samples / span:.0f} samples/s ({clock_mode}, "
                  f"{'recording' if record else 'not recording'}, iterations "
                  f"{done[1]}-{done[-1]})", file=log)
        status = listener.sim_status
        if status:
            print(f"[pm_bringup] plant: {status.get('samples_published', '?')} samples, late "
                  f"commands {status.get('late_commands', '?')}, missing commands "
                  f"{status.get('missing_commands', '?')} "
                  f"({status.get('clock_mode', clock_mode)}); "
                  f"{status.get('samples_before_first_command', '0')} samples held before the "
                  f"first command, {status.get('tick_overruns', '0')} tick overruns", file=log)
        if failed is not None:
            raise RuntimeError(f"node {failed.name} exited with code {failed.poll()} during the "
                               f"trial; its log ({failed.log_path}) ends:\n{failed.log_tail()}")
        for name, sig in processes.forced.items():
            print(f"[pm_bringup] {name} did not stop within its grace period after SIGINT: "
                  f"ended with {sig}; see {folder / 'logs' / (name + '.log')}", file=log)
        bad = {name: code for name, code in codes.items()
               if code not in (0, None, -2, 130) and name not in processes.forced}
        if bad:
            print(f"[pm_bringup] warning: exit codes {bad}; see {folder / 'logs'}", file=log)
        if interrupted or deferred.count:
            print("[pm_bringup] interrupted: every node stopped", file=log)
        return folder, rows
    finally:
        signal.signal(signal.SIGTERM, previous_sigterm)
        signal.signal(signal.SIGINT, previous_sigint)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pm_bringup",
        description="Run a BLF-ILC trial through ROS 2: simulator, reference, controller and "
                    "recorder as separate processes; the trial is recorded to bags/<trial>/.")
    parser.add_argument("--scenario", type=Path, help="scenario YAML (a ROS 2 params file)")
    parser.add_argument("--case", choices=PAPER_CASES, default="paper_case1",
                        help="shipped scenario when no --scenario (paper_case1)")
    parser.add_argument("--iterations", type=int, default=20, help="learning iterations (20)")
    parser.add_argument("--clock-mode", choices=("lockstep", "realtime"), default=None,
                        help="lockstep (default; deterministic) or realtime (1 kHz wall clock; "
                             "starts from rest with a lead-in unless --set initial_state.mode; "
                             "the only mode, and the default, with --plant rig)")
    parser.add_argument("--plant", choices=PLANTS, default="sim",
                        help="sim: the simulator pm_sim (default); rig: the rig driver "
                             "pm_rig_driver talking to the board (docs/rig.md)")
    parser.add_argument("--host", choices=HOSTS, default=None,
                        help="separate: every node its own process (default in lockstep); "
                        "composed: the plant (simulator or rig driver), the reference and the "
                        "controller in one process, the loop in-process (pm_bringup.loop_host; "
                        "topics published as before; default in realtime and with the rig)")
    parser.add_argument("--port", help="rig: the board's serial port (else serial.port of "
                                       "--rig-params, default /dev/ttyACM0)")
    parser.add_argument("--rig-params", type=Path,
                        help="rig: a ROS 2 params file with the pm_rig_driver section")
    parser.add_argument("--emulate", action="store_true",
                        help="rig: start pm_board_emulator (the scenario's plant behind a pty) "
                             "and drive it instead of a board")
    parser.add_argument("--bags", type=Path, default=Path("bags"), help="bag folder (bags)")
    parser.add_argument("--trial", help="trial name (default: <scenario>_<mode>_<time>)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a scenario parameter; repeatable")
    parser.add_argument("--param", action="append", default=[], metavar="NODE:NAME=VALUE",
                        help="a node's own parameter (not a scenario one), e.g. "
                             "pm_ilc_controller:watchdog.timeout=0.2; repeatable")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="N",
                        help="run the loop's nodes (plant, controller, reference; not the "
                             "recorder) under SCHED_FIFO priority N (1-99; needs CAP_SYS_NICE): "
                             "what a realtime trial on a shared machine needs "
                             "(docs/performance.md); 0 = normal scheduling (default)")
    parser.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None,
                        metavar="PORT",
                        help="also serve the trial live to Foxglove (pm_foxglove_bridge) on "
                             "ws://127.0.0.1:PORT (default 8765); layout: "
                             "docs/foxglove/pm_ilc.json (docs/live_view.md)")
    parser.add_argument("--no-record", action="store_true", help="run without recording a bag")
    parser.add_argument("--timeout", type=float, default=None,
                        help="wall-clock limit in s (default: generous for the mode)")
    return parser


def parse_node_params(items: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``--param NODE:NAME=VALUE`` items as {node: {name: value}} (values read as YAML)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        node, sep, rest = item.partition(":")
        if not sep or "=" not in rest or node not in NODE_MODULES:
            raise ScenarioError(f"--param {item!r} must be NODE:NAME=VALUE with NODE one of "
                                f"{', '.join(NODE_MODULES)}, e.g. "
                                "pm_ilc_controller:watchdog.timeout=0.2")
        for name, value in parse_overrides([rest]).items():
            out.setdefault(node, {})[name.replace("__", ".")] = value
    return out


def _os_error_text(exc: OSError) -> str:
    """Return "<file>: <error>" for an OSError (no traceback, no errno noise)."""
    where = exc.filename if exc.filename is not None else "?"
    return f"{where}: {exc.strerror or exc}"


def trial_paths(folder: Path, trial: str, record: bool) -> list[str]:
    """Return the lines that list the trial's files: only those that exist."""
    lines = []
    if record and (folder / "metadata.yaml").is_file():
        lines.append(f"  bag:       {folder}/  (rosbag2, MCAP storage: metadata.yaml + "
                     f"{trial}_0.mcap)")
    elif record and (folder / f"{trial}_0.mcap").is_file():
        lines.append(f"  bag:       {folder / (trial + '_0.mcap')}  (incomplete: no "
                     f"metadata.yaml; python -m pm_bag recover {folder})")
    for label, path in (("summary:", folder / "summary.csv"), ("buffers:", folder / "buffers"),
                        ("logs:", folder / "logs")):
        if path.exists():
            lines.append(f"  {label:<10} {path}" + ("/" if path.is_dir() else ""))
    return lines


def _main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    losses: list[str] = []
    try:
        if args.foxglove is not None and not 0 <= args.foxglove <= 65535:
            raise ScenarioError(f"--foxglove {args.foxglove} must be a port in 0..65535")
        if not 0 <= args.rt_priority <= 99:
            raise ScenarioError(f"--rt-priority {args.rt_priority} must be in 0..99 "
                                "(0 = normal scheduling)")
        if args.clock_mode is None:
            args.clock_mode = "realtime" if args.plant == "rig" else "lockstep"
        if args.host is None:
            args.host = default_host(args.clock_mode)
        if args.plant == "rig" and args.clock_mode != "realtime":
            raise ScenarioError("--plant rig runs in realtime only (the board is the clock); "
                                f"drop --clock-mode {args.clock_mode}")
        if args.plant == "sim" and (args.port or args.rig_params or args.emulate):
            raise ScenarioError("--port, --rig-params and --emulate need --plant rig")
        if args.rig_params is not None and not args.rig_params.is_file():
            raise ScenarioError(f"--rig-params '{args.rig_params}' does not exist")
        path = args.scenario if args.scenario is not None else paper_scenario_path(args.case)
        overrides = parse_overrides(args.set)
        node_params = check_node_params(parse_node_params(args.param))
        if args.clock_mode == "realtime" and "initial_state__mode" not in overrides:
            # A realtime trial starts from rest, as a rig does, and runs the lead-in: the
            # paper's on-orbit start needs the plant moving at exactly t0, which only
            # lockstep can arrange (a realtime controller takes over ~0.1 s late).
            overrides["initial_state__mode"] = "rest"
        scenario = with_absolute_files(load_scenario(path).with_values(**overrides))
        reference = scenario.reference()
        plant = scenario.plant()
        lead = scenario.lead_in(reference)
        check_preconditions(scenario.controller(), reference, scenario.position_limit,
                            scenario.velocity_limit, plant,
                            None if lead is not None else scenario.initial_state(reference),
                            sample_period=reference.dt)
        kind = "rig" if args.plant == "rig" else args.clock_mode
        trial = check_trial_name(
            args.trial or f"{scenario.name}_{kind}_{datetime.now().strftime('%Y%m%d-%H%M%S')}")
        seconds = args.iterations * reference.period + (lead.period if lead else 0.0)
        check_iterations(args.iterations, seconds,
                         time.time() if args.clock_mode == "realtime" else 0.0)
        timeout = args.timeout if args.timeout is not None else 60.0 + 10.0 * seconds
        folder, rows = run_trial(scenario, Path(path), args.iterations, args.clock_mode,
                                 args.bags, trial, not args.no_record, timeout,
                                 plant=args.plant, rig={"port": args.port, "emulate": args.emulate,
                                                        "params": args.rig_params},
                                 node_params=node_params, rt_priority=args.rt_priority,
                                 host=args.host, losses=losses,
                                 foxglove_port=args.foxglove)
    except (ScenarioError, TrajectoryError) as exc:
        print(f"pm_bringup: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, TimeoutError) as exc:
        for line in losses:
            print(f"pm_bringup: lost: {line}", file=sys.stderr)
        print(f"pm_bringup: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:    # a read-only or full bags folder: the file and the error
        print(f"pm_bringup: error: {_os_error_text(exc)}", file=sys.stderr)
        return 1
    settings = scenario.controller()
    limits = Limits(float(settings.kb1), float(settings.kb2), scenario.position_limit,
                    scenario.velocity_limit)
    if rows:
        print(format_table(rows, title=f"{trial}: {len(rows)} iterations "
                                       f"(kb1 = {limits.kb1:g} m, kb2 = {limits.kb2:g} m/s)"))
    print(f"\ntrial folder: {folder}/")
    for line in trial_paths(folder, trial, record=not args.no_record):
        print(line)
    for line in losses:
        print(f"pm_bringup: lost: {line}", file=sys.stderr)
    return 0 if len(rows) >= args.iterations and not losses else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``pm_bringup``; Ctrl-C at any moment ends with one line and no traceback."""
    try:
        return _main(argv)
    except KeyboardInterrupt:   # outside run_trial's own stop (which reports itself)
        print("pm_bringup: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
