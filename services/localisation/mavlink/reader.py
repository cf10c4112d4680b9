"""Pulls batches of (messages, reception time) from a pymavlink connection: the only sockets."""

from __future__ import annotations

import logging
import select
import time
from typing import Any

from services.localisation.mavlink.datagram import DatagramParser
from services.mavlink_common import mavutil

log = logging.getLogger("safefollow.localisation.mavlink")

MAX_RECV_PER_WAKE = 256  # datagrams drained per select() wake-up before checking stopping


def _is_datagram_url(url: str) -> bool:
    return url.split(":", 1)[0] in {"udp", "udpin", "udpout", "udpbcast"}


class MavlinkReader:
    """Pulls (messages, received_unix_s) batches from a pymavlink connection."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.conn = mavutil.mavlink_connection(url, robust_parsing=True, dialect="common")
        self.datagrams = _is_datagram_url(url) and hasattr(self.conn, "port")
        self.parser = DatagramParser()
        self.stream_bad_data = 0

    def read(self, timeout_s: float) -> list[tuple[list[Any], float]]:
        if self.datagrams:
            return self._read_datagrams(timeout_s)
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is None:
            return []
        if msg.get_type() == "BAD_DATA":
            self.stream_bad_data += 1
            return []
        return [([msg], float(getattr(msg, "_timestamp", 0.0)) or time.time())]

    def _read_datagrams(self, timeout_s: float) -> list[tuple[list[Any], float]]:
        sock = self.conn.port
        ready, _, _ = select.select([sock], [], [], timeout_s)
        if not ready:
            return []
        out: list[tuple[list[Any], float]] = []
        for _ in range(MAX_RECV_PER_WAKE):
            try:
                data, _addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP port unreachable reported on udpout
                log.debug("recvfrom: %r", exc)
                break
            received = time.time()
            msgs = self.parser.parse(data)
            if msgs:
                out.append((msgs, received))
        return out

    def counters(self) -> dict[str, int]:
        return {
            "rx.bad_data": self.parser.bad_data + self.stream_bad_data,
            "rx.truncated": self.parser.truncated,
            "rx.parser_error": self.parser.errors,
        }

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception as exc:
            log.debug("close: %r", exc)
