"""Small streaming statistics for latency figures (p50/p99/max) in services and metrics."""

from __future__ import annotations

import threading

import numpy as np


class LatencyStats:
    """Keeps the last ``capacity`` samples (seconds) and reports percentiles."""

    def __init__(self, capacity: int = 20_000) -> None:
        self._buf = np.zeros(capacity)
        self._n = 0
        self._lock = threading.Lock()
        self.count = 0

    def add(self, seconds: float) -> None:
        with self._lock:
            self._buf[self._n % len(self._buf)] = seconds
            self._n += 1
            self.count += 1

    def values(self) -> np.ndarray:
        with self._lock:
            return self._buf[: min(self._n, len(self._buf))].copy()

    def summary(self) -> dict[str, float]:
        v = self.values()
        if v.size == 0:
            return {}
        return {
            "p50": float(np.percentile(v, 50)),
            "p99": float(np.percentile(v, 99)),
            "max": float(v.max()),
            "n": float(v.size),
        }

    def summary_us(self) -> dict[str, int]:
        return {k: int(v * 1e6) if k != "n" else int(v) for k, v in self.summary().items()}
