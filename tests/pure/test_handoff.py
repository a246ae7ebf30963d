"""The composed host's in-process hand-off (pm_ros_common.handoff) and serialized callbacks.

No rclpy: a fake executor queues the tasks ``create_task`` is given, as rclpy's
EventsExecutor does, and runs them when told.
"""

from __future__ import annotations

import threading

from pm_ros_common.handoff import InProcessLink
from pm_ros_common.realtime import serialized


class FakeExecutor:
    """Queue tasks; :meth:`run` runs them in order (each may queue more)."""

    def __init__(self) -> None:
        self.tasks: list[tuple] = []

    def create_task(self, callback, *args):
        self.tasks.append((callback, args))

    def run(self) -> int:
        ran = 0
        while self.tasks:
            callback, args = self.tasks.pop(0)
            callback(*args)
            ran += 1
        return ran


def _link(realtime: bool, calls: list, lock=None):
    lock = lock if lock is not None else threading.RLock()
    link = InProcessLink(lambda d: calls.append(("reference", d)),
                         lambda d: calls.append(("controller", d)), lock, realtime)
    executor = FakeExecutor()
    assert link.bind(executor) is executor
    return link, executor, lock


def test_lockstep_hands_each_state_on_as_an_executor_task_reference_first():
    calls: list = []
    link, executor, _ = _link(False, calls)
    link.state_out(b"s0")
    assert calls == [], "lockstep must not call the nodes from inside the plant's publish"
    assert executor.run() == 1
    assert calls == [("reference", b"s0"), ("controller", b"s0")]


def test_a_lockstep_chain_of_states_does_not_recurse():
    """The controller's answer steps the plant, which hands on the next state: no nesting."""
    calls: list = []
    depth = [0, 0]
    link: InProcessLink

    def controller(data: bytes) -> None:
        depth[0] += 1
        depth[1] = max(depth[1], depth[0])
        calls.append(data)
        k = int(data)
        if k < 50:
            link.state_out(str(k + 1).encode())   # the plant's next sample
        depth[0] -= 1

    link = InProcessLink(lambda d: None, controller, threading.RLock(), False)
    executor = FakeExecutor()
    link.bind(executor)
    link.state_out(b"0")
    assert executor.run() == 51
    assert calls == [str(k).encode() for k in range(51)]
    assert depth[1] == 1


def test_realtime_hands_the_state_on_at_once_holding_the_lock():
    calls: list = []
    held: list[bool] = []
    lock = threading.RLock()
    link = InProcessLink(lambda d: calls.append(d),
                         lambda d: held.append(lock._is_owned()), lock, True)
    link.bind(FakeExecutor())
    link.state_out(b"s0")
    link.state_out(b"s1")
    assert calls == [b"s0", b"s1"] and held == [True, True]
    assert (link.handed, link.taken, link.deferred) == (2, 2, 0)


def _hold_in_other_thread(lock):
    """Hold ``lock`` in another thread until the returned event is set."""
    release, holding = threading.Event(), threading.Event()

    def hold():
        with lock:
            holding.set()
            release.wait(10)
    thread = threading.Thread(target=hold)
    thread.start()
    assert holding.wait(10)
    return release, thread


def test_realtime_defers_a_state_while_a_callback_holds_the_lock_and_drops_it_if_superseded():
    calls: list = []
    link, executor, lock = _link(True, calls)
    link.state_out(b"s0")                  # the take-over: taken at once
    release, thread = _hold_in_other_thread(lock)
    link.state_out(b"s1")                  # a controller callback runs: deferred
    link.state_out(b"s2")                  # ... and this one too
    release.set()
    thread.join()
    link.state_out(b"s3")                  # lock free again: at once
    assert [d for who, d in calls if who == "controller"] == [b"s0", b"s3"]
    executor.run()                         # s1, s2 came before s3: superseded, dropped
    assert [d for who, d in calls if who == "controller"] == [b"s0", b"s3"]
    assert (link.handed, link.taken, link.deferred, link.superseded) == (4, 4, 2, 2)


def test_realtime_delivers_a_deferred_state_in_order_when_nothing_newer_came():
    calls: list = []
    link, executor, lock = _link(True, calls)
    link.state_out(b"s0")
    release, thread = _hold_in_other_thread(lock)
    link.state_out(b"s1")
    link.state_out(b"s2")
    release.set()
    thread.join()
    executor.run()                         # s1 then s2: s1 is older than s2, both taken
    assert [d for who, d in calls if who == "controller"] == [b"s0", b"s1", b"s2"]
    assert link.superseded == 0


def test_the_first_realtime_state_waits_for_the_lock():
    calls: list = []
    link, executor, lock = _link(True, calls)
    release, thread = _hold_in_other_thread(lock)
    done = threading.Event()
    plant = threading.Thread(target=lambda: (link.state_out(b"s0"), done.set()))
    plant.start()
    assert not done.wait(0.05)             # blocked on the lock, not deferred
    assert executor.tasks == []
    release.set()
    plant.join(10)
    thread.join()
    assert calls == [("reference", b"s0"), ("controller", b"s0")]


def test_serialized_runs_the_callback_holding_the_lock_and_returns_its_result():
    lock = threading.RLock()
    locked = serialized(lock)

    def callback(a, b):
        assert lock._is_owned()
        return a + b
    wrapped = locked(callback)
    assert wrapped(2, 3) == 5
    assert not lock._is_owned()

    def fails():
        raise ValueError("x")
    try:
        locked(fails)()
    except ValueError:
        pass
    assert not lock._is_owned(), "the lock must be released when the callback raises"
