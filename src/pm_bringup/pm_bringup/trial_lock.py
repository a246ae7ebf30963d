"""One running trial per namespace and ROS domain on this machine (pure: no rclpy).

Before it starts its nodes, ``pm_bringup`` listens on DDS for nodes already in its
trial's namespace; on a loaded machine discovery can take seconds to name them, and
a second trial of the same name would start beside the first.  On this machine the
kernel says it at once: each bring-up holds an abstract-namespace Unix socket named
after the domain and the namespace (:class:`TrialLock`).  The kernel releases it when
the process ends, SIGKILL included, and it is scoped to the network namespace, as
DDS discovery is under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``.  Trials on other
machines of the domain are still found by discovery only.  Where abstract sockets do
not exist (not Linux) the lock is never held and discovery is the only check.
"""

from __future__ import annotations

import errno
import socket
import struct

__all__ = ["TrialLock"]

_PEER_CREDENTIALS = struct.Struct("3i")   # struct ucred: pid, uid, gid


class TrialLock:
    """The lock of one trial: ``acquire`` it before the nodes start, ``release`` it after."""

    def __init__(self, domain: str, namespace: str) -> None:
        self.address = f"\0pm_ilc.trial:{domain}:{namespace}"
        self._socket: socket.socket | None = None

    def acquire(self) -> int | None:
        """Hold the lock and return None, or return who holds it: a PID (0 if unknown).

        The socket is not inherited by the nodes (PEP 446), so only this process holds it.
        """
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(self.address)
            sock.listen(16)
        except OSError as exc:
            sock.close()
            if exc.errno == errno.EADDRINUSE:
                return self._holder()
            return None            # no abstract sockets here: discovery decides alone
        self._socket = sock
        return None

    def _holder(self) -> int:
        """Return the PID of the process listening on the lock (its credentials at listen())."""
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(self.address)
            pid, _uid, _gid = _PEER_CREDENTIALS.unpack(probe.getsockopt(
                socket.SOL_SOCKET, socket.SO_PEERCRED, _PEER_CREDENTIALS.size))
            return pid
        except OSError:
            return 0
        finally:
            probe.close()

    def release(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
