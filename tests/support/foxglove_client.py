"""A minimal Foxglove WebSocket protocol client, for tests and bench.

The protocol of ``foxglove.websocket.v1``, which foxglove-sdk serves under the name
``foxglove.sdk.v1`` (the same messages; the SDK's server refuses a handshake that
offers only the old name with HTTP 400): the client offers both and records which
the server chose (:attr:`Session.subprotocol`).

Speaks the protocol from its spec, not through foxglove-sdk: ``serverInfo`` and
``advertise`` (JSON text frames), ``subscribe`` (JSON), and the binary
``messageData`` frames (opcode 0x01, uint32 subscription id, uint64 receive time,
payload).  :func:`collect` runs in a thread of its own (asyncio inside).
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
from dataclasses import dataclass, field
from typing import Any

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@dataclass
class Session:
    """What one client saw: the server's info, its channels, and the data per channel topic."""

    subprotocol: str = ""
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)   # topic -> advertisement
    messages: dict[str, list[bytes]] = field(default_factory=dict)      # topic -> payloads
    subscribed: threading.Event = field(default_factory=threading.Event)
    closed: threading.Event = field(default_factory=threading.Event)
    error: str = ""


async def _run(url: str, topics: set[str] | None, wait_for: set[str], session: Session,
               stop: threading.Event) -> None:
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL, LEGACY_SUBPROTOCOL],
                                  max_size=None) as ws:
        session.subprotocol = str(ws.subprotocol)
        by_subscription: dict[int, str] = {}
        next_id = 1
        while not stop.is_set():
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.2)
            except asyncio.TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break
            if isinstance(frame, bytes):
                opcode, subscription, _receive_ns = _HEADER.unpack_from(frame)
                if opcode == MESSAGE_DATA and subscription in by_subscription:
                    session.messages[by_subscription[subscription]].append(
                        frame[_HEADER.size:])
                continue
            msg = json.loads(frame)
            if msg.get("op") == "serverInfo":
                session.server_info = msg
            elif msg.get("op") == "advertise":
                new = []
                for channel in msg["channels"]:
                    session.channels[channel["topic"]] = channel
                    if topics is None or channel["topic"] in topics:
                        by_subscription[next_id] = channel["topic"]
                        session.messages.setdefault(channel["topic"], [])
                        new.append({"id": next_id, "channelId": channel["id"]})
                        next_id += 1
                if new:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                if wait_for <= set(session.channels):
                    session.subscribed.set()


def collect(url: str, topics: set[str] | None, wait_for: set[str]
            ) -> tuple[Session, threading.Event, threading.Thread]:
    """Connect and subscribe in a thread; returns (session, stop event, thread).

    ``topics``: the channels to subscribe (None: all); ``session.subscribed`` is set
    once every topic of ``wait_for`` was advertised; the thread ends when ``stop`` is
    set or the server closes the connection (``session.closed``).
    """
    session, stop = Session(), threading.Event()

    def main() -> None:
        try:
            asyncio.run(_run(url, topics, wait_for, session, stop))
        except Exception as exc:  # noqa: BLE001 -- reported to the test
            session.error = f"{type(exc).__name__}: {exc}"
        finally:
            session.closed.set()

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    return session, stop, thread
