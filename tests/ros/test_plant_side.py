"""The plant's one-commander rule against the graph's names (PlantTopics, in this process).

The graph names a new writer's node only after its ros_discovery_info arrives; a
controller started again must not be taken for a second commander meanwhile, and a
writer that never names a node must be one after the grace.  The graph is a stand-in
here, so that what it says and when is the test's.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest
from rclpy.node import Node

from pm_description.interface import PRESSURE_COMMAND
from pm_sim_node import plant_side
from pm_sim_node.plant_loop import LockstepLoop, RealtimeLoop

UNKNOWN = "_NODE_NAME_UNKNOWN_"
SAFE_PA = 338536.0


class Graph:
    """What the stand-in graph reports: the matched count and the writers' node names."""

    def __init__(self) -> None:
        self.nodes: list[str] = ["pm_ilc_controller"]

    def get_publisher_count(self) -> int:
        return len(self.nodes)

    def publishers_info(self, topic: str) -> list[Any]:
        assert topic == PRESSURE_COMMAND.name
        return [SimpleNamespace(node_namespace="/", node_name=name, endpoint_gid=bytes(24))
                for name in self.nodes]


@pytest.fixture
def topics(context, monkeypatch):
    node = Node("pm_sim_test", context=context)
    graph = Graph()
    topics = plant_side.PlantTopics(node, lambda _d: None, lambda _d: None, PRESSURE_COMMAND)
    topics.command_sub = graph
    monkeypatch.setattr(node, "get_publishers_info_by_topic", graph.publishers_info)
    topics.safe_pa = SAFE_PA
    clock = [100.0]
    monkeypatch.setattr(plant_side.time, "monotonic", lambda: clock[0])
    yield topics, graph, clock
    node.destroy_node()


def _command(pressure: float = 350000.0, stamp: int = 5_000_000) -> bytes:
    from rclpy.serialization import serialize_message
    from pm_ros_common.qos import msg_type

    msg = msg_type(PRESSURE_COMMAND)(fluid_pressure=pressure)
    msg.header.stamp.nanosec = stamp
    return serialize_message(msg)


@pytest.mark.parametrize("loop_class", [LockstepLoop, RealtimeLoop])
def test_a_controller_started_again_is_obeyed_once_the_graph_names_it(topics, loop_class):
    topics, graph, clock = topics
    loop = LockstepLoop(1_000_000, float, 1.0) if loop_class is LockstepLoop \
        else RealtimeLoop(1_000_000, float)
    graph.nodes = ["pm_ilc_controller", UNKNOWN]      # the old writer, the new one unnamed
    held = topics.command(_command(), loop)
    assert held == (None if loop.mode == "lockstep" else (5_000_000, SAFE_PA))
    assert loop.foreign_commands == 1 and loop.commander_error == ""   # quiet: no ERROR
    clock[0] += 0.5 * plant_side.UNNAMED_GRACE_S
    graph.nodes = ["pm_ilc_controller", "pm_ilc_controller"]   # named: the same node
    assert topics.command(_command(), loop) == (5_000_000, 350000.0)
    assert loop.commander_error == ""


def test_a_writer_that_never_names_a_node_is_a_second_commander_after_the_grace(topics):
    topics, graph, clock = topics
    loop = RealtimeLoop(1_000_000, float)
    graph.nodes = ["pm_ilc_controller", UNKNOWN]
    assert topics.command(_command(), loop) == (5_000_000, SAFE_PA)
    assert loop.commander_error == ""
    clock[0] += plant_side.UNNAMED_GRACE_S
    assert topics.command(_command(), loop) == (5_000_000, SAFE_PA)
    assert "2 nodes publish on pressure_command" in loop.commander_error
    assert loop.foreign_commands == 2
