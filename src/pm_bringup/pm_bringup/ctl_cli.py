"""``pm_ilc_ctl``: talk to a running controller from a terminal (no ros2cli needed).

::

    pm_ilc_ctl status                 # mode, reason and counts (controller_status)
    pm_ilc_ctl reset                  # <node>/reset_fault: clear a latched fault
    pm_ilc_ctl set gains.k2=60.0      # change gains/bounds; applied at the next iteration

Run it in the same ROS graph as the controller (inside ``scripts/rosns`` with
the nodes, or with the same ``ROS_DOMAIN_ID`` on a rig).  Exit code 0 when the
controller answered and agreed, 1 when it refused (the reason is printed), 2 on
bad arguments or when no controller answered within ``--timeout``.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any, Sequence

from pm_description.scenario import CONTROLLER_NODE, ScenarioError, parse_overrides

__all__ = ["main"]


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pm_ilc_ctl", description=__doc__.split("\n\n")[0])
    parser.add_argument("--timeout", type=float, default=5.0,
                        help="seconds to wait for the controller (5)")
    parser.add_argument("--node", default=CONTROLLER_NODE,
                        help=f"the controller's node name ({CONTROLLER_NODE})")
    parser.add_argument("--trial", default=None,
                        help="the pm_bringup trial (its --trial name): its nodes run in the "
                             "namespace /<trial>; without it, the root namespace")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("status", help="print controller_status")
    sub.add_parser("reset", help="call the controller's reset_fault (<node>/reset_fault)")
    setp = sub.add_parser("set", help="set controller parameters NAME=VALUE")
    setp.add_argument("assignments", nargs="+", metavar="NAME=VALUE")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _build_parser().parse_args(argv)
    if not args.timeout > 0:
        print(f"pm_ilc_ctl: error: --timeout {args.timeout} must be > 0", file=sys.stderr)
        return 2
    values: dict[str, Any] = {}
    namespace = "/"
    if args.trial is not None:
        from .checks import trial_namespace
        try:
            namespace = trial_namespace(args.trial)
        except ScenarioError as exc:
            print(f"pm_ilc_ctl: error: {exc}", file=sys.stderr)
            return 2
    if args.command == "set":
        try:
            values = {k.replace("__", "."): v
                      for k, v in parse_overrides(args.assignments).items()}
        except ScenarioError as exc:
            print(f"pm_ilc_ctl: error: {exc}", file=sys.stderr)
            return 2

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    from pm_description import interface as api
    from pm_ros_common.qos import qos_profile, srv_type
    from pm_ros_common.serialization import deserialize_or_none

    rclpy.init(args=["--ros-args", "--disable-rosout-logs"])
    node = rclpy.create_node("pm_ilc_ctl", namespace=namespace)
    deadline = time.monotonic() + args.timeout

    def wait(future: Any, what: str) -> Any:
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError(f"no answer from {what} within {args.timeout:g} s")
            rclpy.spin_once(node, timeout_sec=0.05)
        return future.result()

    try:
        if args.command == "status":
            got: list[Any] = []

            def take(data: bytes) -> None:   # raw: anyone's bytes on the domain
                msg = deserialize_or_none(data, DiagnosticArray)
                if msg is not None and len(msg.status) == 1:
                    got.append(msg)

            node.create_subscription(DiagnosticArray, api.CONTROLLER_STATUS.name, take,
                                     qos_profile(api.CONTROLLER_STATUS), raw=True)
            while not got:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no {api.CONTROLLER_STATUS.name} within "
                                       f"{args.timeout:g} s: is the controller running?")
                rclpy.spin_once(node, timeout_sec=0.05)
            # The topic keeps its last changes for late joiners, oldest first: take them all.
            settle = time.monotonic() + 0.3
            while time.monotonic() < settle:
                rclpy.spin_once(node, timeout_sec=0.05)
            (status,) = got[-1].status
            print(status.message)
            for kv in status.values:
                print(f"  {kv.key}: {kv.value}")
            return 0
        if args.command == "reset":
            reset = api.RESET_FAULT.client_name(args.node)   # the controller's, not ours
            client = node.create_client(srv_type(api.RESET_FAULT), reset)
            if not client.wait_for_service(timeout_sec=args.timeout):
                raise TimeoutError(f"no {node.resolve_service_name(reset)} service: is the "
                                   "controller up?")
            result = wait(client.call_async(srv_type(api.RESET_FAULT).Request()), reset)
            print(result.message)
            return 0 if result.success else 1
        service = f"{namespace.rstrip('/')}/{args.node}/set_parameters"
        client = node.create_client(SetParameters, service)
        if not client.wait_for_service(timeout_sec=args.timeout):
            raise TimeoutError(f"no {service} service: is the controller up?")
        request = SetParameters.Request()
        request.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        results = wait(client.call_async(request), "set_parameters").results
        refused = 0
        for (name, value), result in zip(values.items(), results):
            if result.successful:
                print(f"{name} = {value!r}: accepted (applied at the next iteration boundary)")
            else:
                refused += 1
                print(f"{name} = {value!r}: {result.reason}")
        return 1 if refused else 0
    except TimeoutError as exc:
        print(f"pm_ilc_ctl: {exc}", file=sys.stderr)
        return 2
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
