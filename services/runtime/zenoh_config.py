"""The zenoh config every process builds from its :class:`ZenohSettings`."""

from __future__ import annotations

import json
import logging
import time

import zenoh

from services.runtime.config import ZenohSettings

log = logging.getLogger(__name__)


def build_zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A zenoh config from our settings: explicit endpoints, no multicast, short lease."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", "true")
    conf.insert_json5("transport/link/tx/lease", json.dumps(settings.lease_ms))
    conf.insert_json5("transport/link/tx/keep_alive", json.dumps(settings.keep_alive))
    for path, value in settings.extra.items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def loopback_peer(connect: str) -> ZenohSettings:
    """A peer on loopback (a random port) meeting others at ``connect``: for sessions that must
    open before the router they start (the run's recorder, the launcher) and the bench's raw
    hops; services are the router's clients."""
    return ZenohSettings(mode="peer", listen=("tcp/127.0.0.1:0",), connect=(connect,))


# How long a client waits for its router at start (a launcher may start both at once).
ROUTER_WAIT_S = 30.0


def open_session(settings: ZenohSettings, wait_s: float = ROUTER_WAIT_S) -> zenoh.Session:
    """Open a session; a client whose router is not up yet retries for ``wait_s`` (zenoh
    refuses to open a client with no router, where a peer would wait on its own)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(build_zenoh_config(settings))
        except zenoh.ZError as exc:
            if settings.mode != "client" or time.monotonic() > deadline:
                raise
            log.info("no zenoh router at %s yet (%s): retrying", settings.connect, exc)
            time.sleep(0.2)
