r"""``pm_loop_host``: the simulator and the controller as two nodes of one process.

The composed form of the loop (issue 14): ``pm_sim`` and ``pm_ilc_controller``
are the same node classes that start alone, here on one executor in one rclpy
context.  The plant's state bytes go to the controller and its command bytes
back to the plant in-process, no DDS hop inside the loop, while every contract
topic is still published as before (``joint_states``, ``pressure_command``,
``controller_state``, ... for the recorder, bring-up and ``ros2 topic echo``):

* the plant publishes ``joint_states`` and hands the same bytes to
  :class:`InProcessLink`, which keeps the newest and wakes the executor by a
  guard condition; its callback gives them to the controller's
  :meth:`~pm_ilc_controller.controller_node.IlcControllerNode.take_state`.  So
  the controller runs on the executor's thread as it does alone (realtime: the
  plant's loop thread only stores and triggers), and lockstep's chain
  state -> command -> next state does not recurse;
* the controller publishes ``pressure_command`` and hands the bytes straight to
  the plant's command handler, with the plant's one-commander screening and
  checks as for a DDS command.  What arrives on ``pressure_command`` over DDS is
  then only judged: the own controller's copy is dropped, a stranger's makes
  the plant refuse every command (ERROR in ``sim_status``) as in separate
  processes.  The controller drops ``joint_states`` from DDS: its law answers
  its own plant only.

Start it as each node alone, with both nodes' parameters (one params file, or
one per node)::

    python -m pm_bringup.loop_host --ros-args \
        --params-file src/pm_description/config/paper_case1.yaml

``pm_bringup --host composed`` runs a trial with it.
"""

from __future__ import annotations

import sys
import threading
from typing import Any, Callable

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from pm_ilc_controller.controller_node import IlcControllerNode
from pm_ros_common.node_runner import run_nodes
from pm_sim_node.sim_node import PmSimNode

__all__ = ["InProcessLink", "compose", "main"]


class InProcessLink:
    """The plant -> controller hand-off: the newest state bytes, delivered on the executor.

    :meth:`state_out` may be called from any thread (the realtime plant's loop
    thread); it only stores the bytes and triggers the guard condition.  The
    executor's callback delivers each stored sample once (a resent sample is
    stored again: delivered again); an uncontended lock, nothing allocated per
    sample.  A sample overwritten before delivery is lost as on ``joint_states``
    (keep last 1): the realtime plant counts its late answer.
    """

    def __init__(self, node: Node, take_state: Callable[[bytes], None] | None = None) -> None:
        self.take_state = take_state
        self._state = b""
        self._fresh = False
        self._lock = threading.Lock()
        self._guard = node.create_guard_condition(self._deliver)
        self._trigger = self._guard.trigger

    def state_out(self, data: bytes) -> None:
        """Keep ``data`` (a ``joint_states`` message's CDR bytes) and wake the executor."""
        with self._lock:
            self._state, self._fresh = data, True
        self._trigger()

    def _deliver(self) -> None:
        with self._lock:
            if not self._fresh:
                return
            data, self._fresh = self._state, False
        self.take_state(data)


def compose(plant: PmSimNode, controller: IlcControllerNode) -> InProcessLink:
    """Wire ``plant`` and ``controller`` in-process (module docstring); return the link."""
    link = InProcessLink(plant)
    take_command = plant.compose(link.state_out)
    link.take_state = controller.compose(take_command)
    return link


def _build(nodes: list[Any]) -> None:
    """Create the controller first (its subscribers up before sample 0), then the plant."""
    controller = IlcControllerNode()
    nodes.append(controller)
    plant = PmSimNode()
    nodes.append(plant)
    compose(plant, controller)


def main(args: list[str] | None = None) -> None:
    """Run ``python -m pm_bringup.loop_host --ros-args ...`` (both nodes' parameters)."""
    # rclpy 7.1's EventsExecutor refuses guard conditions ("Guard conditions not supported")
    sys.exit(run_nodes(_build, args, executor_factory=SingleThreadedExecutor))


if __name__ == "__main__":
    main()
