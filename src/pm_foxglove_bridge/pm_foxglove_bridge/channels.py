"""What the bridge serves: one Foxglove channel per contract topic, and two derived ones.

Pure (no rclpy, no foxglove): the plan of channels the bridge node opens, so the
layout and its tests read the same names.

* Each topic of :data:`pm_description.interface.TOPICS` (``/clock`` only on request)
  becomes a channel named by its namespace-relative contract name with a leading
  ``/`` (``/controller_state``, ``/pm_sim/true_joint_states``): the bridge serves one
  trial, its own namespace, so a layout works for every trial.  Messages go out as
  the CDR bytes that came over DDS (``message_encoding`` ``cdr``); the schema is the
  type's ``ros2msg`` text with its dependencies, as rosbag2 stores it in MCAP
  (:func:`pm_bag.schema.message_definition`), which is what Foxglove reads for ROS 2.
* The topics at the sample rate (:data:`SAMPLE_RATE_TOPICS`: the loop's, the true
  state, ``/clock``; 1 kHz) are decimated for display: every ``decimation``-th message
  goes out.  The others (latched, 1 Hz, per iteration) keep every message.
* ``/pm_ilc/rms_e1`` (JSON): ``{iteration, rms_e1, log10_rms_e1}`` per finished
  iteration, from ``iteration_summary`` (a DiagnosticArray of key/values, which a plot
  cannot index by key).  Foxglove's plot has no log axis: ``log10_rms_e1`` is the
  log-scale series.
* ``/pm_ilc/rms_e1_history`` (JSON): the same three as arrays over every iteration
  so far, after each finished one (:class:`RmsHistory`).  The server keeps no
  message for a client that connects later, so the layout plots the latest history
  (x: iteration, y: log10 RMS e1): a Foxglove opened mid-trial still shows the
  iterations before it.
* ``/pm_ilc/limits`` (JSON): the trial's barriers and constraints ``kb1, kb2, ks1,
  ks2`` and their negatives, sent with every ``controller_state`` that goes out, so a
  plot draws them as lines beside e1, gamma2, x1 and x2.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from pm_bag.schema import message_definition
from pm_description import interface as api

__all__ = ["BridgedTopic", "bridged_topics", "channel_name", "RMS_E1_CHANNEL",
           "LIMITS_CHANNEL", "RMS_E1_SCHEMA", "LIMITS_SCHEMA", "limits_message",
           "rms_e1_messages", "DEFAULT_DECIMATION", "check_decimation", "derived_channels",
           "SAMPLE_RATE_TOPICS", "RMS_HISTORY_CHANNEL", "RMS_HISTORY_SCHEMA", "RmsHistory"]

#: the display decimation of the 1 kHz topics by default: 100 Hz in Foxglove
DEFAULT_DECIMATION = 10
RMS_E1_CHANNEL = "/pm_ilc/rms_e1"
LIMITS_CHANNEL = "/pm_ilc/limits"
RMS_HISTORY_CHANNEL = "/pm_ilc/rms_e1_history"
#: the topics with one message per sample (1 kHz): the ones decimated
SAMPLE_RATE_TOPICS: tuple[api.TopicSpec, ...] = (*api.LOOP_TOPICS, api.TRUE_STATE, api.CLOCK)
RMS_E1_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "pm_ilc/RmsE1",
    "properties": {
        "iteration": {"type": "integer", "description": "learning iteration (1-based)"},
        "rms_e1": {"type": "number", "description": "RMS of e1 over the iteration [m]"},
        "log10_rms_e1": {"type": "number", "description": "log10 of rms_e1 [log10 m]"},
    },
}
RMS_HISTORY_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "pm_ilc/RmsE1History",
    "properties": {
        name: {"type": "array", "items": {"type": spec["type"]},
               "description": f"per iteration so far, in order: {spec['description']}"}
        for name, spec in RMS_E1_SCHEMA["properties"].items()},
}
_LIMIT_KEYS = ("kb1", "kb2", "ks1", "ks2")
LIMITS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "pm_ilc/Limits",
    "properties": {f"{sign}{key}": {"type": "number"} for key in _LIMIT_KEYS
                   for sign in ("", "minus_")},
}


@dataclass(frozen=True)
class BridgedTopic:
    """One contract topic as the bridge serves it."""

    spec: api.TopicSpec
    channel: str            # the Foxglove channel's topic: "/" + the contract name
    schema_name: str        # "sensor_msgs/msg/JointState"
    schema_text: str        # ros2msg, dependencies after "MSG: pkg/Type" lines
    keep_every: int         # 1: every message; N: every N-th


def channel_name(spec: api.TopicSpec) -> str:
    """Return the Foxglove channel of a contract topic: its contract name from ``/``."""
    return spec.name if spec.name.startswith("/") else "/" + spec.name


def check_decimation(decimation: int) -> int:
    """Return ``decimation`` if it is an integer >= 1, else raise ValueError naming it."""
    if isinstance(decimation, bool) or not isinstance(decimation, int) or decimation < 1:
        raise ValueError(f"decimation = {decimation!r} must be an integer >= 1 (1 = every "
                         "message of the 1 kHz topics)")
    return decimation


def bridged_topics(decimation: int = DEFAULT_DECIMATION, clock: bool = False
                   ) -> list[BridgedTopic]:
    """Return every contract topic the bridge serves, with its schema and decimation."""
    check_decimation(decimation)
    out = []
    for spec in api.TOPICS:
        if spec is api.CLOCK and not clock:
            continue
        encoding, text = message_definition(spec.type_name)
        if encoding != "ros2msg":
            raise ValueError(f"{spec.type_name} has no .msg definition (found {encoding})")
        out.append(BridgedTopic(spec, channel_name(spec), spec.type_name, text,
                                decimation if spec in SAMPLE_RATE_TOPICS else 1))
    return out


def derived_channels() -> dict[str, dict[str, Any]]:
    """Return the derived JSON channels: name -> JSON schema."""
    return {RMS_E1_CHANNEL: RMS_E1_SCHEMA, RMS_HISTORY_CHANNEL: RMS_HISTORY_SCHEMA,
            LIMITS_CHANNEL: LIMITS_SCHEMA}


def limits_message(kb1: float, kb2: float, ks1: float, ks2: float) -> bytes:
    """Return the JSON of ``/pm_ilc/limits`` (made once: the same bytes go out every time)."""
    values = dict(zip(_LIMIT_KEYS, (kb1, kb2, ks1, ks2)))
    for key, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{key} = {value!r} must be a finite value > 0")
    return json.dumps({**values, **{f"minus_{k}": -v for k, v in values.items()}},
                      sort_keys=True).encode()


def rms_e1_messages(rows: Iterable[Mapping[str, float]]) -> list[bytes]:
    """Return the ``/pm_ilc/rms_e1`` JSON of each summary row with a finite, positive RMS.

    ``rows`` as :func:`pm_ilc_controller.metrics.summary_rows` yields them; a row
    without ``rms_e1``, or with one that has no logarithm (0, negative, NaN), is left
    out: the topic is open to any publisher.
    """
    out = []
    for row in rows:
        rms = row.get("rms_e1", math.nan)
        iteration = row.get("iteration", math.nan)
        if not (math.isfinite(rms) and rms > 0 and math.isfinite(iteration)):
            continue
        out.append(json.dumps({"iteration": int(iteration), "rms_e1": rms,
                               "log10_rms_e1": math.log10(rms)}).encode())
    return out


class RmsHistory:
    """RMS e1 of every finished iteration so far: the ``/pm_ilc/rms_e1_history`` JSON.

    Fed the ``/pm_ilc/rms_e1`` messages of each ``iteration_summary``; an iteration
    seen again (a latched summary received twice) replaces its value.  Once per
    iteration, never per sample.
    """

    def __init__(self) -> None:
        self._by_iteration: dict[int, tuple[float, float]] = {}

    def add(self, messages: Iterable[bytes]) -> bytes | None:
        """Take one summary's rms_e1 messages; return the history's JSON (None: nothing new)."""
        changed = False
        for payload in messages:
            row = json.loads(payload)
            self._by_iteration[row["iteration"]] = (row["rms_e1"], row["log10_rms_e1"])
            changed = True
        if not changed:
            return None
        order = sorted(self._by_iteration)
        return json.dumps({"iteration": order,
                           "rms_e1": [self._by_iteration[i][0] for i in order],
                           "log10_rms_e1": [self._by_iteration[i][1] for i in order]}).encode()
