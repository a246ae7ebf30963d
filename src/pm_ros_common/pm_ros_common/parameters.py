"""Scenario parameters declared on a node, each with a descriptor.

Every parameter of :data:`pm_description.scenario.SCHEMA` that a node reads is
declared with its type, unit and meaning, so ``--ros-args --params-file`` loads
a scenario and ``ros2 param describe`` explains each one.
"""

from __future__ import annotations

from typing import Any

from pm_description.scenario import SCHEMA, ParamSpec, Scenario, check_value, specs_for
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.node import Node

__all__ = ["declare_scenario", "declare_extra", "descriptor", "freeze_parameters",
           "READ_ONLY_NOTE"]

#: appended to the description of a parameter that :func:`freeze_parameters` made read-only
READ_ONLY_NOTE = " (read only: applied at start-up; restart the node to change it)"

_PARAM_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "integer": ParameterType.PARAMETER_INTEGER,
                "double": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING,
                "double_array": ParameterType.PARAMETER_DOUBLE_ARRAY}


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """Return the ROS parameter descriptor of a schema entry (type, unit, meaning, choices)."""
    unit = f" [{spec.unit}]" if spec.unit else ""
    choices = f" (one of: {', '.join(spec.choices)})" if spec.choices else ""
    return ParameterDescriptor(name=spec.name, type=_PARAM_TYPES[spec.type_name],
                               description=f"{spec.description}{unit}{choices}",
                               read_only=False)


def declare_scenario(node: Node, node_name: str) -> Scenario:
    """Declare the shared and ``node_name`` scenario parameters; return the scenario.

    Parameters of other sections keep their defaults in the returned scenario
    (a node only knows its own).  A value that breaks the schema raises
    :class:`~pm_description.scenario.ScenarioError` naming it.
    """
    values = {(s.section, s.name): s.default for s in SCHEMA}
    for spec in specs_for(node_name):
        value = node.declare_parameter(spec.name, spec.default, descriptor(spec)).value
        if spec.type_name == "double_array":
            value = [float(v) for v in value]
        values[(spec.section, spec.name)] = check_value(spec, value, f"{node_name}: ")
    return Scenario(values)


def declare_extra(node: Node, name: str, default: Any, description: str) -> Any:
    """Declare a node's own (non-scenario) parameter with a descriptor; return its value."""
    spec = ParamSpec("", name, default, "", description)
    return node.declare_parameter(name, default, descriptor(spec)).value


def freeze_parameters(node: Node, keep: tuple[str, ...] = ("use_sim_time",)) -> None:
    """Make every declared parameter of ``node`` (but ``keep``) read-only in its descriptor.

    For a node that reads its parameters once, at start-up: without this, ``ros2
    param set`` answers "successful" and nothing changes.  A read-only parameter is
    refused by rclpy itself ("Trying to set a read-only parameter") and ``ros2 param
    describe`` shows it; ``--ros-args -p`` and ``--params-file`` still set it at start.
    Call it at the end of the node's ``__init__``, after every declaration.  rclpy
    cannot redescribe a parameter declared without a value and not given one: declare
    such a parameter read-only itself (it is then left as it is here).
    """
    for name in list(node.get_parameters_by_prefix("")):
        if name in keep:
            continue
        current = node.describe_parameter(name)
        if current.read_only:
            continue
        frozen = ParameterDescriptor()
        frozen.name = current.name
        frozen.type = current.type
        frozen.description = current.description + READ_ONLY_NOTE
        frozen.additional_constraints = current.additional_constraints
        frozen.floating_point_range = current.floating_point_range
        frozen.integer_range = current.integer_range
        frozen.dynamic_typing = current.dynamic_typing
        frozen.read_only = True
        node.set_descriptor(name, frozen)
