"""One zenoh session for the router-cut test, run inside a network namespace.

``python -m tests.multihost.cut_node ROLE ENDPOINT NAME [OUT]``

- ``router``: a router listening on ENDPOINT.
- ``pub``: a client of ENDPOINT publishing 200 B on ``cut/NAME`` at 100 Hz and subscribed to
  ``cut/**`` (so the router has data to send it: a cut link then holds unsent data).
- ``sub``: a client of ENDPOINT writing the Unix arrival time of each ``cut/local`` sample to OUT.

Sessions are built by ``build_zenoh_config``, as every service's is.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from enum import StrEnum

import zenoh

from services.runtime.config import ZenohSettings
from services.runtime.signals import install_stop_signals
from services.runtime.zenoh_config import build_zenoh_config

PUBLISH_PERIOD_S = 0.01
PAYLOAD = b"x" * 200


class Role(StrEnum):
    ROUTER = "router"
    PUB = "pub"
    SUB = "sub"


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="cut_node")
    p.add_argument("role", type=Role, choices=tuple(Role))
    p.add_argument("endpoint")
    p.add_argument("name")
    p.add_argument("out", nargs="?", help="sub: where to write the arrival times")
    args = p.parse_args(argv)
    role, endpoint, name = args.role, args.endpoint, args.name
    if role is Role.SUB and args.out is None:
        p.error("sub needs OUT")
    stop = threading.Event()
    install_stop_signals(stop)
    if role is Role.ROUTER:
        settings = ZenohSettings(mode="router", listen=(endpoint,), connect=())
    else:
        settings = ZenohSettings(mode="client", connect=(endpoint,))
    with zenoh.open(build_zenoh_config(settings)) as session:
        if role is Role.ROUTER:
            print("started", flush=True)
            stop.wait()
        elif role is Role.SUB:
            with open(args.out, "w") as out:
                def on_sample(_sample: zenoh.Sample) -> None:
                    out.write(f"{time.time()}\n")
                    out.flush()

                sub = session.declare_subscriber("cut/local", on_sample)
                print("started", flush=True)
                stop.wait()
                sub.undeclare()
        else:
            pub = session.declare_publisher(f"cut/{name}")
            sub = session.declare_subscriber("cut/**", lambda _sample: None)
            print("started", flush=True)
            while not stop.wait(PUBLISH_PERIOD_S):
                pub.put(PAYLOAD)
            sub.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
