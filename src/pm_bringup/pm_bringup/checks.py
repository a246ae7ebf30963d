"""``pm_bringup``'s checks of what the user typed, before any node starts (pure: no rclpy).

Each refusal is one :class:`~pm_description.scenario.ScenarioError` that names the
value and the rule it breaks; ``pm_bringup`` prints it as one line and exits 2.

* ``--param NODE:NAME=VALUE``: NAME must be one of NODE's own parameters
  (:data:`NODE_OWN_PARAMETERS`; a scenario parameter goes through ``--set``, so that
  the bag's scenario is what ran); an integer where a double belongs is taken as
  that double (``watchdog.timeout=1`` is 1.0 s), any other type is refused.
* ``--trial``: one folder name inside ``--bags``, which also names the trial's ROS
  namespace (:func:`trial_namespace`).
* ``--iterations``: the trial's last stamp must fit in a ROS time stamp.
* a relative ``trajectory.file`` is resolved against the scenario file's folder, as
  the offline run does, before the scenario is copied into the trial folder.
"""

from __future__ import annotations

import difflib
import re
from pathlib import Path
from typing import Any, Mapping

from pm_description.scenario import SCHEMA, ParamSpec, Scenario, ScenarioError, check_value, \
    specs_for
from pm_ilc_controller.safety import safety_parameters

__all__ = ["NODE_OWN_PARAMETERS", "check_node_params", "check_trial_name", "trial_namespace",
           "check_iterations", "with_absolute_files", "MAX_STAMP_S"]


def _own(*items: tuple[str, Any]) -> dict[str, Any]:
    return dict(items)


#: Each node's own parameters (not the scenario's) with a default of the declared type:
#: what ``--param`` may set.  tests/pure/test_bringup_checks.py holds it against the
#: ``declare_extra`` calls of the nodes' sources.
NODE_OWN_PARAMETERS: dict[str, dict[str, Any]] = {
    "pm_recorder": _own(("bag.folder", ""), ("bag.trial", ""), ("bag.plant", ""),
                        ("scenario_file", ""),
                        ("record.clock", False), ("bag.chunk_size", 0), ("clock_mode", "")),
    "pm_ilc_controller": _own(("trial.iterations", 0), ("buffers.directory", ""),
                              ("buffers.resume", False), ("start.min_command_subscribers", 0),
                              ("start.min_state_subscribers", 0)),
    "pm_foxglove_bridge": _own(("port", 0), ("host", ""), ("decimation", 0),
                               ("bridge.clock", False), ("scenario_file", "")),
    "pm_reference": _own(("liveliness.lease", 0.0), ("start.min_reference_subscribers", 0),
                         ("start.min_trajectory_subscribers", 0)),
    "pm_sim": _own(("clock_mode", ""), ("lockstep.stall_warning", 0.0),
                   ("realtime.spin_window", 0.0), ("safe_pressure", 0.0),
                   ("realtime.command_timeout", 0.0)),
    "pm_rig_driver": _own(("clock_mode", ""), ("device.backend", ""), ("serial.port", ""),
                          ("serial.baud", 0), ("link.hello_timeout", 0.0),
                          ("link.silence_timeout", 0.0), ("link.reconnect_period", 0.0),
                          ("link.fault_after", 0.0), ("link.max_bad_frames", 0),
                          ("safe_pressure", 0.0), ("sensor.position_offset", 0.0)),
}
#: The plant's start gate (pm_sim_node.plant_side.declare_plant_start), both plants.
_PLANT_START = _own(("start.min_subscribers", 0), ("start.min_pressure_subscribers", 0),
                    ("start.min_command_publishers", 0), ("trial.iterations", 0))
for _plant in ("pm_sim", "pm_rig_driver"):
    NODE_OWN_PARAMETERS[_plant].update(_PLANT_START)
#: The controller's safety settings are declared from pm_ilc_controller.safety's table.
NODE_OWN_PARAMETERS["pm_ilc_controller"].update(
    {name: default for name, default, _ in safety_parameters(Scenario(
        {(s.section, s.name): s.default for s in SCHEMA}))})
