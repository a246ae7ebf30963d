"""Opt-in SCHED_FIFO for the loop's processes (pure: no rclpy).

Used by every node (through :func:`pm_ros_common.node_runner.run_node`) and by
the board emulator, which runs the rig's clock.
"""

from __future__ import annotations

import os
from typing import Any, Callable, ContextManager

from pm_description.scenario import ScenarioError

__all__ = ["PRIORITY_ENV", "apply_realtime_priority", "serialized", "set_thread_timer_slack"]

PRIORITY_ENV = "PM_ILC_RT_PRIORITY"


def apply_realtime_priority() -> str | None:
    """Put this process's threads under SCHED_FIFO N when ``$PM_ILC_RT_PRIORITY`` = N (1..99).

    Opt-in (unset or 0: the normal scheduler).  Applied to the calling thread
    before ``rclpy.init``, so every thread rclpy and the RMW create afterwards
    (DDS receive threads, the executor, a node's own loop thread) inherits it.
    The loop's nodes then preempt everything else on a shared machine, which
    is what a 1 kHz loop needs (docs/performance.md measures both); each uses a
    fraction of a core and sleeps between samples, and the kernel's RT
    throttling keeps a share for the rest.  Needs CAP_SYS_NICE or an rtprio
    limit; without it a warning is returned and scheduling stays normal.
    Returns a line to log, or None when not requested; a value that is not an
    integer in 1..99 raises :class:`~pm_description.scenario.ScenarioError`.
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


def set_thread_timer_slack(ns: int = 1_000) -> bool:
    """Set PR_SET_TIMERSLACK for the calling thread (Linux); return False where unavailable.

    The default 1 us: a realtime loop that sleeps up to each deadline (rather
    than spinning on sleep(0), which keeps retaking the GIL from the command
    callback; docs/performance.md) wakes that close to it.
    """
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0  # 29 = PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def serialized(lock: ContextManager[Any]) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Return a wrapper that runs a callback holding ``lock`` (and returns its result).

    A node whose callbacks share state with another thread (a composed host's
    loop thread, :mod:`pm_bringup.loop_host`) registers them wrapped, so each
    runs whole before or after that thread's call; the wrapper is built once,
    at registration.
    """
    def wrap(callback: Callable[..., Any]) -> Callable[..., Any]:
        def locked(*args: Any) -> Any:
            with lock:
                return callback(*args)
        return locked
    return wrap
