"""``pm_replay`` node: republishes a recorded bag's topics with their original timing.

What it publishes, and how:

* the recorded CDR bytes as they are (``Publisher.publish`` takes serialized ``bytes``),
  never decoded and re-encoded;
* on each topic with the QoS the recorder stored (the channel's ``offered_qos_profiles``),
  so latched topics (``reference_trajectory``, ``iteration_summary``) are transient_local
  again and a late subscriber still gets them;
* at ``start + (log_time - first log_time) / rate`` on the monotonic clock: every
  deadline is absolute, so a late message never delays the ones after it (no drift).
  ``log_time`` is the recorder's receive time on the trial's clock (the sample time in
  lockstep), so a lockstep trial replays at its simulated 1 kHz;
* optionally ``/clock`` (``publish_clock``) with each message group's log time, for tools
  on ``use_sim_time``; a ``/clock`` recorded in the bag is then not replayed as well.

Parameters: ``bag`` (folder or .mcap, required), ``rate`` (1.0 = original speed),
``start_offset`` (s into the bag; the newest message of each latched topic before it is
published first), ``loop`` (bool), ``topics`` (string array, empty = all: a topic whose
type this install lacks is then left out and said), ``publish_clock`` (bool),
``start.min_subscribers`` (wait until every replayed topic has that many matched
subscribers before the first message, default 0), ``start.timeout`` (s, 0 = for ever).

The whole selected range is read and scheduled at start-up (bytes, publisher and
deadline per message group), so the replay loop does nothing per message but wait and
publish; memory is about the size of the replayed part of the bag.  The loop runs in its
own thread; when it has replayed everything (not looping) it waits for reliable
subscribers to acknowledge the tail, logs the count and the time taken and shuts the
context down: the node exits by itself with code 0 (SIGINT/SIGTERM: now).

Replay a trial and watch it (with a full ROS 2 install for ``ros2``)::

    python -m pm_bag.replay_node --ros-args -p bag:=bags/<trial>   # ros2 topic echo /reference
"""

from __future__ import annotations

import struct
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from mcap.exceptions import McapError
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy

from pm_description import interface as api
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import READ_ONLY_NOTE, declare_extra, freeze_parameters
from pm_ros_common.qos import qos_profile, unacknowledged
from pm_ros_common.serialization import message_class
from pm_description.scenario import ScenarioError

from .qos import contract_qos, replay_spec
from .reader import bag_info, read_bag

__all__ = ["ReplayNode", "main", "NODE_NAME"]

NODE_NAME = "pm_replay"
CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
#: CDR of rosgraph_msgs/Clock: little-endian encapsulation header, int32 sec, uint32 nanosec.
_CLOCK_CDR = struct.Struct("<4siI")
_CDR_LITTLE_ENDIAN_HEADER = b"\x00\x01\x00\x00"
ACK_TIMEOUT_S = 10.0  # for slow subscribers to acknowledge the last messages


def _clock_cdr(log_time_ns: int) -> bytes:
    sec, nanosec = divmod(log_time_ns, api.NANOSECONDS_PER_SECOND)
    return _CLOCK_CDR.pack(_CDR_LITTLE_ENDIAN_HEADER, sec, nanosec)


@dataclass(frozen=True)
class _Group:
    """Messages of one log time: published together at one deadline."""

    offset_ns: int  # log time - start log time (before the rate is applied)
    sends: tuple[tuple[Callable[[bytes], None], bytes], ...]


