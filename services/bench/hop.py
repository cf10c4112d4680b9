"""Bench ``hop``: one zenoh hop between two processes, our codec vs a raw put of the same bytes.

The parent listens on an explicit loopback endpoint (free port, multicast scouting off, the
project's :func:`build_zenoh_config`); a child ``python -m services.bench.echo`` connects to it as a
peer. Ping-pong: the parent puts, the child answers, the parent's subscriber callback takes the
time; one-way = round trip / 2 (no cross-process clocks involved).

* ``raw`` (the floor): a pre-encoded ``TrackState`` payload, echoed as bytes.
* ``codec``: the parent encodes a ``TrackState`` at send, the child decodes + validates it,
  encodes it again and answers, the parent decodes the answer: i.e. each one-way hop carries
  one encode and one decode + validation, as between two services.

Raw and codec pings alternate, one every ``--interval`` s (a paced stream like a 50–250 Hz
service, not a busy loop: the receiver's wake-up from idle is part of a real hop).
"""

from __future__ import annotations

import gc
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from schemas import TrackState, decode, encode, encoding_for
from services.bench.codec import example_messages
from services.runtime.config import ZenohSettings
from services.runtime.service import build_zenoh_config

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Pong:
    def __init__(self, codec: bool) -> None:
        self.codec = codec
        self.event = threading.Event()
        self.t_ns = 0
        self.seq = -1

    def __call__(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        if self.codec:
            self.seq = decode(data, TrackState).seq
        else:
            self.seq = int.from_bytes(data[-4:], "little")
        self.t_ns = time.perf_counter_ns()
        self.event.set()


def run(*, n: int, repeat: int, warmup: int, interval_s: float = 0.004,
        timeout_s: float = 1.0) -> dict[str, Any]:
    from services.bench.common import ratio_summary, stats

    msg = example_messages()[TrackState]
    assert isinstance(msg, TrackState)
    payload = encode(msg)
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    base = f"safefollow-bench/hop/{os.getpid()}"
    settings = ZenohSettings(mode="peer", listen=(endpoint,), connect=())
    enc = encoding_for(TrackState)
    lost = {"raw": 0, "codec": 0}
    reps: dict[str, list[list[float]]] = {"raw": [], "codec": []}
    with zenoh.open(build_zenoh_config(settings)) as session:
        pongs = {"raw": _Pong(False), "codec": _Pong(True)}
        subs = [session.declare_subscriber(f"{base}/pong/{k}", p) for k, p in pongs.items()]
        pubs = {
            "raw": session.declare_publisher(f"{base}/ping/raw"),
            "codec": session.declare_publisher(f"{base}/ping/codec", encoding=enc),
        }
        child = subprocess.Popen(
            [sys.executable, "-m", "services.bench.echo", "--connect", endpoint, "--base", base],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert child.stdout is not None
            if child.stdout.readline().strip() != "ready":
                raise RuntimeError("echo child did not start")
            seq = 0

            def ping(kind: str) -> float | None:
                """One round trip (µs), or None if the answer did not come."""
                nonlocal seq
                seq += 1
                p = pongs[kind]
                p.event.clear()
                t0 = time.perf_counter_ns()
                if kind == "codec":
                    pubs[kind].put(encode(msg.model_copy(update={"seq": seq})))
                else:
                    pubs[kind].put(payload + seq.to_bytes(4, "little"))
                deadline = time.monotonic() + timeout_s
                while True:
                    if not p.event.wait(max(0.0, deadline - time.monotonic())):
                        return None
                    if p.seq == seq:
                        return (p.t_ns - t0) / 1e3
                    p.event.clear()  # a late answer to an earlier ping

            # Routes form asynchronously: ping until both kinds answer, then warm up.
            t_start = time.monotonic()
            while ping("raw") is None or ping("codec") is None:
                if time.monotonic() - t_start > 10.0:
                    raise RuntimeError("no answer from the echo child within 10 s")
            for _ in range(warmup):
                ping("raw")
                ping("codec")
                time.sleep(interval_s)
            for _ in range(repeat):
                gc.collect()
                s: dict[str, list[float]] = {"raw": [], "codec": []}
                for i in range(n):
                    order = ("raw", "codec") if i % 2 == 0 else ("codec", "raw")
                    for kind in order:
                        rtt = ping(kind)
                        if rtt is None:
                            lost[kind] += 1
                        else:
                            s[kind].append(rtt)
                        time.sleep(interval_s)
                for k in s:
                    reps[k].append(s[k])
        finally:
            if child.stdin:
                child.stdin.close()
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
            for sub in subs:
                sub.undeclare()
            for pub in pubs.values():
                pub.undeclare()
    cases = []
    for kind in ("raw", "codec"):
        rtt = [x for r in reps[kind] for x in r]
        one_way = [x / 2 for x in rtt]
        cases.append({
            "name": kind,
            "unit": "us",
            "bytes": len(payload) + (4 if kind == "raw" else 0),
            **stats(one_way),
            "rtt": stats(rtt),
            "lost": lost[kind],
            "rep_p50": [stats([x / 2 for x in r])["p50"] for r in reps[kind]],
            **ratio_summary(reps[kind], reps["raw"]),
        })
    return {
        "baseline": "raw",
        "params": {"n": n, "repeat": repeat, "warmup": warmup, "interval_s": interval_s,
                   "endpoint": endpoint, "message": "TrackState"},
        "cases": cases,
    }


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["hop", "bytes", "one-way p50 µs", "p99 µs", "max µs", "rtt p50 µs",
               "×raw p50 [range]", "lost"]
    rows = []
    for c in doc["cases"]:
        lo, hi = c["ratio_p50_range"]
        rows.append([c["name"], str(c["bytes"]), c["p50"], c["p99"], c["max"], c["rtt"]["p50"],
                     f"{c['ratio_p50']:.2f} [{lo:.2f}–{hi:.2f}]", str(c["lost"])])
    return headers, rows
