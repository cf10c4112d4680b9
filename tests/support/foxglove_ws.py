"""A small, real Foxglove WebSocket client (protocol ``foxglove.websocket.v1``) for tests, and
protobuf decoding of Foxglove messages from the schema the producer advertises.

The foxglove-sdk server names the protocol ``foxglove.sdk.v1`` in the handshake and refuses
the old name; the messages are those of ``foxglove.websocket.v1`` (Foxglove's stated position:
the same protocol under a new name). The client offers both names, as the Foxglove app does.

Only what a viewer does: read ``serverInfo`` and ``advertise``, ``subscribe`` to channels,
decode binary Message Data frames (opcode 0x01: u32 subscription id, u64 log time ns, payload).
"""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA = 0x01


def protobuf_decoder(schema_name: str, file_descriptor_set: bytes) -> Any:
    """A function bytes -> dict for messages of ``schema_name`` described by the FDS."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))

    def decode(payload: bytes) -> dict[str, Any]:
        return json_format.MessageToDict(
            cls.FromString(payload), preserving_proto_field_name=True
        )

    return decode


@dataclass
class Received:
    server_info: dict[str, Any] | None = None
    subprotocol: str | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)  # id -> advertisement
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = field(
        default_factory=lambda: defaultdict(list)
    )  # topic -> [(log_time_ns, decoded)]
    undecodable: int = 0

    def counts(self) -> dict[str, int]:
        return {topic: len(v) for topic, v in sorted(self.messages.items())}


def _decoder_for(channel: dict[str, Any]) -> Any:
    encoding = channel.get("encoding")
    if encoding == "json":
        return lambda payload: json.loads(payload)
    if encoding == "protobuf":
        return protobuf_decoder(channel["schemaName"], base64.b64decode(channel["schema"]))
    raise ValueError(f"unsupported encoding {encoding!r} on {channel.get('topic')}")


async def _collect(url: str, topics: set[str], duration_s: float, connect_timeout_s: float,
                   until: Any) -> Received:
    import websockets

    got = Received()
    deadline_connect = time.monotonic() + connect_timeout_s
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=list(SUBPROTOCOLS), max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline_connect:
                raise
            await asyncio.sleep(0.2)
    async with ws:
        assert ws.subprotocol in SUBPROTOCOLS, ws.subprotocol
        got.subprotocol = ws.subprotocol
        subscribed: dict[int, dict[str, Any]] = {}  # subscription id -> channel
        decoders: dict[int, Any] = {}
        next_sub = 1
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.05, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    got.server_info = msg
                elif msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        got.channels[ch["id"]] = ch
                        if ch["topic"] in topics:
                            subscribed[next_sub] = ch
                            decoders[next_sub] = _decoder_for(ch)
                            subs.append({"id": next_sub, "channelId": ch["id"]})
                            next_sub += 1
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if not frame or frame[0] != OP_MESSAGE_DATA:
                continue
            sub_id, log_time_ns = struct.unpack_from("<IQ", frame, 1)
            ch = subscribed.get(sub_id)
            if ch is None:
                got.undecodable += 1
                continue
            try:
                decoded = decoders[sub_id](bytes(frame[13:]))
            except Exception:
                got.undecodable += 1
                continue
            got.messages[ch["topic"]].append((log_time_ns, decoded))
            if until is not None and until(got):
                break
    return got


def collect(url: str, topics: set[str], duration_s: float, connect_timeout_s: float = 15.0,
            until: Any = None) -> Received:
    """Connect, subscribe to ``topics`` as they are advertised, collect for ``duration_s``
    (or until ``until(received)`` is true)."""
    return asyncio.run(_collect(url, topics, duration_s, connect_timeout_s, until))
