"""A vehicle-side observer for the multi-host test: joins zenoh from inside a network namespace
and writes what it sees as JSON lines (flushed per line, so the test can follow it live).

``python -m tests.multihost.observer --connect EP --out FILE [--mode client|peer]``

One line per sample: ``{"k": kind, "rx": arrival unix s, ...}`` with kind ``truth`` (vehicle,
stamp, position, velocity, mode; every 2nd sample per vehicle of the 100 Hz stream), ``status`` (service,
instance, stamp, state, detail, a few bridge counters) or ``cmd`` (stamp, seq, status). Callbacks
only decode and queue; one writer thread does the I/O (a slow zenoh callback stalls a session).
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
from typing import Any

import zenoh

from schemas import SafeCommand, ServiceStatus, VehicleState
from schemas.codec import PayloadError, decode
from schemas.keys import Keys
from services.runtime.config import ZenohSettings
from services.runtime.service import build_zenoh_config
from services.runtime.signals import install_stop_signals


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="observer")
    p.add_argument("--connect", action="append", required=True)
    p.add_argument("--mode", choices=["client", "peer"], default="client")
    p.add_argument("--out", required=True)
    p.add_argument("--prefix", default="safefollow")
    args = p.parse_args(argv)
    keys = Keys(args.prefix)
    lines: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()
    stop = threading.Event()
    install_stop_signals(stop)
    truth_count: dict[str, int] = {}

    def on_truth(sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), VehicleState)
        except PayloadError:
            return
        n = truth_count[m.vehicle] = truth_count.get(m.vehicle, 0) + 1
        if n % 2:
            return
        lines.put({"k": "truth", "rx": time.time(), "v": m.vehicle, "t": m.stamp,
                   "p": list(m.position_ned_m), "vel": list(m.velocity_ned_mps),
                   "mode": m.mode or ""})

    def on_status(sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), ServiceStatus)
        except PayloadError:
            return
        counters = {k: v for k, v in m.counters.items() if "setpoints" in k or "e2e" in k}
        lines.put({"k": "status", "rx": time.time(), "svc": m.service, "inst": m.instance,
                   "t": m.stamp, "state": m.state.value, "detail": m.detail, "c": counters,
                   "phase": m.bridge_phase.value if m.bridge_phase is not None else None})

    def on_cmd(sample: zenoh.Sample) -> None:
        try:
            m = decode(sample.payload.to_bytes(), SafeCommand)
        except PayloadError:
            return
        lines.put({"k": "cmd", "rx": time.time(), "t": m.stamp, "seq": m.seq,
                   "status": m.status.value})

    settings = ZenohSettings(
        mode=args.mode, connect=tuple(args.connect),
        listen=() if args.mode == "client" else ("tcp/127.0.0.1:0",),
    )
    with zenoh.open(build_zenoh_config(settings)) as session, open(args.out, "w") as out:
        subs = [
            session.declare_subscriber(keys.truth("*"), on_truth),
            session.declare_subscriber(keys.status("*", "*"), on_status),
            session.declare_subscriber(keys.cmd_safe("follower"), on_cmd),
        ]

        def writer() -> None:
            while True:
                item = lines.get()
                if item is None:
                    return
                out.write(json.dumps(item, separators=(",", ":")) + "\n")
                out.flush()

        thread = threading.Thread(target=writer, daemon=True)
        thread.start()
        out.write(json.dumps({"k": "hello", "rx": time.time()}) + "\n")
        out.flush()
        while not stop.wait(0.1):
            pass
        for sub in subs:
            sub.undeclare()
        lines.put(None)
        thread.join(timeout=2.0)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
