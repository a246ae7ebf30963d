r"""``pm_foxglove_bridge`` node: a trial's topics, live, over the Foxglove WebSocket protocol.

Subscribes to every contract topic (:data:`pm_description.interface.TOPICS`,
``/clock`` only with ``bridge.clock``) of its namespace with the contract QoS and
``raw=True`` -- it never deserializes a 1 kHz message and forwards whatever bytes
come -- and serves each on a Foxglove channel (:mod:`pm_foxglove_bridge.channels`:
the contract name from ``/``, ``cdr`` messages, ``ros2msg`` schemas) through
``foxglove-sdk``'s WebSocket server (``foxglove.websocket.v1``).  The 1 kHz topics
go out decimated (``decimation``: every N-th message, a countdown per topic, no
allocation per message); the others every message.  Two derived JSON channels:
``/pm_ilc/rms_e1`` per finished iteration (the only message the bridge decodes,
``iteration_summary``, once per iteration), ``/pm_ilc/rms_e1_history`` (every
iteration so far, after each) and ``/pm_ilc/limits`` (kb1, kb2, ks1, ks2
of ``scenario_file``, the same bytes with every ``controller_state`` that goes out).

It is its own process, on the normal scheduler: the loop (plant, controller,
reference) never waits for it; what it costs the loop is measured by
``bench/live_view.py`` (docs/live_view.md).  Parameters are read once, at start-up
(read-only after).

Start alone, beside a running trial (``pm_bringup --foxglove`` starts it itself)::

    python -m pm_foxglove_bridge.bridge_node --ros-args -r __ns:=/<trial> \
        -p scenario_file:=bags/<trial>/params.yaml -p port:=8765
"""

from __future__ import annotations

import sys
from typing import Any, Callable

import foxglove
from rclpy.node import Node

from pm_description import interface as api
from pm_description.scenario import ScenarioError, load_scenario
from pm_ilc_controller.metrics import summary_rows
from pm_ros_common.node_runner import run_node
from pm_ros_common.parameters import declare_extra, freeze_parameters
from pm_ros_common.qos import msg_type, qos_profile
from pm_ros_common.serialization import deserialize_or_none

from .channels import DEFAULT_DECIMATION, LIMITS_CHANNEL, RMS_E1_CHANNEL, \
    RMS_HISTORY_CHANNEL, BridgedTopic, RmsHistory, bridged_topics, check_decimation, \
    derived_channels, limits_message, rms_e1_messages

__all__ = ["FoxgloveBridgeNode", "main", "DEFAULT_PORT", "DEFAULT_HOST"]

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"


def _absolute(name: str, namespace: str) -> str:
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}" if namespace != "/" else f"/{name}"


