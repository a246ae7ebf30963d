"""The composed loop host's in-process hand-off of each state (pure: no rclpy).

:mod:`pm_bringup.loop_host` runs the plant, the reference and the controller in
one process; :class:`InProcessLink` takes each ``joint_states`` sample's bytes
from the plant and gives them to the reference node's state handler, then to
the controller's ``take_state`` -- what DDS did between separate processes.
"""

from __future__ import annotations

from typing import Any, Callable

__all__ = ["InProcessLink"]


class InProcessLink:
    """Hand each state's bytes on: to the reference, then to the controller.

    Lockstep (``realtime`` False): as a task of the executor (``create_task``),
    so the chain state -> command -> next state does not recurse and every
    other callback has its turn between two samples.

    Realtime: at once, on the caller's thread (the plant's loop thread),
    holding ``serial`` (the controller's lock, which every other callback of it
    holds), so the command is there well before the next tick.  While a
    callback holds the lock the sample goes to the executor instead, and is
    dropped there if a newer one was handed on at once meanwhile (as a keep-last-1
    subscription drops it: the plant counts the missing answer).  The first
    sample waits for the lock: it is the take-over.

    :meth:`bind` gives it the executor once the nodes are built (no state is
    handed on before the executor spins).  Nothing is allocated per sample but
    the task of a deferred one.
    """

    def __init__(self, take_reference_state: Callable[[bytes], None],
                 take_state: Callable[[bytes], None], serial: Any, realtime: bool) -> None:
        self._take_reference_state = take_reference_state
        self._take_state = take_state
        self._serial = serial
        self._create_task: Callable[..., Any] | None = None
        self.handed = 0         # states handed on so far
        self.taken = 0          # the newest of them given to the nodes (realtime)
        self.deferred = 0       # realtime: handed to the executor (the lock was held)
        self.superseded = 0     # ... and dropped there (a newer one came first)
        self.state_out: Callable[[bytes], None] = (self._now_or_later if realtime
                                                   else self._later)

    def bind(self, executor: Any) -> Any:
        """Hand states on through ``executor`` (which is returned)."""
        self._create_task = executor.create_task
        return executor

    def _deliver(self, data: bytes) -> None:
        self._take_reference_state(data)
        self._take_state(data)

    def _later(self, data: bytes) -> None:
        self.handed += 1
        self._create_task(self._deliver, data)

    def _now_or_later(self, data: bytes) -> None:
        self.handed = handed = self.handed + 1
        serial = self._serial
        if serial.acquire(blocking=handed == 1):
            try:
                self.taken = handed
                self._deliver(data)
            finally:
                serial.release()
        else:
            self.deferred += 1
            self._create_task(self._deliver_unless_superseded, data, handed)

    def _deliver_unless_superseded(self, data: bytes, handed: int) -> None:
        with self._serial:
            if handed > self.taken:
                self.taken = handed
                self._deliver(data)
            else:
                self.superseded += 1
