"""Structured logging: one line per event, JSON or key=value text, tagged with the service."""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from typing import Any

_STANDARD_ATTRS = frozenset(
    vars(logging.LogRecord("", 0, "", 0, "", None, None)).keys() | {"message", "asctime"}
)


class _Formatter(logging.Formatter):
    def __init__(self, service: str, instance: str, fmt: str) -> None:
        super().__init__()
        self.service, self.instance, self.fmt = service, instance, fmt

    def format(self, record: logging.LogRecord) -> str:
        extra = {k: v for k, v in vars(record).items() if k not in _STANDARD_ATTRS}
        if self.fmt == "json":
            doc: dict[str, Any] = {
                "ts": round(record.created, 6),
                "level": record.levelname,
                "service": self.service,
                "instance": self.instance,
                "logger": record.name,
                "msg": record.getMessage(),
                **{
                    k: v if isinstance(v, int | float | str | bool) else str(v)
                    for k, v in extra.items()
                },
            }
            if record.exc_info:
                doc["exc"] = self.formatException(record.exc_info)
            return json.dumps(doc)
        stamp = time.strftime("%H:%M:%S", time.localtime(record.created))
        ms = int(record.msecs)
        tail = " ".join(f"{k}={v}" for k, v in extra.items())
        line = f"{stamp}.{ms:03d} {record.levelname:<7} {self.service}: {record.getMessage()}"
        if tail:
            line += f" {tail}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def setup_logging(service: str, instance: str, level: str = "INFO", fmt: str = "text") -> None:
    """Configure the root logger once per process (stderr)."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        if getattr(handler, "_safefollow", False):
            root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(service, instance, fmt))
    handler._safefollow = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level)


class RateLimitedLog:
    """Log a message per key at most once per period, with the count of suppressed ones."""

    def __init__(self, logger: logging.Logger, period_s: float = 1.0) -> None:
        self._logger = logger
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def _log(self, level: int, key: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e9) < self._period_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            self._last[key] = now
            suppressed = self._suppressed.pop(key, 0)
        if suppressed:
            msg += f" (+{suppressed} similar suppressed)"
        self._logger.log(level, msg, *args)

    def warning(self, key: str, msg: str, *args: Any) -> None:
        self._log(logging.WARNING, key, msg, *args)

    def error(self, key: str, msg: str, *args: Any) -> None:
        self._log(logging.ERROR, key, msg, *args)
