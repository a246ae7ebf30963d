"""The executor choice and the Jazzy ``main`` every pm-ilc node runs with."""

from __future__ import annotations

import os
import signal
import sys
from typing import Any, Callable, Sequence

import rclpy
from pm_description.scenario import ScenarioError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from .realtime import apply_realtime_priority

__all__ = ["EXECUTOR_ENV", "TEARDOWN_GRACE_S", "default_executor", "run_node", "run_nodes"]

EXECUTOR_ENV = "PM_ILC_EXECUTOR"
#: once a node stops spinning, how long its teardown (close, destroy_node, DDS) may take
#: before the kernel ends it (SIGALRM's default action: works even when a C call spins,
#: as Fast DDS's participant teardown once did for ten minutes under SCHED_FIFO)
TEARDOWN_GRACE_S = 10


def _ignore_signal(_signum: int, _frame: Any) -> None:
    """Do nothing at Python level: rclpy's own handler (chained before it) shuts down."""


def default_executor() -> Any:
    """Return the executor named by ``$PM_ILC_EXECUTOR``: ``events`` (default) or ``single``.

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


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None,
             executor_factory: Callable[[], Any] = default_executor) -> int:
    """Run one node (:func:`run_nodes`); return the exit code."""
    return run_nodes(lambda nodes: nodes.append(factory()), args, executor_factory)


def run_nodes(build: Callable[[list[Node]], None], args: Sequence[str] | None = None,
              executor_factory: Callable[[], Any] = default_executor) -> int:
    """Run nodes as the Jazzy ``main`` does: init, spin, always destroy the nodes and shut down.

    ``build`` appends the nodes it creates to the list it is given, one at a time,
    so those made before a refusal are torn down too; all spin on one executor
    (a composed host: :mod:`pm_bringup.loop_host`) and are closed and destroyed in
    reverse order.

    SIGINT and SIGTERM: rclpy's handler shuts the context down, the spin ends
    with ExternalShutdownException, and ``node.close()`` (if the node has one)
    and ``destroy_node()`` run.  The Python-level handlers are replaced by
    no-ops before ``rclpy.init`` (rclpy chains to them), so no
    KeyboardInterrupt can land in the middle of a callback -- half a bag
    write, half a buffer update.  KeyboardInterrupt is still caught, as in
    the ros2/demos ``main``; after a signal rclpy 7.1 may raise its RCLError
    (a RuntimeError) out of spin once the context is invalid, which is
    treated the same.  A :class:`~pm_description.scenario.ScenarioError` (a
    refused scenario or parameter) is printed and gives exit code 2.  The
    teardown has :data:`TEARDOWN_GRACE_S`: a node stuck in it is ended by
    SIGALRM, also when no bring-up is left to kill it.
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
    nodes: list[Node] = []
    code = 0
    try:
        build(nodes)
        executor = executor_factory()
        for node in nodes:
            executor.add_node(node)
        context = nodes[0].context
        try:
            # A spin_once loop, not spin(): in rclpy 7.1, EventsExecutor.spin() fires no
            # timers and does not return after shutdown (measured); spin_once does both.
            while context.ok():
                executor.spin_once(timeout_sec=0.1)
        finally:
            signal.alarm(TEARDOWN_GRACE_S)
            executor.shutdown(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ScenarioError as exc:
        print(f"[FATAL] {exc}", file=sys.stderr, flush=True)
        code = 2
    except RuntimeError:  # rclpy's RCLError: the context was invalidated by a signal during spin
        if rclpy.ok():
            raise
    finally:
        signal.alarm(TEARDOWN_GRACE_S)
        for node in reversed(nodes):
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()
        rclpy.try_shutdown()
        signal.alarm(0)     # torn down in time: a caller that goes on is not ended later
    return code
