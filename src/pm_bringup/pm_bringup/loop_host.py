r"""``pm_loop_host``: the simulator, the reference and the controller as nodes of one process.

The composed form of the loop (issue 14), as ros2_control's controller manager
runs read -> update -> write in one loop: ``pm_sim``, ``pm_reference`` and
``pm_ilc_controller`` are the same node classes that start alone, here on one
executor in one rclpy context.  Each state's bytes go from the plant to the
reference and the controller, and the command's bytes back to the plant,
in-process: no DDS hop inside the loop, while every contract topic is still
published as before (``joint_states``, ``reference_trajectory``, ``reference``,
``pressure_command``, ``controller_state``, ... for the recorder, bring-up and
``ros2 topic echo``):

* the plant publishes ``joint_states`` and hands the same bytes to
  :class:`InProcessLink`, which gives them to the reference node's state handler,
  then to the controller's
  :meth:`~pm_ilc_controller.controller_node.IlcControllerNode.take_state`.
  Lockstep: as a task of the executor (``create_task``, about 10 us), so the
  chain state -> command -> next state does not recurse and every other
  callback (timers, services, a stranger's command) has its turn between two
  samples, as in separate processes.  Realtime: at once, on the plant's loop
  thread, holding the controller's :attr:`serial` lock (every other controller
  callback holds it too), so the command is there well before the next tick;
  while a callback holds it the sample goes to the executor instead, and is
  dropped there if a newer one was taken first (as ``joint_states``' keep last 1);
* take-over at the first sample: the plant's gate also waits until the
  reference node may plan and the controller's subscribers are matched; the
  reference plans the lead-in from sample 0 and hands ``reference_trajectory``'s
  bytes to the controller (the same decoding and checks as from DDS) before the
  controller sees sample 0, which it answers;
* the controller publishes ``pressure_command`` and hands the bytes straight to
  the plant's command handler, with the plant's one-commander screening and
  checks as for a DDS command.  What arrives on ``pressure_command`` over DDS is
  then only judged: the own controller's copy is dropped, a stranger's makes
  the plant refuse every command (ERROR in ``sim_status``) as in separate
  processes.  Neither the controller nor the reference subscribes
  ``joint_states``: they answer their own plant only (bring-up's start gate
  counts the recorder alone there).

The process publishes asynchronously (``RMW_FASTRTPS_PUBLICATION_MODE``, unless
set): its topics are for observers, and Fast DDS's thread sends them, not the
loop's.  Start it as each node alone, with the nodes' parameters (one params
file, or one per node)::

    python -m pm_bringup.loop_host --ros-args \
        --params-file src/pm_description/config/paper_case1.yaml

``pm_bringup --host composed`` runs a trial with it.
"""

from __future__ import annotations

import os
import sys
from typing import Any, Callable

from pm_ilc_controller.controller_node import IlcControllerNode
from pm_reference.reference_node import PmReferenceNode
from pm_ros_common.node_runner import default_executor, run_nodes
from pm_sim_node.sim_node import PmSimNode

__all__ = ["InProcessLink", "PUBLICATION_MODE_ENV", "compose", "main"]

#: rmw_fastrtps's publication mode (SYNCHRONOUS: a publish sends in the caller's thread)
PUBLICATION_MODE_ENV = "RMW_FASTRTPS_PUBLICATION_MODE"


class InProcessLink:
    """The plant -> reference, controller hand-off of each state's bytes (module docstring).

    :meth:`bind` gives it the executor (after the nodes are built); no state is
    published before the executor spins.
    """

    def __init__(self, take_reference_state: Callable[[bytes], None],
                 take_state: Callable[[bytes], None], serial: Any, realtime: bool) -> None:
        self._take_reference_state = take_reference_state
        self._take_state = take_state
        self._serial = serial
        self._create_task: Callable[..., Any] | None = None
        self._handed = 0        # realtime: states handed on so far
        self._taken = 0         # ... and the newest of them taken
        self.state_out: Callable[[bytes], None] = (self._now_or_later if realtime
                                                   else self._later)

    def bind(self, executor: Any) -> Any:
        """Hand states on through ``executor`` (returned, for run_nodes)."""
        self._create_task = executor.create_task
        return executor

    def _deliver(self, data: bytes) -> None:
        self._take_reference_state(data)
        self._take_state(data)

    def _later(self, data: bytes) -> None:
        self._create_task(self._deliver, data)

    def _now_or_later(self, data: bytes) -> None:
        self._handed = handed = self._handed + 1
        serial = self._serial
        if serial.acquire(blocking=False):
            try:
                self._taken = handed
                self._deliver(data)
            finally:
                serial.release()
        else:            # a controller callback runs: the executor hands it on after that
            self._create_task(self._deliver_unless_superseded, data, handed)

    def _deliver_unless_superseded(self, data: bytes, handed: int) -> None:
        with self._serial:
            if handed > self._taken:
                self._taken = handed
                self._deliver(data)


def compose(plant: PmSimNode, reference: PmReferenceNode,
            controller: IlcControllerNode) -> InProcessLink:
    """Wire the three nodes in-process (module docstring); return the link."""
    realtime = plant.get_parameter("clock_mode").value == "realtime"
    link = InProcessLink(reference.compose(controller.take_reference), controller.take_state,
                         controller.serial, realtime)
    take_command = plant.compose(
        link.state_out, lambda: reference.ready_to_plan() and controller.subscribers_matched())
    controller.compose(take_command)
    return link


def _build(nodes: list[Any], links: list[InProcessLink]) -> None:
    """Create the controller and the reference first (subscribers up before sample 0)."""
    controller = IlcControllerNode()
    nodes.append(controller)
    reference = PmReferenceNode()
    nodes.append(reference)
    plant = PmSimNode()
    nodes.append(plant)
    links.append(compose(plant, reference, controller))


def main(args: list[str] | None = None) -> None:
    """Run ``python -m pm_bringup.loop_host --ros-args ...`` (the nodes' parameters)."""
    # Measured: lockstep with recording 3,200 -> 5,000 samples/s (docs/performance.md).
    os.environ.setdefault(PUBLICATION_MODE_ENV, "ASYNCHRONOUS")
    links: list[InProcessLink] = []
    sys.exit(run_nodes(lambda nodes: _build(nodes, links), args,
                       executor_factory=lambda: links[0].bind(default_executor())))


if __name__ == "__main__":
    main()
