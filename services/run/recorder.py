"""Record every message under the prefix to MCAP (JSON messages with JSON Schema, so Foxglove
opens it), and read a recording back for metrics.

Payloads that do not decode are recorded too, on ``/rejected`` as raw bytes, so a recording
shows what was refused as well as what was used.

The recording carries the live view's scene too: every decoded message also goes through the
view's pure core (``services.view.core``) and what it returns is written beside the messages
(``/view/scene``, ``/view/tf`` as Foxglove protobuf, ``/view/filter``, ``/view/source`` as
JSON), so a recording opened in Foxglove shows what ``safefollow view`` showed.
"""

from __future__ import annotations

import json
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from schemas.codec import PayloadError, decode_any
from schemas.export import render
from schemas.models import ALL_MESSAGES, Message
from services.view.core import (
    ViewConfig,
    ViewCore,
    ViewOutput,
    ViewTopic,
    encode_output,
    foxglove_schema_name,
    json_schema,
)

_BY_ID = {m.schema_id(): m for m in ALL_MESSAGES}


class McapRecorder:
    """Subscribe to ``key_expr`` and write every sample to ``path`` (thread-safe)."""

    def __init__(
        self,
        path: Path,
        session: zenoh.Session,
        key_expr: str,
        view: ViewConfig | None = None,
    ) -> None:
        self.path = path
        self.view = ViewCore(view or ViewConfig(prefix=key_expr.removesuffix("/**")))
        self._view_channels: dict[ViewTopic, int] = {}
        self._fh = path.open("wb")
        self._writer = Writer(self._fh, compression=CompressionType.NONE)
        self._writer.start(profile="", library="safefollow")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: defaultdict[int, int] = defaultdict(int)
        self.counts: defaultdict[str, int] = defaultdict(int)
        self._closed = False
        raw_schema = self._writer.register_schema("raw", "", b"")
        self._rejected = self._writer.register_channel("/rejected", "", raw_schema)
        self._sub = session.declare_subscriber(key_expr, self._on_sample)

    def _channel(self, key: str, message: Message) -> int:
        sid = message.schema_id()
        if sid not in self._schemas:
            self._schemas[sid] = self._writer.register_schema(
                sid, "jsonschema", render(type(message)).encode()
            )
        if (key, sid) not in self._channels:
            self._channels[(key, sid)] = self._writer.register_channel(
                "/" + key, "json", self._schemas[sid], {"schema": sid}
            )
        return self._channels[(key, sid)]

    def _view_channel(self, topic: ViewTopic, sample: object) -> int:
        if topic not in self._view_channels:
            schema = json_schema(topic)
            if schema is not None:
                sid = self._writer.register_schema(
                    foxglove_schema_name(topic), "jsonschema", json.dumps(schema).encode()
                )
                encoding = "json"
            else:
                fx = type(sample).get_schema()  # type: ignore[attr-defined]
                sid = self._writer.register_schema(fx.name, fx.encoding, bytes(fx.data))
                encoding = "protobuf"
            self._view_channels[topic] = self._writer.register_channel(
                topic.value, encoding, sid
            )
        return self._view_channels[topic]

    def _write_view(self, outputs: list[ViewOutput], now_ns: int) -> None:
        for out in outputs:
            ch = self._view_channel(out.topic, out.message)
            self._seq[ch] += 1
            self._writer.add_message(
                ch, now_ns, encode_output(out), int(out.stamp_s * 1e9), self._seq[ch]
            )
            self.counts[out.topic.value] += 1

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now_ns = time.time_ns()
        payload = sample.payload.to_bytes()
        key = str(sample.key_expr)
        try:
            message = decode_any(payload)
        except PayloadError:
            with self._lock:
                if not self._closed:
                    self._writer.add_message(self._rejected, now_ns, payload, now_ns)
                self.counts["rejected"] += 1
            return
        data = json.dumps(message.model_dump(mode="json")).encode()
        with self._lock:
            if self._closed:
                return
            ch = self._channel(key, message)
            self._seq[ch] += 1
            stamp_ns = int(message.stamp * 1e9)
            self._writer.add_message(ch, now_ns, data, stamp_ns, self._seq[ch])
            self.counts[message.SCHEMA_NAME] += 1
            try:
                self._write_view(self.view.on_message(key, message), now_ns)
            except Exception:  # the scene is for people; the record of messages must go on
                self.counts["view_errors"] += 1

    def close(self) -> None:
        self._sub.undeclare()
        with self._lock:
            self._closed = True
            self._writer.finish()
            self._fh.close()


@dataclass(frozen=True)
class Recorded:
    key: str
    log_time_s: float  # when the recorder received it
    message: Message


def read_recording(path: Path) -> Iterator[Recorded]:
    """Every decodable message of a recording, in log-time order, re-validated."""
    with path.open("rb") as fh:
        reader = make_reader(fh)
        for schema, channel, msg in reader.iter_messages(log_time_order=True):
            if schema is None or schema.name not in _BY_ID:
                continue
            model = _BY_ID[schema.name]
            data: Any = json.loads(msg.data)
            yield Recorded(
                channel.topic.lstrip("/"), msg.log_time / 1e9, model.model_validate(data)
            )
