"""A trial bag written from an offline run, without ROS: what pm_recorder would have recorded.

The messages are built and serialised with rosbags' Jazzy type store and
written with :class:`pm_bag.Rosbag2Writer` under the contract's topics, QoS
and metadata records, so ``pm_ilc_tools.analysis.load_trial`` reads it as a
recorded trial.  ``statuses`` adds ``controller_status`` / ``sim_status``
messages (faults, rejected samples) at chosen sample indices.  ``plant="sim"``
records what pm_sim adds: a ``sim_status`` of ``pm_sim``, the latched
``reference_trajectory`` (stamp t0) and, with the scenario's sensor noise on,
``pm_sim/true_joint_states`` (the offline run's x1, x2) beside ``joint_states``,
which then holds x1 + (-1)^k ``MEASUREMENT_OFFSET`` (a stand-in for the noise).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from rosbags.typesys import Stores, get_typestore

from pm_bag import QosProfile, Rosbag2Writer
from pm_description import interface as api
from pm_description.scenario import SIM_NODE, Scenario
from pm_ilc_controller.simulation import simulate
from pm_ilc_tools.analysis import SCENARIO_METADATA, SIGNAL_OF_LABEL, TRIAL_METADATA

STORE = get_typestore(Stores.ROS2_JAZZY)
T0_NS = 1_700_000_000_000_000_000  # the stamps' epoch: a plausible trial start
MEASUREMENT_OFFSET = 1e-5          # m: joint_states - true x1 of a noisy plant="sim" bag


def _new(type_name: str, **fields: Any) -> Any:
    return STORE.types[type_name](**fields)


def _cdr(msg: Any) -> bytes:
    return bytes(STORE.serialize_cdr(msg, msg.__msgtype__))


def _header(stamp_ns: int, frame_id: str = "") -> Any:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return _new("std_msgs/msg/Header", frame_id=frame_id,
                stamp=_new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec))


def _duration(seconds: float) -> Any:
    ns = int(round(seconds * 1e9))
    return _new("builtin_interfaces/msg/Duration", sec=ns // 1_000_000_000,
                nanosec=ns % 1_000_000_000)


def _joint_state(stamp_ns: int, names: Sequence[str], position: Sequence[float],
                 velocity: Sequence[float] = ()) -> bytes:
    return _cdr(_new("sensor_msgs/msg/JointState", header=_header(stamp_ns), name=list(names),
                     position=np.asarray(position, dtype=float),
                     velocity=np.asarray(velocity, dtype=float), effort=np.zeros(0)))


def diagnostic_array(stamp_ns: int, level: int, name: str, message: str,
                     values: Mapping[str, str]) -> bytes:
    """Return one DiagnosticArray with one status (the controller's and the plant's format)."""
    status = _new("diagnostic_msgs/msg/DiagnosticStatus", level=level, name=name,
                  message=message, hardware_id="",
                  values=[_new("diagnostic_msgs/msg/KeyValue", key=k, value=str(v))
                          for k, v in values.items()])
    return _cdr(_new("diagnostic_msgs/msg/DiagnosticArray", header=_header(stamp_ns),
                     status=[status]))


def write_offline_bag(folder: Path, scenario: Scenario, iterations: int, trial: str = "offline",
                      statuses: Sequence[tuple[str, int, bytes]] = (),
                      namespace: str = "", plant: str = "", plant_metadata: str | None = None,
                      sim_status: bool = True,
                      summaries: Sequence[Mapping[str, float]] = ()) -> Path:
    """Simulate ``scenario`` and write it as ``pm_recorder`` would; return the bag folder.

    ``statuses``: (topic, sample index, CDR bytes) of extra status messages;
    ``namespace``: the trial's (``/<trial>``, as pm_bringup runs one), '' for none;
    ``plant``: "sim" for pm_sim's extra topics (module docstring), '' for none;
    ``plant_metadata``: the plant the trial's metadata names (``plant`` unless given);
    ``sim_status``: False leaves pm_sim's ``sim_status`` out (a bag cut before its first);
    ``summaries``: rows written as the controller's ``iteration_summary``, row i at the end
    of iteration i + 1.
    """
    record = simulate(scenario, iterations)
    dt_ns = int(round(1e9 / scenario.sample_rate))
    labels = [label for label, *_ in api.CONTROLLER_STATE_FIELDS]
    signal_of = dict(SIGNAL_OF_LABEL)
    s = record.signals
    n = record.samples
    with Rosbag2Writer(folder) as writer:
        writer.add_metadata(SCENARIO_METADATA, {"path": "", "yaml": scenario.to_yaml()})
        writer.add_metadata(TRIAL_METADATA, {"trial": trial, "plant": plant if plant_metadata
                                             is None else plant_metadata,
                                             "started_unix_ns": str(T0_NS),
                                             "use_sim_time": "false"})
        channel = {spec.name: writer.add_topic(f"{namespace}/{spec.name}", spec.type_name,
                                               QosProfile(depth=spec.qos.depth))
                   for spec in (api.STATE, api.REFERENCE, api.CONTROLLER_STATE,
                                api.CONTROLLER_STATUS, api.SIM_STATUS)
                   + ((api.ITERATION_SUMMARY,) if summaries else ())
                   + ((api.TRUE_STATE, api.REFERENCE_TRAJECTORY) if plant == "sim" else ())}
        noisy = plant == "sim" and scenario.noise().enabled
        if plant == "sim" and sim_status:
            writer.write_channel(channel[api.SIM_STATUS.name], diagnostic_array(
                T0_NS, api.LEVEL_OK, SIM_NODE, "running", {"clock_mode": "lockstep"}), T0_NS)
        if plant == "sim":
            writer.write_channel(channel[api.REFERENCE_TRAJECTORY.name], _cdr(_new(
                "trajectory_msgs/msg/JointTrajectory", header=_header(T0_NS),
                joint_names=[api.JOINT_NAME], points=[])), T0_NS)
        extra = {}
        for topic, index, data in statuses:
            extra.setdefault(index, []).append((topic, data))
        for i in range(iterations):
            for k in range(n):
                index = i * n + k
                stamp = T0_NS + index * dt_ns
                for topic, data in extra.get(index, ()):
                    writer.write_channel(channel[topic], data, stamp)
                measured = s["x1"][i, k] + (MEASUREMENT_OFFSET * (-1) ** k if noisy else 0.0)
                writer.write_channel(channel[api.STATE.name], _joint_state(
                    stamp, [api.JOINT_NAME], [measured], [s["x2"][i, k]]), stamp)
                if noisy:
                    writer.write_channel(channel[api.TRUE_STATE.name], _joint_state(
                        stamp, [api.JOINT_NAME], [s["x1"][i, k]], [s["x2"][i, k]]), stamp)
                point = _new("trajectory_msgs/msg/JointTrajectoryPoint",
                             positions=np.array([s["x1r"][i, k]]),
                             velocities=np.array([s["x2r"][i, k]]),
                             accelerations=np.array([record.reference.x2_dot[k]]),
                             effort=np.zeros(0),
                             time_from_start=_duration(k / scenario.sample_rate))
                writer.write_channel(channel[api.REFERENCE.name], _cdr(_new(
                    "trajectory_msgs/msg/JointTrajectory", header=_header(stamp),
                    joint_names=[api.JOINT_NAME], points=[point])), stamp)
                values = [float(i + 1) if label == "iteration" else float(k)
                          if label == "sample" else float(s[signal_of[label]][i, k])
                          for label in labels]
                writer.write_channel(channel[api.CONTROLLER_STATE.name],
                                     _joint_state(stamp, labels, values), stamp)
            if i < len(summaries):
                writer.write_channel(channel[api.ITERATION_SUMMARY.name], diagnostic_array(
                    stamp, api.LEVEL_OK, "pm_ilc_controller", f"iteration {i + 1}",
                    summaries[i]), stamp)
    return folder
