"""The reference bag the bag tests write: four topics of four message types, interleaved.

The pure tests build the messages with rosbags, the ROS tests with rclpy; both
write them through :func:`write_reference_bag` with their own serializer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

from pm_bag import QosProfile, Rosbag2Writer, read_metadata_yaml

T0 = 1_700_000_000_000_000_000  # a plausible epoch time in ns
SCENARIO_YAML = "scenario:\n  name: paper_case1\n  trials: 30\n"

#: topic -> (type, count, period ns); the builders are the test module's
TOPIC_LAYOUT = {
    "/joint_states": ("sensor_msgs/msg/JointState", 300, 1_000_000),
    "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", 7, 40_000_000),
    "/ilc/theta": ("std_msgs/msg/Float64MultiArray", 30, 10_000_000),
    "/load/wrench": ("geometry_msgs/msg/WrenchStamped", 60, 5_000_000),
}


def topics_with(builders: Mapping[str, Callable[[int], Any]]
                ) -> dict[str, tuple[str, Callable[[int], Any], int, int]]:
    """Return topic -> (type, builder, count, period ns) for the builders of each topic."""
    return {topic: (type_name, builders[topic], count, period)
            for topic, (type_name, count, period) in TOPIC_LAYOUT.items()}


def write_reference_bag(folder: Path, topics: Mapping[str, tuple[str, Callable[[int], Any], int,
                                                                 int]],
                        serialize: Callable[[Any], bytes], **writer_kwargs: Any
                        ) -> dict[str, list[tuple[int, bytes]]]:
    """Write the topics interleaved in time order; return topic -> [(log_time, cdr)]."""
    events = []
    for topic, (_type, build, count, period) in topics.items():
        for k in range(count):
            events.append((T0 + 3 + k * period, topic, serialize(build(k))))
    events.sort()
    written: dict[str, list[tuple[int, bytes]]] = {topic: [] for topic in topics}
    with Rosbag2Writer(folder, **writer_kwargs) as writer:
        writer.add_topic("/joint_states", "sensor_msgs/msg/JointState",
                         [{"history": 1, "depth": 0, "reliability": "best_effort",
                           "durability": 2, "deadline": {"sec": 0, "nsec": 0}}])
        writer.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray",
                         QosProfile(durability="transient_local", depth=1))
        writer.add_topic("/ilc/theta", "std_msgs/msg/Float64MultiArray")
        writer.add_topic("/load/wrench", "geometry_msgs/msg/WrenchStamped")
        writer.add_metadata("scenario", {"yaml": SCENARIO_YAML, "name": "paper_case1"})
        for log_time, topic, data in events:
            writer.write(topic, data, log_time, publish_time_ns=log_time - 1)
            written[topic].append((log_time, data))
    return written


def load_metadata_yaml(folder: Path) -> dict:
    """Return the rosbag2_bagfile_information of a bag's metadata.yaml (pm_bag's reader)."""
    return read_metadata_yaml(folder)
