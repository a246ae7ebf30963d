"""A trial's nodes from outside: parameters that cannot change at runtime are refused.

docs/faults.md, "A trial's processes and files".  pm_reference, pm_sim and
pm_recorder read their parameters once, at start-up: ``ros2 param set`` on
them is refused (read-only descriptors), where it used to answer
"successful" and change nothing.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

rclpy = pytest.importorskip("rclpy")
# The imports below need rclpy, so they follow the skip (E402).

from rcl_interfaces.srv import DescribeParameters, SetParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from support.node_processes import PARAMS, Process  # noqa: E402

pytestmark = pytest.mark.ros


def _call(executor: Any, client: Any, request: Any, what: str) -> Any:
    assert client.wait_for_service(timeout_sec=30.0), f"no {what} service"
    future = client.call_async(request)
    deadline = time.monotonic() + 10.0
    while not future.done():
        assert time.monotonic() < deadline, f"{what} did not answer"
        executor.spin_once(timeout_sec=0.05)
    return future.result()


@pytest.mark.parametrize("module,node_name,parameter,value,extra", [
    ("pm_reference.reference_node", "pm_reference", "liveliness.lease", 0.5, ()),
    ("pm_reference.reference_node", "pm_reference", "trajectory.amplitude", 0.001, ()),
    ("pm_sim_node.sim_node", "pm_sim", "lockstep.stall_warning", 1.0, ()),
    ("pm_sim_node.sim_node", "pm_sim", "plant.benchmark.a", 1.0, ()),
    ("pm_bag.recorder_node", "pm_recorder", "record.clock", True, ("bag.folder:={bag}",)),
])
def test_a_parameter_the_node_reads_only_at_start_up_is_refused_at_runtime(
        context: Any, tmp_path: Path, module: str, node_name: str, parameter: str,
        value: Any, extra: tuple[str, ...]):
    args = ["--ros-args", "--params-file", str(PARAMS)]
    for item in extra:
        args += ["-p", item.format(bag=tmp_path / "bag")]
    proc = Process(module, args, tmp_path)
    node = Node("pm_param_prober", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        setter = node.create_client(SetParameters, f"/{node_name}/set_parameters")
        describer = node.create_client(DescribeParameters, f"/{node_name}/describe_parameters")
        request = SetParameters.Request()
        request.parameters = [Parameter(parameter, value=value).to_parameter_msg()]
        (result,) = _call(executor, setter, request, f"{node_name}/set_parameters").results
        assert not result.successful, f"{node_name} accepted {parameter} = {value!r}"
        assert "read-only" in result.reason and parameter in result.reason, result.reason
        (described,) = _call(executor, describer, DescribeParameters.Request(names=[parameter]),
                             f"{node_name}/describe_parameters").descriptors
        assert described.read_only and "start-up" in described.description
        assert proc.proc.poll() is None, proc.output()
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        proc.stop()
