"""``safefollow view``: serve the running stack to Foxglove over its WebSocket protocol.

Read-only: it subscribes to everything under the prefix and publishes nothing to zenoh (no
liveliness token, no status, no command), so it can be started and stopped at any time without
touching the flight. Open ``ws://HOST:PORT`` in Foxglove ("Open connection" → Foxglove
WebSocket) with the layout ``deploy/foxglove/safefollow-layout.json``; see docs/foxglove.md.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
from collections import Counter
from collections.abc import Sequence
from typing import Any

import foxglove
import zenoh
from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel
from pydantic import BaseModel, ConfigDict, Field

from schemas.codec import PayloadError, decode_any
from services.runtime import RuntimeSettings, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.logs import RateLimitedLog, setup_logging
from services.runtime.service import build_zenoh_config
from services.runtime.signals import install_stop_signals
from services.view.core import ViewConfig, ViewCore
from services.view.messages import ViewOutput, ViewTopic, json_schema

log = logging.getLogger("safefollow.view")


class ServerSettings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    host: str = Field(default="127.0.0.1", description="0.0.0.0 to serve other machines")
    port: int = Field(default=8765, ge=0, le=65535, description="Foxglove's default; 0: any")


class ViewServiceConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    runtime: RuntimeSettings = RuntimeSettings()
    server: ServerSettings = ServerSettings()
    view: ViewConfig = ViewConfig()


def foxglove_channels(context: foxglove.Context) -> dict[ViewTopic, Any]:
    """One Foxglove channel per view topic, in ``context`` (the server's)."""
    channels: dict[ViewTopic, Any] = {
        ViewTopic.SCENE: SceneUpdateChannel(ViewTopic.SCENE.value, context=context),
        ViewTopic.TF: FrameTransformsChannel(ViewTopic.TF.value, context=context),
    }
    for topic in (ViewTopic.FILTER, ViewTopic.SOURCE):
        channels[topic] = foxglove.Channel(topic.value, schema=json_schema(topic), context=context)
    return channels


class LiveView:
    """zenoh samples → core → Foxglove channels. One lock: zenoh calls back from its threads."""

    def __init__(self, config: ViewConfig, channels: dict[ViewTopic, Any]) -> None:
        self.core = ViewCore(config)
        self.channels = channels
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._bad = RateLimitedLog(log, period_s=5.0)

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = decode_any(sample.payload.to_bytes())
        except PayloadError as exc:
            self.counts["rejected"] += 1
            self._bad.warning("rejected", "undecodable sample on %s: %s", sample.key_expr, exc)
            return
        try:
            with self._lock:
                outputs = self.core.on_message(str(sample.key_expr), message)
                for output in outputs:
                    self.log(output)
        except Exception as exc:  # a view must never die from one message
            self.counts["errors"] += 1
            self._bad.warning("error", "view failed on %s: %s: %s", sample.key_expr,
                              type(exc).__name__, exc)

    def log(self, output: ViewOutput) -> None:
        self.channels[output.topic].log(output.message, log_time=int(output.stamp_s * 1e9))
        self.counts[output.topic.value] += 1


def main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow view", __doc__.splitlines()[0] if __doc__ else "")
    parser.add_argument("--host", help="address to serve on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="WebSocket port (default 8765)")
    parser.add_argument("--follower", help="follower vehicle name")
    parser.add_argument("--target", help="target vehicle name")
    parser.add_argument("--d-min", type=float, help="radius of the drawn d_min sphere (m)")
    args = parser.parse_args(list(argv))
    overrides: dict[str, Any] = runtime_overrides(args)
    server = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    if server:
        overrides["server"] = server
    view = {k: v for k, v in (("follower", args.follower), ("target", args.target),
                              ("d_min_m", args.d_min)) if v is not None}
    if view:
        overrides["view"] = view
    config = load_config(ViewServiceConfig, args.config, section="view", overrides=overrides)
    # One prefix: the runtime's (flag, file or environment) is the one the view listens under.
    config = config.model_copy(
        update={"view": dataclasses.replace(config.view, prefix=config.runtime.prefix)})
    setup_logging("view", config.runtime.instance or "view", config.runtime.log_level,
                  config.runtime.log_format)
    stop = threading.Event()
    install_stop_signals(stop)
    context = foxglove.Context()
    try:
        ws = foxglove.start_server(name="safefollow", host=config.server.host,
                                   port=config.server.port, context=context)
    except RuntimeError as exc:  # the port is taken, or the address is not ours
        print(f"safefollow view: cannot serve on {config.server.host}:{config.server.port}: "
              f"{exc}", file=sys.stderr)
        return 1
    live = LiveView(config.view, foxglove_channels(context))
    session = zenoh.open(build_zenoh_config(config.runtime.zenoh))
    sub = session.declare_subscriber(config.runtime.keys().everything(), live.on_sample)
    # The test and the operator read this line: where to point Foxglove.
    log.info("serving ws://%s:%d (prefix %s, read-only)", config.server.host, ws.port,
             config.runtime.prefix)
    try:
        while not stop.wait(5.0):
            log.info("sent %s", dict(live.counts))
    finally:
        sub.undeclare()
        session.close()
        ws.stop()
        log.info("stopped; sent %s", dict(live.counts))
    return 0
