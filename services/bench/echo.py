"""Echo process for ``safefollow bench hop`` (run as ``python -m services.bench.echo``).

Subscribes ``<base>/ping/raw`` and ``<base>/ping/codec``; a raw ping's bytes go straight back on
``<base>/pong/raw``, a codec ping is decoded and validated as a ``TrackState`` (as a service
would on receipt), encoded again and put on ``<base>/pong/codec``. Prints ``ready`` once declared;
exits on stdin EOF (the parent closing the pipe) or SIGTERM, closing its session.
"""

from __future__ import annotations

import argparse
import sys
import threading
from collections.abc import Sequence

import zenoh

from schemas import PayloadError, TrackState, decode, encode, encoding_for
from services.runtime.signals import install_stop_signals
from services.runtime.zenoh_config import build_zenoh_config, loopback_peer


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.bench.echo")
    p.add_argument("--connect", required=True)
    p.add_argument("--base", required=True)
    args = p.parse_args(argv)
    stop = threading.Event()
    install_stop_signals(stop)
    settings = loopback_peer(args.connect)
    enc = encoding_for(TrackState)
    with zenoh.open(build_zenoh_config(settings)) as session:
        pub_raw = session.declare_publisher(f"{args.base}/pong/raw")
        pub_codec = session.declare_publisher(f"{args.base}/pong/codec", encoding=enc)

        def on_raw(sample: zenoh.Sample) -> None:
            pub_raw.put(sample.payload.to_bytes())

        def on_codec(sample: zenoh.Sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), TrackState, encoding=str(sample.encoding))
            except PayloadError:
                return
            pub_codec.put(encode(msg))

        subs = [
            session.declare_subscriber(f"{args.base}/ping/raw", on_raw),
            session.declare_subscriber(f"{args.base}/ping/codec", on_codec),
        ]
        print("ready", flush=True)

        def wait_eof() -> None:
            sys.stdin.read()
            stop.set()

        threading.Thread(target=wait_eof, daemon=True).start()
        stop.wait()
        for s in subs:
            s.undeclare()
        pub_raw.undeclare()
        pub_codec.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
