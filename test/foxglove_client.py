"""A minimal Foxglove WebSocket protocol client (not the server's own
library): the ``websockets`` package and the protocol's documented frames.

Text frames are JSON (``serverInfo``, ``advertise``, ...); a client
subscribes with ``{"op": "subscribe", "subscriptions": [{"id", "channelId"}]}``
and receives binary *message data* frames: opcode ``0x01``, the
subscription id (uint32 LE), the log time (uint64 LE, ns) and the
message payload (here CDR).
"""

from __future__ import annotations

import contextlib
import json
import struct
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

#: The server offers foxglove.sdk.v1; the reference client offers
#: foxglove.websocket.v1: offer both, as a client must.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


def connect_retrying(stack: contextlib.ExitStack, url: str, timeout_s: float):
    """Connect (retrying until the server is up), closed with ``stack``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return stack.enter_context(connect(
                url, subprotocols=SUBPROTOCOLS, open_timeout=2.0,
                max_size=None))
        except (OSError, TimeoutError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def collect(url: str, topics: list[str], want: int, timeout_s: float):
    """Connect, subscribe to ``topics`` once advertised, and collect up to
    ``want`` messages of each; returns ``(server_info, channels by topic,
    {topic: [(log_time_ns, payload bytes)]}, subprotocol)``."""
    with contextlib.ExitStack() as stack:
        return _session(connect_retrying(stack, url, timeout_s), topics,
                        want, timeout_s)


def _session(ws, topics, want, timeout_s):
    info, channels, subs = None, {}, {}
    got: dict[str, list] = {t: [] for t in topics}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(
            len(v) < want for v in got.values()):
        try:
            frame = ws.recv(timeout=0.5)
        except TimeoutError:
            continue
        except ConnectionClosed:
            break
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == "serverInfo":
                info = msg
            elif msg.get("op") == "advertise":
                new = []
                for ch in msg["channels"]:
                    channels[ch["topic"]] = ch
                    if ch["topic"] in topics and ch["topic"] not in \
                            subs.values():
                        sid = len(subs) + 1
                        subs[sid] = ch["topic"]
                        new.append({"id": sid, "channelId": ch["id"]})
                if new:
                    ws.send(json.dumps({"op": "subscribe",
                                        "subscriptions": new}))
            continue
        if frame[0] != MESSAGE_DATA:
            continue
        sid, log_time = struct.unpack_from("<IQ", frame, 1)
        topic = subs.get(sid)
        if topic is not None and len(got[topic]) < want:
            got[topic].append((log_time, bytes(frame[13:])))
    return info, channels, got, ws.subprotocol
