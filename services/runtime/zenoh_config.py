"""The zenoh config every process builds from its :class:`ZenohSettings`."""

from __future__ import annotations

import json
import logging
import os
import time

import zenoh

from services.runtime.config import ZenohSettings

log = logging.getLogger(__name__)

# zenoh (1.10) closes a TCP link with SO_LINGER 10 s, so closing a link that died with data
# unsent (a radio link cut: the lease expires) blocks the thread that runs the close until the
# data is acknowledged or 10 s pass. Those closes run on zenoh's receive runtime, which has 2
# threads: a router whose remote clients (tracker, filter, localisation behind one cut link)
# expire together stops routing for every session, the vehicle's own included. The three-host
# test's 3 s cut showed it in 3 runs of 3: the sim's truth reached the on-board observer 1.8-2.1 s
# late, all at once when the link came back (eclipse-zenoh/zenoh#2718 reports a similar stall).
# With 8 receive threads no stall was seen with 1 to 16 remote clients cut for 3 s
# (tests/multihost/test_router_cut.py; docs/deploy.md has the table); idle tokio workers cost
# nothing. A ZENOH_RUNTIME the user sets is theirs and is left alone.
ZENOH_RX_WORKER_THREADS = 8
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"


def size_zenoh_runtime() -> None:
    """Give zenoh's receive runtime ``ZENOH_RX_WORKER_THREADS`` threads in this process (and the
    processes it starts, which inherit the variable). zenoh reads it when its runtime starts,
    at the process's first session: every session here is opened from ``build_zenoh_config``,
    which calls this first."""
    user = os.environ.get(ZENOH_RUNTIME_ENV)
    if user is None:
        os.environ[ZENOH_RUNTIME_ENV] = f"(rx: (worker_threads: {ZENOH_RX_WORKER_THREADS}))"
    elif "rx" not in user:
        log.warning("%s=%r leaves zenoh's receive runtime at its 2 threads: a router then stops "
                    "routing while a cut link's clients expire (docs/deploy.md)",
                    ZENOH_RUNTIME_ENV, user)


def build_zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """A zenoh config from our settings: explicit endpoints, no multicast, short lease. Every
    session is opened from one, so it also sizes the process's zenoh runtime first."""
    size_zenoh_runtime()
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
