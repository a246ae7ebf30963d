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
  :class:`~pm_ros_common.handoff.InProcessLink`, which gives them to the
  reference node's state handler, then to the controller's
  :meth:`~pm_ilc_controller.controller_node.IlcControllerNode.take_state`:
  lockstep as a task of the executor (``create_task``, about 10 us: no
  recursion, every other callback has its turn between two samples);
  realtime at once on the plant's loop thread, under the controller's
  :attr:`serial` lock, so the command is there well before the next tick;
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

    python -m pm_bringup.loop_host [--plant sim|rig] --ros-args \
        --params-file src/pm_description/config/paper_case1.yaml

``pm_bringup --host composed`` runs a trial with it.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from pm_ilc_controller.controller_node import IlcControllerNode
from pm_reference.reference_node import PmReferenceNode
from pm_ros_common.handoff import InProcessLink
from pm_ros_common.node_runner import default_executor, run_nodes
from pm_sim_node.sim_node import PmSimNode

__all__ = ["InProcessLink", "PLANTS", "PUBLICATION_MODE_ENV", "compose", "main"]

#: ``--plant``: the simulator or the rig driver
PLANTS = ("sim", "rig")

#: rmw_fastrtps's publication mode (SYNCHRONOUS: a publish sends in the caller's thread)
PUBLICATION_MODE_ENV = "RMW_FASTRTPS_PUBLICATION_MODE"


def compose(plant: Any, reference: PmReferenceNode,
            controller: IlcControllerNode) -> InProcessLink:
    """Wire the three nodes in-process (module docstring); return the link.

    ``plant``: a :class:`~pm_sim_node.sim_node.PmSimNode` or a
    :class:`~pm_rig_driver.driver_node.PmRigDriverNode` (both have ``compose``).
    """
    realtime = plant.get_parameter("clock_mode").value == "realtime"
    link = InProcessLink(reference.compose(controller.take_reference), controller.take_state,
                         controller.serial, realtime)
    take_command = plant.compose(
        link.state_out, lambda: reference.ready_to_plan() and controller.subscribers_matched())
    controller.compose(take_command)
    return link


def _build(nodes: list[Any], links: list[InProcessLink], plant: str) -> None:
    """Create the controller and the reference first (subscribers up before sample 0)."""
    controller = IlcControllerNode()
    nodes.append(controller)
    reference = PmReferenceNode()
    nodes.append(reference)
    if plant == "rig":
        from pm_rig_driver.driver_node import PmRigDriverNode
        nodes.append(PmRigDriverNode())
    else:
        nodes.append(PmSimNode())
    links.append(compose(nodes[-1], reference, controller))


def main(args: list[str] | None = None) -> None:
    """Run ``python -m pm_bringup.loop_host [--plant sim|rig] --ros-args ...``."""
    argv = list(sys.argv if args is None else args)
    plant = "sim"
    own = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "--plant" in own:
        i = own.index("--plant")
        plant = argv[i + 1] if i + 1 < len(argv) else ""
        del argv[i:i + 2]
    if plant not in PLANTS:
        print(f"[FATAL] --plant {plant!r} must be one of {', '.join(PLANTS)}", file=sys.stderr)
        sys.exit(2)
    # Measured: lockstep with recording 3,200 -> 5,000 samples/s (docs/performance.md).
    os.environ.setdefault(PUBLICATION_MODE_ENV, "ASYNCHRONOUS")
    links: list[InProcessLink] = []
    sys.exit(run_nodes(lambda nodes: _build(nodes, links, plant), argv,
                       executor_factory=lambda: links[0].bind(default_executor())))


if __name__ == "__main__":
    main()
