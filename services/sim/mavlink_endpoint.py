"""UDP MAVLink 2 endpoint running a :class:`Px4AutopilotCore` at real time.

Like PX4 SITL's onboard link: binds a local UDP port (14580), sends to a remote port (14540)
on 127.0.0.1, and switches its remote address to the source of the packets it receives.

One worker thread owns the socket and the core: it sleeps in ``select`` until the next physics
tick or an incoming datagram, steps the core at ``physics_rate_hz`` on a fixed schedule (ticks
are dropped, not bunched, when the machine falls behind), and sends whatever the core queued.
Other threads read :meth:`status` under a lock.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from services.mavlink_common import mavlink2
from services.sim.autopilot import AutopilotStatus, Px4AutopilotCore

__all__ = ["EndpointStats", "MavlinkUdpEndpoint"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EndpointStats:
    """Link and loop health of the endpoint."""

    rx_datagrams: int
    rx_bytes: int
    rx_decode_errors: int
    tx_messages: int
    tx_errors: int
    ticks: int
    ticks_dropped: int
    max_tick_lateness_s: float
    remote_address: tuple[str, int]


class MavlinkUdpEndpoint:
    """Owns the UDP socket and a worker thread that drives the autopilot core."""

    def __init__(
        self,
        core: Px4AutopilotCore,
        *,
        local_host: str = "0.0.0.0",
        local_port: int = 14580,
        remote_host: str = "127.0.0.1",
        remote_port: int = 14540,
        physics_rate_hz: float = 250.0,
        clock: Callable[[], float] = time.monotonic,
        on_tick: Callable[[float], None] | None = None,
    ) -> None:
        if physics_rate_hz <= 0:
            raise ValueError("physics_rate_hz must be > 0")
        self.core = core
        self._local = (local_host, local_port)
        self._remote = (remote_host, remote_port)
        # Name lookups can block for seconds (a container whose peer does not exist yet):
        # never on the physics thread. A resolver thread fills this in; until then, no sends.
        self._remote_ip: tuple[str, int] | None = None
        self._resolver = threading.Thread(target=self._resolve_remote, daemon=True,
                                          name="mavlink-resolve")
        self._period_s = 1.0 / physics_rate_hz
        self._clock = clock
        self._on_tick = on_tick
        cfg = core.config
        self._mav = mavlink2.MAVLink(None, srcSystem=cfg.system_id, srcComponent=cfg.component_id)
        self._mav.robust_parsing = True
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._rx_datagrams = 0
        self._rx_bytes = 0
        self._rx_decode_errors = 0
        self._tx_messages = 0
        self._tx_errors = 0
        self._ticks = 0
        self._ticks_dropped = 0
        self._max_late_s = 0.0

    # ------------------------------------------------------------------ lifecycle
    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            return self._local
        host, port = self._sock.getsockname()[:2]
        return host, port

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("endpoint already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(self._local)
        sock.setblocking(False)
        self._sock = sock
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="px4-mavlink-endpoint", daemon=True)
        self._thread.start()
        self._resolver.start()
        log.info(
            "PX4 emulation sysid %d listening on %s:%d, sending to %s:%d",
            self.core.config.system_id,
            *self.local_address,
            *self._remote,
        )

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("endpoint thread did not stop within %.1f s", timeout_s)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> MavlinkUdpEndpoint:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ status
    def status(self) -> AutopilotStatus:
        with self._lock:
            return self.core.status()

    def stats(self) -> EndpointStats:
        with self._lock:
            return EndpointStats(
                rx_datagrams=self._rx_datagrams,
                rx_bytes=self._rx_bytes,
                rx_decode_errors=self._rx_decode_errors,
                tx_messages=self._tx_messages,
                tx_errors=self._tx_errors,
                ticks=self._ticks,
                ticks_dropped=self._ticks_dropped,
                max_tick_lateness_s=self._max_late_s,
                remote_address=self._remote,
            )

    def call_locked(self, fn: Callable[[Px4AutopilotCore], Any]) -> Any:
        """Run ``fn(core)`` on the caller's thread while the worker is excluded."""
        with self._lock:
            return fn(self.core)

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        assert self._sock is not None
        sock = self._sock
        next_tick = self._clock()
        while not self._stop.is_set():
            now = self._clock()
            timeout = max(0.0, next_tick - now)
            try:
                readable, _, _ = select.select([sock], [], [], min(timeout, 0.05))
            except (OSError, ValueError):
                if self._stop.is_set():
                    break
                log.exception("select failed")
                time.sleep(0.01)
                continue
            if readable:
                self._receive(sock)
            now = self._clock()
            if now >= next_tick:
                late = now - next_tick
                if late > self._period_s:
                    dropped = int(late / self._period_s)
                    self._ticks_dropped += dropped
                    next_tick += dropped * self._period_s
                self._max_late_s = max(self._max_late_s, late)
                with self._lock:
                    try:
                        self.core.step(now)
                        if self._on_tick is not None:
                            self._on_tick(now)
                    except Exception:
                        log.exception("core step failed")
                    out = self.core.take_outgoing()
                self._ticks += 1
                self._send(sock, out)
                next_tick += self._period_s

    def _receive(self, sock: socket.socket) -> None:
        for _ in range(64):  # drain what is there without starving the tick
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                log.warning("recvfrom failed: %s", e)
                return
            self._rx_datagrams += 1
            self._rx_bytes += len(data)
            if addr[:2] != self._remote:
                log.info("remote address now %s:%d (was %s:%d)", *addr[:2], *self._remote)
                self._remote = (addr[0], addr[1])
                self._remote_ip = self._remote  # a packet's source is already numeric
            try:
                msgs = self._mav.parse_buffer(data) or []
            except Exception as e:
                self._rx_decode_errors += 1
                log.warning("undecodable datagram from %s: %s", addr, e)
                continue
            with self._lock:
                now = self._clock()
                for msg in msgs:
                    if msg.get_type() == "BAD_DATA":
                        self._rx_decode_errors += 1
                    self.core.handle_message(msg, max(now, self.core.t_s))
                out = self.core.take_outgoing()
            self._send(sock, out)

    def _resolve_remote(self) -> None:
        host, port = self._remote
        while not self._stop.is_set() and self._remote_ip is None:
            try:
                info = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
                if self._remote_ip is None:
                    self._remote_ip = (info[0][4][0], port)
                return
            except OSError as e:
                log.debug("cannot resolve %s yet: %s", host, e)
                self._stop.wait(1.0)

    def _send(self, sock: socket.socket, msgs: list[Any]) -> None:
        remote = self._remote_ip
        for msg in msgs:
            try:
                buf = msg.pack(self._mav)
                if remote is None:
                    self._tx_errors += 1  # the remote's name is not resolved yet
                    continue
                sock.sendto(buf, remote)
                self._tx_messages += 1
            except (BlockingIOError, InterruptedError):
                self._tx_errors += 1
            except OSError as e:  # e.g. ECONNREFUSED from a previous send, nobody listening
                self._tx_errors += 1
                if self._tx_errors in (1, 10, 100) or self._tx_errors % 1000 == 0:
                    log.debug("sendto %s failed: %s (%d errors)", self._remote, e, self._tx_errors)
            except Exception:
                self._tx_errors += 1
                log.exception("could not pack %s", msg.get_type())