class ReplayNode(Node):
    """Replays a bag; see the module docstring."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        bag = str(declare_extra(self, "bag", "", "bag folder or .mcap file to replay (required)"))
        self.rate = float(declare_extra(self, "rate", 1.0,
                                        "speed factor: 1.0 = the recorded timing, 2.0 = twice "
                                        "as fast"))
        self.start_offset = float(declare_extra(self, "start_offset", 0.0,
                                                "seconds into the bag to start from [s]"))
        self.loop = bool(declare_extra(self, "loop", False, "start again at the end"))
        # Topics to replay (absolute names), unset = all: a string array without default
        # (declare_extra infers the type from its default, and [] would be a byte array),
        # read-only from the start (freeze_parameters cannot redescribe an unset one).
        topics = ParameterDescriptor(description="topics to replay (absolute names; unset: "
                                     "all)" + READ_ONLY_NOTE, read_only=True)
        wanted = list(self.declare_parameter("topics", Parameter.Type.STRING_ARRAY,
                                             topics).value or [])
        publish_clock = bool(declare_extra(self, "publish_clock", False,
                                           "publish /clock from the log times"))
        self.min_subscribers = int(declare_extra(
            self, "start.min_subscribers", 0,
            "matched subscribers every replayed topic needs before the first message"))
        self.start_timeout = float(declare_extra(
            self, "start.timeout", 0.0, "seconds to wait for them (0 = for ever) [s]"))
        freeze_parameters(self)    # read once, here: `ros2 param set` is refused, not lost
        self.failed = False
        if not bag:
            raise ScenarioError(f"{NODE_NAME} needs -p bag:=<bag folder or .mcap file>")
        if not self.rate > 0.0:
            raise ScenarioError(f"rate = {self.rate!r} must be > 0 (1.0 = original speed)")
        if not self.start_offset >= 0.0:
            raise ScenarioError(f"start_offset = {self.start_offset!r} s must be >= 0")
        self.bag = Path(bag)
        try:
            info = bag_info(self.bag)
        except (OSError, ValueError, EOFError, struct.error, McapError) as exc:
            raise ScenarioError(f"bag = {bag!r} cannot be read: {exc}") from None
        if info["profile"] is None:
            raise ScenarioError(f"bag = {bag!r} is not an MCAP file: {info.get('error')}")
        unknown = sorted(set(wanted) - set(info["topics"]))
        if unknown:
            raise ScenarioError(f"topics {unknown} are not in bag {bag!r}; it holds "
                                f"{sorted(info['topics'])}")
        names = wanted or list(info["topics"])
        if publish_clock:
            names = [n for n in names if n != CLOCK_TOPIC]
        if not info["complete"]:
            self.get_logger().warning(f"{bag}: truncated ({info.get('error')}); replaying the "
                                      f"{info['message_count']} messages that are readable")

        classes, missing = {}, []
        for name in names:
            try:
                classes[name] = message_class(info["topics"][name]["type"])
            except LookupError as exc:
                missing.append(f"{name}: {exc}")
        if missing and (wanted or not classes):
            raise ScenarioError(f"cannot replay {'; '.join(missing)}")
        elif missing:  # a bag from another install (ros2 bag record): types this one lacks
            self.get_logger().warning(f"not replayed: {'; '.join(missing)}")
        names = list(classes)
        self._replay_publishers: dict[str, Any] = {}
        latched: set[str] = set()
        for name in names:
            spec, note = replay_spec(info["topics"][name]["offered_qos_profiles"],
                                     contract_qos(name))
            qos = qos_profile(spec)
            if note:
                self.get_logger().info(f"{name}: {note}")
            self._replay_publishers[name] = self.create_publisher(classes[name], name, qos)
            if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL:
                latched.add(name)
        self._clock_publish = (self.create_publisher(message_class(CLOCK_TYPE), CLOCK_TOPIC,
                                                     qos_profile(api.CLOCK)).publish
                               if publish_clock else None)
        self._groups, self.message_count = self._schedule(names, latched, info)
        self.span_ns = self._groups[-1].offset_ns if self._groups else 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._replay, name="pm_replay", daemon=True)
        self.get_logger().info(
            f"replaying {self.message_count} messages on {len(names)} topics of {bag} from "
            f"{self.start_offset:g} s: {self.span_ns * 1e-9:.3f} s of bag time at rate "
            f"{self.rate:g} = {self.span_ns * 1e-9 / self.rate:.3f} s"
            + (", looping" if self.loop else "")
            + (f"; waiting for {self.min_subscribers} subscribers per topic"
               if self.min_subscribers else ""))
        self._thread.start()

    # -- start-up: everything per message is done here ---------------------------------
    def _schedule(self, names: list[str], latched: set[str], info: dict[str, Any]
                  ) -> tuple[list[_Group], int]:
        """Return the replayed messages grouped by log time, with their publish functions."""
        first = info["start_time_ns"] or 0
        start = first + int(round(self.start_offset * api.NANOSECONDS_PER_SECOND))
        publish = {name: pub.publish for name, pub in self._replay_publishers.items()}
        before_start: dict[str, bytes] = {}  # newest latched message before the offset
        by_time: dict[int, list[tuple[Callable[[bytes], None], bytes]]] = {}
        for message in read_bag(self.bag, names):
            if message.log_time_ns < start:
                if message.topic in latched:
                    before_start[message.topic] = message.data
                continue
            by_time.setdefault(message.log_time_ns, []).append(
                (publish[message.topic], message.data))
        if not by_time and not before_start:
            raise ScenarioError(f"nothing to replay: start_offset = {self.start_offset:g} s is "
                                f"past the end of bag {str(self.bag)!r} "
                                f"({info['duration_ns'] * 1e-9:.3f} s long)")
        if before_start:  # latched state as of the offset goes out with the first group
            head = [(publish[topic], data) for topic, data in before_start.items()]
            first_time = min(by_time, default=start)
            by_time[first_time] = head + by_time.get(first_time, [])
        t_first = min(by_time)
        groups = []
        for log_time in sorted(by_time):
            sends = by_time[log_time]
            if self._clock_publish is not None:
                sends = [(self._clock_publish, _clock_cdr(log_time))] + sends
            groups.append(_Group(log_time - t_first, tuple(sends)))
        return groups, sum(len(v) for v in by_time.values())

    def _wait_for_subscribers(self) -> bool:
        """Wait until every replayed topic has its subscribers; False if stopped or timed out."""
        if self.min_subscribers <= 0:
            return True
        deadline = time.monotonic() + self.start_timeout if self.start_timeout > 0 else None
        while not self._stop.is_set():
            lacking = [name for name, pub in self._replay_publishers.items()
                       if pub.get_subscription_count() < self.min_subscribers]
            if not lacking:
                return True
            if deadline is not None and time.monotonic() > deadline:
                self.get_logger().error(f"no {self.min_subscribers} subscribers on {lacking} "
                                        f"after {self.start_timeout:g} s: not replaying")
                return False
            self._stop.wait(0.01)
        return False

    # -- the replay loop --------------------------------------------------------------
    def _replay(self) -> None:
        try:
            if not self._wait_for_subscribers():
                return
            scale = 1.0 / self.rate
            deadlines = [int(g.offset_ns * scale) for g in self._groups]
            sends = [g.sends for g in self._groups]
            # One pass lasts the bag span plus one mean group spacing, so a loop's
            # first sample does not land on its last one.
            spacing = self.span_ns // max(1, len(self._groups) - 1)
            pass_ns = int((self.span_ns + spacing) * scale)
            now = time.monotonic_ns
            wait = self._stop.wait
            passes = 0
            behind_ns = 0   # the most a group went out after its deadline
            started = base = now()
            while not self._stop.is_set():
                for due, group in zip(deadlines, sends):
                    remaining = base + due - now()
                    if remaining > 0 and wait(remaining * 1e-9):
                        return
                    if -remaining > behind_ns:
                        behind_ns = -remaining
                    for publish, data in group:
                        publish(data)
                passes += 1
                if not self.loop:
                    break
                base += pass_ns
            elapsed = (now() - started) * 1e-9
            for name in unacknowledged(self._replay_publishers, ACK_TIMEOUT_S):
                self.get_logger().warning(f"{name}: not all acknowledged in {ACK_TIMEOUT_S:g} s")
            self.get_logger().info(
                f"replay done: {self.message_count * passes} messages in {elapsed:.3f} s "
                f"(expected {self.span_ns * 1e-9 / self.rate:.3f} s; at most "
                f"{behind_ns * 1e-9:.3f} s behind the schedule)")
        except Exception as exc:  # noqa: BLE001 - report, then end the node with code 1
            if not self._stop.is_set() and self.context.ok():
                self.failed = True
                self.get_logger().error(f"replay failed: {type(exc).__name__}: {exc}")
        finally:
            if not self._stop.is_set():
                self.context.try_shutdown()  # run_node's spin loop ends; exit code 0

    def close(self) -> None:
        """Stop the replay thread (called by run_node before destroy_node)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


def main(args: list[str] | None = None) -> None:
    """Run ``pm_replay``; exit code 0 when the replay ended, 1 if it failed, 2 bad parameters."""
    made: list[ReplayNode] = []

    def factory() -> ReplayNode:
        made.append(ReplayNode())
        return made[-1]

    code = run_node(factory, args)
    sys.exit(1 if code == 0 and made and made[0].failed else code)


if __name__ == "__main__":
    main()
