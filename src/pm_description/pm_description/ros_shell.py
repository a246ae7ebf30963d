"""rclpy adapters for the interface contract and the scenario schema.

The one module of pm_description that imports rclpy: nodes use it to turn
:mod:`.interface` QoS specs into profiles, to declare every scenario
parameter with a descriptor (so ``--ros-args --params-file`` works and
``ros2 param describe`` explains each), and to run with the Jazzy ``main``
pattern of ros2/demos.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Any, Callable, Sequence

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, \
    ReliabilityPolicy

from .interface import NANOSECONDS_PER_SECOND, QosSpec, ServiceSpec, TopicSpec
from .scenario import SCHEMA, ParamSpec, Scenario, ScenarioError, _check_value, specs_for

__all__ = ["qos_profile", "declare_scenario", "stamp_ns", "set_stamp", "run_node",
           "declare_extra", "msg_type", "srv_type", "with_liveliness", "serialize_exact"]

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE,
               "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}
_HISTORY = {"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}
_PARAM_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "integer": ParameterType.PARAMETER_INTEGER,
                "double": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING,
                "double_array": ParameterType.PARAMETER_DOUBLE_ARRAY}


def qos_profile(spec: QosSpec | TopicSpec) -> QoSProfile:
    """The rclpy profile of a contract QoS spec (or of a topic's)."""
    q = spec.qos if isinstance(spec, TopicSpec) else spec
    return QoSProfile(reliability=_RELIABILITY[q.reliability], durability=_DURABILITY[q.durability],
                      history=_HISTORY[q.history], depth=q.depth)


def serialize_exact(msg: Any) -> bytes:
    """``msg`` as CDR bytes of exactly its length (for :class:`pm_description.cdr.CdrTemplate`).

    rclpy 7.1's ``serialize_message`` can return its buffer with stale bytes after the
    message (a JointState with empty trailing arrays: 8 of them); published raw, they
    would go on the wire, and strict readers (rosbags) refuse the message.  The exact
    length is the shortest prefix rclpy deserializes.
    """
    from rclpy.serialization import deserialize_message, serialize_message

    data = serialize_message(msg)
    kind = type(msg)
    cut = len(data)
    while cut > 4:
        try:
            deserialize_message(data[:cut - 1], kind)
        except Exception:  # noqa: BLE001 - rclpy raises RMWError (too short)
            break
        cut -= 1
    return data[:cut]


def with_liveliness(profile: QoSProfile, lease_s: float) -> QoSProfile:
    """``profile`` with automatic liveliness and a lease of ``lease_s``: a publisher offers
    it, a reader that asks for a lease at least as long learns of the writer's death
    within the writer's lease.  Other readers ask for none (infinite) and match any."""
    profile.liveliness = LivelinessPolicy.AUTOMATIC
    profile.liveliness_lease_duration = Duration(nanoseconds=int(round(lease_s * 1e9)))
    return profile


def msg_type(spec: TopicSpec) -> Any:
    """The Python message class of a topic, imported from its rosidl name."""
    package, _, name = spec.type_name.split("/")
    module = __import__(f"{package}.msg", fromlist=[name])
    return getattr(module, name)


def srv_type(spec: ServiceSpec) -> Any:
    """The Python service class of a contract service, imported from its rosidl name."""
    package, _, name = spec.type_name.split("/")
    module = __import__(f"{package}.srv", fromlist=[name])
    return getattr(module, name)


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    unit = f" [{spec.unit}]" if spec.unit else ""
    choices = f" (one of: {', '.join(spec.choices)})" if spec.choices else ""
    return ParameterDescriptor(name=spec.name, type=_PARAM_TYPES[spec.type_name],
                               description=f"{spec.description}{unit}{choices}",
                               read_only=False)


def declare_scenario(node: Node, node_name: str) -> Scenario:
    """Declare the shared and ``node_name`` scenario parameters; return the scenario.

    Parameters of other sections keep their defaults in the returned scenario
    (a node only knows its own).  A value that breaks the schema raises
    :class:`ScenarioError` naming it.
    """
    values = {(s.section, s.name): s.default for s in SCHEMA}
    for spec in specs_for(node_name):
        value = node.declare_parameter(spec.name, spec.default, _descriptor(spec)).value
        if spec.type_name == "double_array":
            value = [float(v) for v in value]
        values[(spec.section, spec.name)] = _check_value(spec, value, f"{node_name}: ")
    return Scenario(values)


def declare_extra(node: Node, name: str, default: Any, description: str) -> Any:
    """Declare a node's own (non-scenario) parameter with a descriptor; return its value."""
    spec = ParamSpec("", name, default, "", description)
    return node.declare_parameter(name, default, _descriptor(spec)).value


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (or Duration) -> integer nanoseconds."""
    return stamp.sec * NANOSECONDS_PER_SECOND + stamp.nanosec


def set_stamp(stamp: Any, ns: int) -> None:
    """Write integer nanoseconds into a Time/Duration in place (floor division: nanosec >= 0)."""
    sec, nanosec = divmod(ns, NANOSECONDS_PER_SECOND)
    stamp.sec = sec
    stamp.nanosec = nanosec


def _ignore_signal(_signum: int, _frame: Any) -> None:
    """Python-level no-op: rclpy's own handler (chained before it) shuts down."""


EXECUTOR_ENV = "PM_ILC_EXECUTOR"


def default_executor() -> Any:
    """The executor named by ``$PM_ILC_EXECUTOR``: ``events`` (default) or ``single``.

    rclpy 7.1's ``rclpy.experimental.EventsExecutor`` dispatches callbacks from
    C++ without rebuilding a wait set per callback: a lockstep trial ran about
    3x faster with it than with ``SingleThreadedExecutor`` (compare
    ``PM_ILC_EXECUTOR=single pm_bringup --no-record ...`` against the default);
    ``single`` is the standard one, for comparison or if the experimental one
    misbehaves.
    """
    choice = os.environ.get(EXECUTOR_ENV, "events")
    if choice == "single":
        return SingleThreadedExecutor()
    if choice != "events":
        raise ScenarioError(f"{EXECUTOR_ENV} = {choice!r} must be 'events' or 'single'")
    from rclpy.experimental import EventsExecutor
    return EventsExecutor()


PRIORITY_ENV = "PM_ILC_RT_PRIORITY"


def apply_realtime_priority() -> str | None:
    """``$PM_ILC_RT_PRIORITY`` = N (1..99): this process's threads under SCHED_FIFO N.

    Opt-in (unset or 0: the normal scheduler).  Applied to the calling thread
    before ``rclpy.init``, so every thread rclpy and the RMW create afterwards
    (DDS receive threads, the executor, a node's own loop thread) inherits it.
    The loop's nodes then preempt everything else on a shared machine, which
    is what a 1 kHz loop needs (docs/performance.md measures both); each uses a
    fraction of a core and sleeps between samples, and the kernel's RT
    throttling keeps a share for the rest.  Needs CAP_SYS_NICE or an rtprio
    limit; without it a warning is returned and scheduling stays normal.
    Returns a line to log, or None when not requested.
    """
    text = os.environ.get(PRIORITY_ENV, "").strip()
    if text in ("", "0"):
        return None
    try:
        priority = int(text)
        if not 1 <= priority <= 99:
            raise ValueError
    except ValueError:
        raise ScenarioError(f"{PRIORITY_ENV} = {text!r} must be an integer in 1..99 "
                            "(or 0/unset for normal scheduling)") from None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"{PRIORITY_ENV}={priority}: SCHED_FIFO refused ({exc}); normal scheduling"
    return f"{PRIORITY_ENV}={priority}: running under SCHED_FIFO priority {priority}"


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None,
             executor_factory: Callable[[], Any] = default_executor) -> int:
    """Jazzy ``main``: init, spin, and always destroy the node and shut down.

    SIGINT and SIGTERM: rclpy's handler shuts the context down, the spin ends
    with ExternalShutdownException, and ``node.close()`` (if the node has one)
    and ``destroy_node()`` run.  The Python-level handlers are replaced by
    no-ops before ``rclpy.init`` (rclpy chains to them), so no
    KeyboardInterrupt can land in the middle of a callback -- half a bag
    write, half a buffer update.  KeyboardInterrupt is still caught, as in
    the ros2/demos ``main``; after a signal rclpy 7.1 may raise RCLError out
    of spin once the context is invalid, which is treated the same.  A
    :class:`ScenarioError` (a refused scenario or parameter) is printed and
    gives exit code 2.
    """
    signal.signal(signal.SIGINT, _ignore_signal)
    signal.signal(signal.SIGTERM, _ignore_signal)
    try:
        priority_note = apply_realtime_priority()
    except ScenarioError as exc:
        print(f"[FATAL] {exc}", file=sys.stderr, flush=True)
        return 2
    if priority_note:
        print(f"[run_node] {priority_note}", file=sys.stderr, flush=True)
    rclpy.init(args=list(args) if args is not None else sys.argv)
    node: Node | None = None
    code = 0
    try:
        node = factory()
        executor = executor_factory()
        executor.add_node(node)
        context = node.context
        try:
            # A spin_once loop, not spin(): in rclpy 7.1, EventsExecutor.spin() fires no
            # timers and does not return after shutdown (measured); spin_once does both.
            while context.ok():
                executor.spin_once(timeout_sec=0.1)
        finally:
            executor.shutdown(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ScenarioError as exc:
        print(f"[FATAL] {exc}", file=sys.stderr, flush=True)
        code = 2
    except rclpy._rclpy_pybind11.RCLError:  # context invalidated by a signal during spin
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
