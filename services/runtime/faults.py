"""Message faults a service applies to its own publications, on command (FaultCommand).

Applied at the sender, so every receiver sees the same lossy or late link, as a real one
would give. Used by ``safefollow run --fault`` / ``safefollow fault`` and the fault suite;
inert unless a FaultCommand arrives on ``<prefix>/fault/<service>``.
"""

from __future__ import annotations

import heapq
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from schemas.models import FaultCommand


@dataclass
class _Active:
    command: FaultCommand
    key_expr: zenoh.KeyExpr
    until_mono_s: float


@dataclass(order=True)
class _Delayed:
    due_mono_s: float
    seq: int
    send: Callable[[], None] = field(compare=False)


class FaultState:
    """Active faults and a timer thread for delayed sends."""

    def __init__(self, seed: int = 0) -> None:
        self._lock = threading.Lock()
        self._active: list[_Active] = []
        self._queue: list[_Delayed] = []
        self._seq = 0
        self._wake = threading.Condition(self._lock)
        self._rng = random.Random(seed)
        self._stop = False
        self._thread: threading.Thread | None = None
        self.counts: dict[str, int] = {}

    def add(self, command: FaultCommand) -> None:
        try:
            ke = zenoh.KeyExpr(command.key_expr)
        except Exception as exc:
            raise ValueError(f"fault key expression {command.key_expr!r}: {exc}") from None
        with self._lock:
            self._active.append(_Active(command, ke, time.monotonic() + command.duration_s))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="faults", daemon=True)
                self._thread.start()

    def _matching(self, key: str) -> list[FaultCommand]:
        now = time.monotonic()
        with self._lock:
            self._active = [a for a in self._active if a.until_mono_s > now]
            if not self._active:
                return []
            ke = zenoh.KeyExpr(key)
            return [a.command for a in self._active if a.key_expr.intersects(ke)]

    def route(self, key: str, send: Callable[[], None]) -> None:
        """Send now, later, twice or never, as the active faults on ``key`` say."""
        faults = self._matching(key) if self._active else []
        if not faults:
            send()
            return
        delay_s = 0.0
        copies = 1
        for f in faults:
            self.counts[f.kind] = self.counts.get(f.kind, 0) + 1
            if f.kind == "drop":
                return
            if f.kind == "duplicate":
                copies += 1
            if f.kind == "delay":
                delay_s += f.delay_s + self._rng.uniform(0.0, f.jitter_s)
        for _ in range(copies):
            if delay_s <= 0.0:
                send()
            else:
                with self._lock:
                    self._seq += 1
                    heapq.heappush(
                        self._queue, _Delayed(time.monotonic() + delay_s, self._seq, send)
                    )
                    self._wake.notify()

    def _run(self) -> None:
        with self._lock:
            while not self._stop:
                if not self._queue:
                    self._wake.wait(0.1)
                    continue
                wait_s = self._queue[0].due_mono_s - time.monotonic()
                if wait_s > 0:
                    self._wake.wait(wait_s)
                    continue
                item = heapq.heappop(self._queue)
                self._lock.release()
                try:
                    item.send()
                except Exception:  # the publisher may be gone at shutdown
                    pass
                finally:
                    self._lock.acquire()

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._queue.clear()
            self._wake.notify()
