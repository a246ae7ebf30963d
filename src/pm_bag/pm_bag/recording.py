"""The recorder's per-message path, without rclpy: one write callback per recorded topic.

:class:`Recording` holds the bag writer and the trial clock
(:mod:`pm_bag.trial_clock`) and builds, once per topic at start-up, the callback
that a raw subscription calls with each message's CDR bytes: it takes the log
time on the trial's time base, the publish time on the system clock, and
writes.  Everything a callback needs is bound when it is built (the writer's
``write_channel``, the channel id, ``time.time_ns``, the clock's
``on_sample``), so a message costs one Python call into the writer and no
attribute or dict lookups beyond the clock's time (``bench/bag_writer.py``
measures it).  What each topic's callback does:

* ``joint_states`` (the clock's source): log time = ``TrialClock.on_sample`` of
  its header stamp (the sample time in lockstep, the wall clock in realtime);
* any other topic in lockstep: log time = the clock's ``now_ns`` (the newest
  sample time);
* any other topic in realtime: log time = publish time = one ``time.time_ns()``.

A write that fails with OSError (a full disk, a read-only folder) stops the
recording: :attr:`Recording.failed` says why, ``on_failure`` is called once, and
every later message is counted in :attr:`Recording.dropped` and not written.
"""

from __future__ import annotations

import time
from typing import Any, Callable

from pm_ros_common.cdr import read_stamp

from .trial_clock import TrialClock

__all__ = ["Recording", "describe_os_error"]


class Recording:
    """The bag writer, the trial clock and the per-topic write callbacks (module docstring).

    ``writer`` is a :class:`pm_bag.Rosbag2Writer` (anything with its
    ``write_channel``); ``on_failure(exc)`` is called with the first OSError a
    write raises (the node says it and shuts down).
    """

    def __init__(self, writer: Any, clock: TrialClock,
                 on_failure: Callable[[OSError], None] | None = None,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.writer = writer
        self.clock = clock
        self.failed = ""           # the write error that stopped the recording, if any
        self.dropped = 0           # messages received after it (and the one that failed)
        self._on_failure = on_failure
        self._wall_ns = wall_ns

    def callback(self, channel: int, clock_source: bool,
                 register: Callable[[], int] | None = None) -> Callable[[bytes], None]:
        """Return the callback that writes one topic's messages to ``channel``.

        ``clock_source``: the topic is ``joint_states``, whose stamps move the clock.
        With ``register``, ``channel`` is not known yet: ``register()`` returns it at
        the first message (the recorder registers a topic with what its publishers
        offer, which the graph knows once one has sent something).
        """
        if register is None:
            return self._for_channel(channel, clock_source)
        record: Callable[[bytes], None] | None = None

        def first(data: bytes) -> None:
            nonlocal record
            if record is None:
                if self.failed:
                    self.dropped += 1
                    return
                try:
                    record = self._for_channel(register(), clock_source)
                except OSError as exc:
                    self.fail(exc)
                    return
            record(data)
        return first

    def _for_channel(self, channel: int, clock_source: bool) -> Callable[[bytes], None]:
        write = self.writer.write_channel
        now = self._wall_ns
        clock = self.clock
        if clock_source:
            on_sample = clock.on_sample

            def record(data: bytes) -> None:
                if self.failed:
                    self.dropped += 1
                    return
                try:
                    write(channel, data, on_sample(read_stamp(data)), now())
                except OSError as exc:
                    self.fail(exc)
        elif clock.sample_time:
            def record(data: bytes) -> None:
                if self.failed:
                    self.dropped += 1
                    return
                try:
                    write(channel, data, clock.now_ns, now())
                except OSError as exc:
                    self.fail(exc)
        else:
            def record(data: bytes) -> None:
                if self.failed:
                    self.dropped += 1
                    return
                wall = now()
                try:
                    write(channel, data, wall, wall)
                except OSError as exc:
                    self.fail(exc)
        return record

    def fail(self, exc: OSError) -> None:
        """Stop the recording at the first failed write; count the message as dropped."""
        self.dropped += 1
        if self.failed:
            return
        self.failed = describe_os_error(exc, getattr(self.writer, "path", "?"))
        if self._on_failure is not None:
            self._on_failure(exc)


def describe_os_error(exc: OSError, path: Any = "?") -> str:
    """Return "<file>: <error>" (the errno's words, no traceback); ``path`` if exc has none."""
    return f"{exc.filename if exc.filename is not None else path}: {exc.strerror or exc}"
