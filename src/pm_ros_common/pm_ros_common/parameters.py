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

__all__ = ["declare_scenario", "declare_extra", "descriptor"]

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
