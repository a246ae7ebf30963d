r"""``pm_recorder`` node: records every topic of the contract to a rosbag2 MCAP bag.

Subscribes to every topic of :data:`pm_description.interface.TOPICS` with its
contract QoS and ``raw=True``, so what is written is exactly what went over
the wire (CDR bytes, never deserialized), through
:class:`pm_bag.Rosbag2Writer`.  The scenario file is
stored in the bag as an MCAP metadata record ``pm_ilc.scenario`` (and in
``metadata.yaml``'s ``custom_data``), with the trial's name and clock mode.

Times: a message's MCAP ``log_time`` is its header stamp (every loop topic is
stamped with its sample time, ``/clock`` carries it as its first field), so the
bag's time axis is the trial's sample time in both clock modes and
``ros2 bag play`` replays a lockstep trial at its simulated rate.  Unstamped
or latched messages (``reference_trajectory``, summaries, status) get the
newest sample time seen.  ``publish_time`` is the recorder's receive time
(system clock).

The bag is closed on every stop (SIGINT, SIGTERM, shutdown), after the recorder
has taken every message its subscriptions still hold; a recorder killed
with SIGKILL leaves a file readable up to its last complete chunk, and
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
from pm_ros_common.cdr import read_stamp
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra
from pm_ros_common.qos import msg_type, qos_profile
from pm_description.scenario import ScenarioError

from .writer import DEFAULT_CHUNK_SIZE, Rosbag2Writer

__all__ = ["RecorderNode", "main", "SCENARIO_METADATA", "TRIAL_METADATA"]

SCENARIO_METADATA = "pm_ilc.scenario"
TRIAL_METADATA = "pm_ilc.trial"
_STAMPED_TOPICS = {t.name for t in api.LOOP_TOPICS} | {api.CLOCK.name}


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
        scenario_file = str(declare_extra(self, "scenario_file", "",
                                          "scenario YAML to store in the bag"))
        record_clock = bool(declare_extra(self, "record.clock", False,
                                          "also record /clock (redundant with the stamps)"))
        chunk_size = int(declare_extra(self, "bag.chunk_size", DEFAULT_CHUNK_SIZE,
                                       "MCAP chunk size in bytes (what SIGKILL can lose)"))
        if not folder:
            raise ScenarioError("pm_recorder needs -p bag.folder:=<folder>")
        scenario_text = Path(scenario_file).read_text() if scenario_file else ""
        self.writer = Rosbag2Writer(Path(folder), chunk_size=chunk_size)
        self.writer.add_metadata(SCENARIO_METADATA, {"path": scenario_file, "yaml": scenario_text})
        self.writer.add_metadata(TRIAL_METADATA, {
            "trial": trial, "started_unix_ns": str(time.time_ns()),
            "use_sim_time": str(self.get_parameter("use_sim_time").value).lower()})
        self.writer.set_custom_data("pm_ilc.trial", trial)
        self.writer.set_custom_data("pm_ilc.scenario_path", scenario_file)
        self._latest_stamp = 0
        namespace = self.get_namespace()
        self._recorded: list[tuple[Any, Callable[[bytes], None]]] = []
        for spec in api.TOPICS:
            if spec is api.CLOCK and not record_clock:
                continue
            topic = _absolute(spec.name, namespace)
            channel = self.writer.add_topic(topic, spec.type_name, qos_profile(spec))
            record = self._writer_for(channel, spec.name in _STAMPED_TOPICS)
            self._recorded.append((self.create_subscription(msg_type(spec), spec.name, record,
                                                            qos_profile(spec), raw=True), record))
        self.get_logger().info(f"recording {len(self.writer.topic_message_counts())} topics to "
                               f"{folder}")

    def _writer_for(self, channel: int, stamped: bool) -> Callable[[bytes], None]:
        write = self.writer.write_channel
        now = time.time_ns

        if stamped:
            def record_stamped(data: bytes) -> None:
                stamp = read_stamp(data)
                if stamp is None:  # big-endian or too short: the newest known sample time
                    stamp = self._latest_stamp
                elif stamp > self._latest_stamp:
                    self._latest_stamp = stamp
                write(channel, data, stamp if stamp >= 0 else 0, now())
            return record_stamped

        def record_other(data: bytes) -> None:
            write(channel, data, self._latest_stamp, now())
        return record_other

    def drain(self) -> int:
        """Write every message the subscriptions still hold; return how many there were.

        At a stop the executor no longer runs, but DDS may hold messages delivered
        to this reader and not yet taken (a loaded machine: the plant's final status).
        """
        drained = 0
        for subscription, record in self._recorded:
            while True:
                try:
                    with subscription.handle:
                        taken = subscription.handle.take_message(subscription.msg_type, True)
                except Exception:  # noqa: BLE001 -- a destroyed handle: nothing left to take
                    break
                if taken is None:
                    break
                record(taken[0])
                drained += 1
        return drained

    def close(self) -> None:
        """Drain, then finish the bag (summary, footer, metadata.yaml)."""
        drained = self.drain()
        self.writer.close()
        print(f"[pm_recorder] bag closed: {self.writer.message_count} messages in "
              f"{self.writer.folder} ({drained} taken at the stop)", file=sys.stderr, flush=True)


def main(args: list[str] | None = None) -> None:
    sys.exit(run_node(RecorderNode, args))


if __name__ == "__main__":
    main()
