"""What a service reads and writes through: the newest value of a key by stamp (:class:`Mailbox`),
a bounded FIFO (:class:`Inbox`), a publisher of one model (:class:`TypedPublisher`).

Their ``put`` runs on zenoh's threads (docs/architecture.md "Zenoh in practice"): it stores and
signals, nothing more.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Generic, TypeVar

import zenoh

from schemas.codec import encode, encoding_for
from schemas.models import Message
from schemas.topics import Topic
from services.runtime.auth import CommandSigner
from services.runtime.faults import FaultState

M = TypeVar("M", bound=Message)


def _key_and_model(key: str | Topic[M], model: type[M] | None) -> tuple[str, type[M]]:
    """The key and model of either call form: ``(topic)`` or the older ``(key, model)``."""
    if isinstance(key, Topic):
        if model is not None and model is not key.model:
            raise TypeError(f"{key.key} carries {key.model.__name__}, not {model.__name__}")
        return key.key, key.model
    if model is None:
        raise TypeError(f"{key!r}: a bare key needs its model (or pass a Topic)")
    return key, model



# A sample stamped further in the future than this is refused (hosts are NTP-synchronised;
# more skew than this means a broken clock or a garbage stamp, and one such sample held as
# "newest" would shut out every genuine sample after it).
MAX_FUTURE_STAMP_S = 1.0


def stamp_is_from_the_future(stamp_s: float) -> bool:
    return stamp_s - time.time() > MAX_FUTURE_STAMP_S


class Mailbox(Generic[M]):
    """Newest value of one key *by stamp*, with its arrival time (monotonic) and an event.

    A sample stamped older than (or as old as) the one held is dropped and counted: after a
    partition zenoh delivers its backlog, and a replay repeats old samples; neither may
    displace newer data. A sample stamped in the future (beyond ``MAX_FUTURE_STAMP_S``) is
    dropped and counted too, or it would displace everything after it.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: M | None = None
        self._received_mono_s = 0.0
        self.count = 0
        self.older_dropped = 0
        self.future_dropped = 0
        self.changed = threading.Event()

    def put(self, value: M) -> None:
        if stamp_is_from_the_future(value.stamp):
            with self._lock:
                self.future_dropped += 1
            return
        with self._lock:
            if self._value is not None and value.stamp <= self._value.stamp:
                self.older_dropped += 1
                return
            self._value = value
            self._received_mono_s = time.monotonic()
            self.count += 1
        self.changed.set()

    def get(self) -> M | None:
        with self._lock:
            return self._value

    def get_with_arrival(self) -> tuple[M | None, float]:
        with self._lock:
            return self._value, self._received_mono_s

    def clear(self) -> None:
        with self._lock:
            self._value = None


class Inbox(Generic[M]):
    """Bounded FIFO of decoded messages; when full the oldest is dropped (and counted)."""

    def __init__(self, maxlen: int = 1024) -> None:
        self._items: collections.deque[M] = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self.dropped = 0
        self.ready = threading.Event()

    def put(self, value: M) -> None:
        with self._lock:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(value)
        self.ready.set()

    def drain(self) -> list[M]:
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self.ready.clear()
        return items


class TypedPublisher(Generic[M]):
    """A zenoh publisher that only takes messages of one model and numbers them."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        model: type[M],
        faults: FaultState | None = None,
        signer: CommandSigner | None = None,
    ) -> None:
        self.key = key
        self.model = model
        self._faults = faults
        self._signer = signer
        self._publisher = session.declare_publisher(key, encoding=encoding_for(model))
        self._seq = 0
        self._lock = threading.Lock()

    def next_seq(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq

    def put(self, message: M) -> None:
        if not isinstance(message, self.model):
            raise TypeError(f"{self.key} takes {self.model.__name__}, got {type(message).__name__}")
        payload = encode(message)
        tag = self._signer.tag(self.model.schema_id(), payload) if self._signer else None
        if self._faults is None:
            self._publisher.put(payload, attachment=tag)
        else:
            self._faults.route(self.key, lambda: self._publisher.put(payload, attachment=tag))

    def undeclare(self) -> None:
        self._publisher.undeclare()