for _node in NODE_OWN_PARAMETERS.values():
    _node["use_sim_time"] = False           # rclpy's own, on every node

#: builtin_interfaces/Time.sec is an int32: no stamp of a trial may pass it [s]
MAX_STAMP_S = 2**31 - 1

_TRIAL_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")


def check_node_params(node_params: Mapping[str, Mapping[str, Any]]
                      ) -> dict[str, dict[str, Any]]:
    """Return ``--param`` values checked and typed as each node declares them.

    An unknown name is refused with the closest known ones; a scenario parameter is
    refused with the ``--set`` spelling.  Integers for doubles become doubles.
    """
    out: dict[str, dict[str, Any]] = {}
    for node, values in node_params.items():
        own = NODE_OWN_PARAMETERS[node]
        for name, value in values.items():
            where = f"--param {node}:{name}={value!r}: "
            if name not in own:
                scenario = {s.name for s in specs_for(node)}
                if name in scenario or name in {s.name for s in SCHEMA}:
                    raise ScenarioError(f"{where}{name} is a scenario parameter: use --set "
                                        f"{name}={value!r}, so the bag's scenario is what ran")
                close = difflib.get_close_matches(name, list(own), n=3, cutoff=0.6)
                hint = (f"did you mean {' or '.join(close)}?" if close
                        else f"{node}'s own parameters: {', '.join(sorted(own))}")
                raise ScenarioError(f"{where}{node} has no parameter {name!r}; {hint}")
            default = own[name]
            if (isinstance(default, float) and isinstance(value, int)
                    and not isinstance(value, bool)):
                value = float(value)
            check_value(ParamSpec("", name, default, "", ""), value, where)
            if name == "buffers.directory" and value and not Path(value).is_dir():
                raise ScenarioError(f"{where}the folder {value!r} does not exist (create it, "
                                    "or leave it out: the trial's own buffers/ folder)")
            out.setdefault(node, {})[name] = value
    return out


def check_trial_name(trial: str) -> str:
    """Return ``trial`` if it is one plain folder name (no path, nothing hidden)."""
    if not _TRIAL_NAME.fullmatch(trial):
        raise ScenarioError(f"--trial {trial!r} must be one folder name inside --bags: 1-100 "
                            "letters, digits, '_', '-' or '.', starting with a letter or digit "
                            "(no '/', no '..')")
    return trial


def trial_namespace(trial: str) -> str:
    """Return the ROS namespace of a trial: ``/`` + its name as a valid ROS name token.

    Every node of the trial, bring-up's listener and the recorder's topics live
    under it, so two trials on one domain never see each other's topics.
    A ROS name token is letters, digits and single underscores, not starting with a
    digit: other characters become ``_``, and ``t_`` goes before a leading digit.
    """
    token = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_]", "_", check_trial_name(trial)))
    if token[0].isdigit():
        token = "t_" + token
    return "/" + token


def check_iterations(iterations: int, seconds: float, start_s: float) -> None:
    """Refuse ``--iterations`` that would run the stamps past :data:`MAX_STAMP_S`.

    ``seconds``: the trial's length (lead-in included); ``start_s``: its first stamp
    (the wall clock in realtime, which is the later bound).
    """
    if iterations < 1:
        raise ScenarioError(f"--iterations {iterations} must be >= 1")
    if start_s + seconds > MAX_STAMP_S:
        raise ScenarioError(f"--iterations {iterations}: a trial of {seconds:.3g} s from "
                            f"{start_s:.0f} s does not fit in a ROS stamp "
                            f"(builtin_interfaces/Time.sec is an int32: at most {MAX_STAMP_S} s)")


def with_absolute_files(scenario: Scenario) -> Scenario:
    """Return ``scenario`` with a relative ``trajectory.file`` made absolute.

    Relative to the scenario file's folder, as :meth:`Scenario.reference` reads it:
    the copy bring-up writes into the trial folder then points at the same file.
    """
    name = str(scenario.get("trajectory.file"))
    if not name or Path(name).is_absolute() or scenario.source_path is None:
        return scenario
    return scenario.with_values(
        trajectory__file=str((scenario.source_path.parent / name).resolve()))
