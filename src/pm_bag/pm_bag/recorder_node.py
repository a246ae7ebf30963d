r"""``pm_recorder`` node: records every topic of the contract to a rosbag2 MCAP bag.

Subscribes to every topic of :data:`pm_description.interface.TOPICS` with its
contract QoS and ``raw=True``, so what is written is exactly what went over
the wire (CDR bytes, never deserialized), through
:class:`pm_bag.Rosbag2Writer`; each topic's callback is built once at start-up by
:class:`pm_bag.recording.Recording` (the per-message path, pure).  Each topic's
channel stores what its publishers *offer* (``offered_qos_profiles``), as ``ros2 bag
record`` does (rosbag2's recorder reads ``get_publishers_info_by_topic`` when it subscribes): the
subscriptions exist from the start (the trial's nodes wait for them), so the
channel is registered when the graph first knows a publisher of the topic
(looked for every :data:`DISCOVERY_PERIOD_S`, as rosbag2 polls), or at its first
message if that comes sooner -- pm_reference's liveliness lease (bring-up: 1 s) is in the
bag, not the subscription's infinite one.  A topic with no publisher is listed
at the close with the contract's profile (rosbag2 would leave it out; tools look
every contract topic up by name).  The scenario file is
stored in the bag as an MCAP metadata record ``pm_ilc.scenario`` (and in
``metadata.yaml``'s ``custom_data``), with the trial's name and clock mode.

Times: as rosbag2 does, a message's MCAP ``log_time`` is the recorder's receive
time on the trial's clock (:class:`pm_bag.trial_clock.TrialClock`): in lockstep
(``clock_mode``, which pm_bringup sets) the sample time -- the newest
``joint_states`` stamp received, never one from outside that jumps ahead -- so
``ros2 bag play`` replays a lockstep trial at its simulated rate; in realtime the
wall clock.  Every topic is on that one time base; the header stamp stays in the
message (the analysis reads it).  ``publish_time`` is the receive time on the
system clock.  ``controller_status`` keeps a wall-clock header stamp on purpose: it
reports events of the controller's wall-clock machinery (watchdog deadlines,
liveliness, resets), which happen exactly when no sample flows and sample time
stands still; its log time in the bag is on the trial's time base as every topic's.

Before it closes, the recorder takes every message its subscriptions still hold
(received by DDS, not yet handed to a callback): a stop right after the plant's
last sample loses none of it.  A write that fails (a full disk, a read-only
folder) is said in one line naming the file and the error; the recorder then
stops (exit code 1) and what it wrote stays readable up to its last complete
chunk.  The bag is closed on every stop (SIGINT, SIGTERM, shutdown); a recorder
killed with SIGKILL leaves a file readable up to its last complete chunk, and
``python -m pm_bag recover <bag>`` rebuilds it.

Start alone::

    python -m pm_bag.recorder_node --ros-args -p bag.folder:=bags/my_trial \
        -p scenario_file:=src/pm_description/config/paper_case1.yaml
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable

from rclpy.node import Node

from pm_description import interface as api
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, freeze_parameters
from pm_ros_common.qos import msg_type, qos_profile
from pm_description.scenario import ScenarioError

from .recording import Recording, describe_os_error
from .trial_clock import TIME_BASES, TrialClock
from .writer import DEFAULT_CHUNK_SIZE, Rosbag2Writer

__all__ = ["RecorderNode", "main", "SCENARIO_METADATA", "TRIAL_METADATA"]

SCENARIO_METADATA = "pm_ilc.scenario"
#: how often the recorder looks for publishers of the topics it has not registered [s]
DISCOVERY_PERIOD_S = 0.5
TRIAL_METADATA = "pm_ilc.trial"


def _absolute(name: str, namespace: str) -> str:
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}" if namespace != "/" else f"/{name}"


class RecorderNode(Node):
    """Writes every contract topic to one bag; see the module docstring."""

    def __init__(self, context: Any = None) -> None:
        super().__init__("pm_recorder", context=context)
        folder = str(declare_extra(self, "bag.folder", "", "bag folder to create (required)"))
        trial = str(declare_extra(self, "bag.trial", "", "trial name stored in the bag"))
        plant = str(declare_extra(self, "bag.plant", "", "the trial's plant stored in the bag: "
                                  "sim or rig ('' unknown): whether a true state is known"))
        scenario_file = str(declare_extra(self, "scenario_file", "",
                                          "scenario YAML to store in the bag"))
        record_clock = bool(declare_extra(self, "record.clock", False,
                                          "also record /clock (redundant with the stamps)"))
        chunk_size = int(declare_extra(self, "bag.chunk_size", DEFAULT_CHUNK_SIZE,
                                       "MCAP chunk size in bytes (what SIGKILL can lose)"))
        mode = str(declare_extra(self, "clock_mode", "lockstep",
                                 "the trial's time base for log_time: lockstep (sample time) "
                                 "or realtime (wall clock) (one of: " + ", ".join(TIME_BASES)
                                 + ")"))
        freeze_parameters(self)    # read once, here: `ros2 param set` is refused, not lost
        if not folder:
            raise ScenarioError("pm_recorder needs -p bag.folder:=<folder>")
        if mode not in TIME_BASES:
            raise ScenarioError(f"clock_mode = {mode!r} must be one of {', '.join(TIME_BASES)}")
        self.clock = TrialClock(mode)
        try:
            scenario_text = Path(scenario_file).read_text() if scenario_file else ""
            self.writer = Rosbag2Writer(Path(folder), chunk_size=chunk_size)
        except OSError as exc:
            raise ScenarioError(
                f"pm_recorder cannot create its bag: {describe_os_error(exc)}") from None
        self.recording = Recording(self.writer, self.clock, self._stop_recording)
        self.writer.add_metadata(SCENARIO_METADATA, {"path": scenario_file, "yaml": scenario_text})
        self.writer.add_metadata(TRIAL_METADATA, {
            "trial": trial, "plant": plant, "started_unix_ns": str(time.time_ns()),
            "use_sim_time": str(self.get_parameter("use_sim_time").value).lower()})
        self.writer.set_custom_data("pm_ilc.trial", trial)
        self.writer.set_custom_data("pm_ilc.scenario_path", scenario_file)
        namespace = self.get_namespace()
        self._recorded: list[tuple[Any, Callable[[bytes], None]]] = []
        #: topic -> its channel, once registered (at its first message, or at the close)
        self._channels: dict[str, int] = {}
        self._specs: dict[str, api.TopicSpec] = {}
        for spec in api.TOPICS:
            if spec is api.CLOCK and not record_clock:
                continue
            topic = _absolute(spec.name, namespace)
            self._specs[topic] = spec
            callback = self._writer_for(topic, spec is api.STATE)
            self._recorded.append((self.create_subscription(
                msg_type(spec), spec.name, callback, qos_profile(spec), raw=True), callback))
        # Discovery, as rosbag2 polls it; the first message registers a topic sooner.
        self._discovery = self.create_timer(DISCOVERY_PERIOD_S, self._register_discovered)
        self.get_logger().info(f"recording {len(self._specs)} topics to {folder}")

    def offered_profiles(self, topic: str) -> list[Any]:
        """Return what the publishers of ``topic`` offer (graph), or the contract's profile.

        As rosbag2 records ``offered_qos_profiles``: one profile per publisher the
        graph knows, each with its own lease and policies.
        """
        offered = [info.qos_profile for info in self.get_publishers_info_by_topic(topic)] \
            if self.context.ok() else []    # at the close after a shutdown: no graph left
        return offered or [qos_profile(self._specs[topic])]

    def _register_discovered(self) -> None:
        """Register the topics whose publishers the graph now knows, as rosbag2 does."""
        try:
            for topic in self._specs:
                if topic not in self._channels and self.get_publishers_info_by_topic(topic):
                    self._register(topic)
        except OSError as exc:
            self.recording.fail(exc)
        if len(self._channels) == len(self._specs):
            self._discovery.cancel()

    def _register(self, topic: str) -> int:
        """Add ``topic``'s channel with its publishers' offered profiles (once per topic)."""
        channel = self._channels.get(topic)
        if channel is None:
            spec = self._specs[topic]
            channel = self.writer.add_topic(topic, spec.type_name, self.offered_profiles(topic))
            self._channels[topic] = channel
        return channel

    def _writer_for(self, topic: str, clock_source: bool) -> Callable[[bytes], None]:
        """Return the callback that logs one topic (its channel registered at its first message)."""
        return self.recording.callback(-1, clock_source, lambda: self._register(topic))

    @property
    def failed(self) -> str:
        """The write error that stopped the recording ('' while it records)."""
        return self.recording.failed

    @property
    def dropped(self) -> int:
        """Messages not written after a write failed (the failed one included)."""
        return self.recording.dropped

    def _stop_recording(self, exc: OSError) -> None:
        """Say once that a write failed, keep what was written, and end the node (exit 1).

        Called by :class:`~pm_bag.recording.Recording` once, after it set ``failed``.
        """
        print(f"[pm_recorder] ERROR: cannot write the bag: {self.failed}; it holds the "
              f"{self.writer.message_count} messages before this, readable up to its last "
              "complete chunk (python -m pm_bag recover); recording stopped",
              file=sys.stderr, flush=True)
        self.context.try_shutdown()

    def _bag_file(self) -> Path:
        return self.writer.path

    def drain(self) -> int:
        """Write every message the subscriptions still hold; return how many there were."""
        drained = 0
        for subscription, callback in self._recorded:
            while True:
                try:
                    with subscription.handle:
                        taken = subscription.handle.take_message(subscription.msg_type, True)
                except Exception:  # noqa: BLE001 -- a destroyed handle: nothing left to take
                    break
                if taken is None:
                    break
                callback(taken[0])
                drained += 1
        return drained

    def close(self) -> None:
        """Drain, then finish the bag (summary, footer, metadata.yaml)."""
        drained = self.drain()
        try:
            for topic in self._specs:    # the topics no message came on: listed, empty
                self._register(topic)
            self.writer.close()
        except OSError as exc:
            self.recording.failed = self.failed or describe_os_error(exc, self._bag_file())
            print(f"[pm_recorder] ERROR: cannot finish the bag: "
                  f"{describe_os_error(exc, self._bag_file())}; "
                  f"{self.writer.folder} is readable up to its last complete chunk "
                  "(python -m pm_bag recover)", file=sys.stderr, flush=True)
            return
        ignored = self.clock.ignored_stamps
        print(f"[pm_recorder] bag closed: {self.writer.message_count} messages in "
              f"{self.writer.folder} ({drained} taken at the stop"
              + (f"; {ignored} {api.STATE.name} stamps too far ahead to move the clock"
                 if ignored else "") + ")", file=sys.stderr, flush=True)


def main(args: list[str] | None = None) -> None:
    """Run ``pm_recorder``; exit code 1 when a write failed (the bag is incomplete)."""
    made: list[RecorderNode] = []

    def factory() -> RecorderNode:
        made.append(RecorderNode())
        return made[-1]

    code = run_node(factory, args)
    sys.exit(1 if code == 0 and made and made[0].failed else code)


if __name__ == "__main__":
    main()