class FoxgloveBridgeNode(Node):
    """Serves the contract topics of its namespace to Foxglove; see the module docstring."""

    def __init__(self) -> None:
        super().__init__("pm_foxglove_bridge")
        port = int(declare_extra(self, "port", DEFAULT_PORT,
                                 "WebSocket port of the Foxglove server (0: any free port, "
                                 "printed at start)"))
        host = str(declare_extra(self, "host", DEFAULT_HOST,
                                 "address the server binds to (127.0.0.1: this machine only)"))
        decimation = int(declare_extra(self, "decimation", DEFAULT_DECIMATION,
                                       "serve every N-th message of the 1 kHz topics (1: all)"))
        clock = bool(declare_extra(self, "bridge.clock", False, "also serve /clock (1 kHz)"))
        scenario_file = str(declare_extra(self, "scenario_file", "",
                                          "the trial's scenario YAML: kb1, kb2, ks1, ks2 for "
                                          "/pm_ilc/limits ('' = no limits channel)"))
        freeze_parameters(self)
        try:
            check_decimation(decimation)
        except ValueError as exc:
            raise ScenarioError(f"pm_foxglove_bridge: {exc}") from None
        if not 0 <= port <= 65535:
            raise ScenarioError(f"pm_foxglove_bridge: port = {port} must be in 0..65535")
        self.limits = _limits(scenario_file)
        namespace = self.get_namespace()
        self.foxglove_context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=f"pm_ilc {namespace}", host=host, port=port,
                                                context=self.foxglove_context)
        except Exception as exc:  # noqa: BLE001 -- the SDK raises its own error types
            raise ScenarioError(f"pm_foxglove_bridge cannot serve on {host}:{port}: {exc} "
                                "(another bridge on that port? choose -p port:=N)") from None
        self.topics = bridged_topics(decimation, clock)
        self.rejected_summaries = 0
        json_channels = {name: foxglove.Channel(name, schema=schema, message_encoding="json",
                                                context=self.foxglove_context)
                         for name, schema in derived_channels().items()}
        self._log_rms = json_channels[RMS_E1_CHANNEL].base.log
        self._log_history = json_channels[RMS_HISTORY_CHANNEL].base.log
        self._history = RmsHistory()
        self._log_limits = json_channels[LIMITS_CHANNEL].base.log
        self._summary_type = msg_type(api.ITERATION_SUMMARY)
        self._raw_subscriptions = []
        for topic in self.topics:
            channel = foxglove.Channel(
                topic.channel, message_encoding="cdr", context=self.foxglove_context,
                schema=foxglove.Schema(name=topic.schema_name, encoding="ros2msg",
                                       data=topic.schema_text.encode()),
                metadata={"ros_topic": _absolute(topic.spec.name, namespace)})
            self._raw_subscriptions.append(self.create_subscription(
                msg_type(topic.spec), topic.spec.name, self._forwarder(topic, channel),
                qos_profile(topic.spec), raw=True))
        print(f"[pm_foxglove_bridge] serving {len(self.topics)} topics of {namespace} on "
              f"ws://{host}:{self.server.port} (decimation {decimation} for the 1 kHz topics"
              + ("" if self.limits else "; no scenario_file: no /pm_ilc/limits") + ")",
              file=sys.stderr, flush=True)

    def _forwarder(self, topic: BridgedTopic, channel: Any) -> Callable[[bytes], None]:
        """Return the callback of one topic: log the bytes as they came, every N-th."""
        log = channel.base.log
        if topic.spec is api.ITERATION_SUMMARY:
            def forward_summary(data: bytes) -> None:
                log(data)
                self._summary(data)
            return forward_summary
        every = topic.keep_every
        limits, log_limits = self.limits, self._log_limits
        with_limits = topic.spec is api.CONTROLLER_STATE and limits is not None
        if every == 1 and not with_limits:
            return log
        countdown = 1     # the first message goes out

        def forward(data: bytes) -> None:
            nonlocal countdown
            countdown -= 1
            if countdown:
                return
            countdown = every
            log(data)
            if with_limits:
                log_limits(limits)
        return forward

    def _summary(self, data: bytes) -> None:
        """Publish /pm_ilc/rms_e1 for the iterations an iteration_summary carries."""
        msg = deserialize_or_none(data, self._summary_type)
        if msg is None:
            self.rejected_summaries += 1
            return
        rows = rms_e1_messages(summary_rows(msg.status))
        for payload in rows:
            self._log_rms(payload)
        history = self._history.add(rows)
        if history is not None:
            self._log_history(history)

    def close(self) -> None:
        """Stop the WebSocket server (clients see the connection close)."""
        self.server.stop()


def _limits(scenario_file: str) -> bytes | None:
    """Return the /pm_ilc/limits JSON of a scenario file, None without one."""
    if not scenario_file:
        return None
    try:
        scenario = load_scenario(scenario_file)
    except OSError as exc:
        raise ScenarioError(f"pm_foxglove_bridge: scenario_file {scenario_file!r}: "
                            f"{exc.strerror or exc}") from None
    settings = scenario.controller()
    return limits_message(float(settings.kb1), float(settings.kb2), scenario.position_limit,
                          scenario.velocity_limit)


def main(args: list[str] | None = None) -> None:
    """Run ``pm_foxglove_bridge``."""
    sys.exit(run_node(FoxgloveBridgeNode, args))


if __name__ == "__main__":
    main()
