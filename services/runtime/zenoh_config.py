"""The zenoh config every process builds from its :class:`ZenohSettings`."""

from __future__ import annotations

import json

import zenoh

from services.runtime.config import ZenohSettings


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
