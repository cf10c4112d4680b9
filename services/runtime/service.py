"""The thin shell every service shares: zenoh session, liveliness, status, signals, inboxes.

Rules this module enforces (docs/architecture.md "Zenoh in practice"):

- The session is always closed, and everything declared on it undeclared first: a process
  that exits with callback subscribers or tokens still declared hangs forever.
- Subscriber callbacks run on zenoh's threads and a slow one stalls the session: they only
  decode, store the latest value (or append to a bounded inbox) and signal. Bad payloads are
  counted and logged (rate-limited), never passed on, and never raise into zenoh.
- Each service sets a short transport lease so a frozen (SIGSTOPped) service is dropped, and
  its liveliness token with it, within about 2 s; as the router's client it redials afterwards.
- SIGTERM and SIGINT set one stop event; loops wait on it, so shutdown takes well under 1 s.
  The signal reaches a watcher thread through a pipe (``signals.py``: setting the event from
  a Python handler can deadlock the main thread waiting on it).
  A shutdown still running after ``STOP_STACK_DUMP_S`` prints every thread's stack to stderr
  (the service's log) before the launcher's SIGKILL, so a hang names itself.

The mailboxes, inboxes and typed publishers are in ``channels.py``, the zenoh config in
``zenoh_config.py`` (both re-exported here).
"""

from __future__ import annotations

import collections
import faulthandler
import gc
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any, TypeVar, overload

import zenoh

from schemas.codec import PayloadError, decode
from schemas.keys import Keys
from schemas.models import FaultCommand, Message, ServiceState, ServiceStatus
from schemas.topics import Topic, Topics
from services.runtime.auth import CommandSigner, load_key
from services.runtime.channels import (
    MAX_FUTURE_STAMP_S,
    Inbox,
    Mailbox,
    TypedPublisher,
    _key_and_model,
    stamp_is_from_the_future,
)
from services.runtime.config import RuntimeSettings
from services.runtime.faults import FaultState
from services.runtime.logs import RateLimitedLog, setup_logging
from services.runtime.signals import SignalWatcher, stop_and_name_a_hang
from services.runtime.zenoh_config import build_zenoh_config, open_session

# Imported from here by many callers: the channels and the zenoh config live next door.
__all__ = [
    "MAX_FUTURE_STAMP_S",
    "Inbox",
    "Mailbox",
    "ServiceRuntime",
    "Tick",
    "TypedPublisher",
    "build_zenoh_config",
    "stamp_is_from_the_future",
]

M = TypeVar("M", bound=Message)
# A status whose only change is its detail text is published and logged at most this often.
DETAIL_PERIOD_S = 1.0

log = logging.getLogger("safefollow.runtime")

@dataclass
class Tick:
    """One iteration of a fixed-rate loop."""

    index: int
    now_mono_s: float
    late_s: float  # how late this tick started against its deadline


_startup_frozen = False  # once per process (tests enter several runtimes in one)


def freeze_startup_objects() -> None:
    """Take what a service built at start out of the garbage collector's sight.

    The modules, schemas, compiled kernels and warm solver a service loads (~120 000 objects in
    the filter) live as long as the process, and a full collection walks every one of them with
    the command path stopped: 18-33 ms in the filter, tracker and bridge on an idle machine,
    90-100 ms on a loaded one. Full collections are rare in a flight (none in a 35 s run) but
    do come in a long one. Collected once here and frozen, those objects are never walked
    again (a full collection afterwards: under 0.1 ms); what the loop allocates later is
    collected as before.
    """
    global _startup_frozen
    if _startup_frozen:
        return
    _startup_frozen = True
    gc.collect()
    gc.freeze()


class ServiceRuntime:
    """Context manager owning one service instance's zenoh session and housekeeping.

    ``scope`` is the first key chunk of the status key (usually the follower's name).
    """

    def __init__(
        self,
        service: str,
        settings: RuntimeSettings,
        *,
        scope: str = "follower",
        install_signals: bool = True,
    ) -> None:
        self.service = service
        self.settings = settings
        self.instance = settings.instance or f"{service}-{os.getpid()}"
        self.scope = scope
        self.keys: Keys = settings.keys()
        self.topics: Topics = Topics(self.keys)  # typed keys: rt.publish(rt.topics.x(...), m)
        self._topic_publishers: dict[tuple[str, bool], TypedPublisher[Any]] = {}
        self.stop_event = threading.Event()
        self.state = ServiceState.STARTING
        self.detail = ""
        self._counters: collections.Counter[str] = collections.Counter()
        self._counter_lock = threading.Lock()
        self._declared: list[Any] = []
        self._install_signals = install_signals
        self._signals: SignalWatcher | None = None
        self._started_mono_s = time.monotonic()
        self._detail_said_mono_s = -math.inf
        self._said_detail = ""
        self._status_seq = 0
        self._status_thread: threading.Thread | None = None
        # Service-specific typed fields of every status (e.g. the filter's parameters).
        self.status_fields: dict[str, Any] = {}
        self._session: zenoh.Session | None = None
        self._bad_payload_log = RateLimitedLog(log, period_s=1.0)
        self.faults = FaultState()
        self.signer: CommandSigner | None = None
        if settings.command_key_file is not None:
            self.signer = CommandSigner(load_key(settings.command_key_file))
        self.log = logging.getLogger(f"safefollow.{service}")
        setup_logging(service, self.instance, settings.log_level, settings.log_format)

    # ---- lifecycle -------------------------------------------------------------------------

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("ServiceRuntime used outside its 'with' block")
        return self._session

    def __enter__(self) -> ServiceRuntime:
        if self._install_signals and threading.current_thread() is threading.main_thread():
            self._signals = SignalWatcher(self._on_signal, name=f"{self.service}-signals")
            self._signals.__enter__()
        try:
            self._session = open_session(self.settings.zenoh)
            token = self._session.liveliness().declare_token(
                self.keys.alive(self.service, self.instance)
            )
            self._declared.append(token)
            self._status_pub = TypedPublisher(
                self._session, self.keys.status(self.scope, self.service), ServiceStatus
            )
            self._declared.append(self._status_pub)
            self.subscribe(self.topics.fault(self.service), self._on_fault)
            self._status_thread = threading.Thread(
                target=self._status_loop, name=f"{self.service}-status", daemon=True
            )
            self._status_thread.start()
            freeze_startup_objects()
        except BaseException:
            self._close()
            raise
        self.log.info("started", extra={"zid": str(self._session.zid())})
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None and not isinstance(exc, KeyboardInterrupt):
            self.log.error("stopping on error: %s: %s", type(exc).__name__, exc)
            self.state = ServiceState.FAILED
        self.stop_event.set()
        self._close()

    def _close(self) -> None:
        self.stop_event.set()
        if self._status_thread is not None:
            self._status_thread.join(timeout=1.0)
        if self._session is not None and self.state is not ServiceState.FAILED:
            self.state = ServiceState.STOPPING
            self._publish_status()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception as exc:  # closing must go on whatever one entity does
                log.debug("undeclare failed: %s", exc)
        self._declared.clear()
        self.faults.close()
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:  # the process is exiting: the router drops us on lease
                self.log.warning("closing the zenoh session failed: %r", exc)
            self._session = None
        if self._signals is not None:
            self._signals.__exit__(None, None, None)
            self._signals = None
        faulthandler.cancel_dump_traceback_later()  # closed in time: nothing to show
        self.log.info("stopped")

    def raise_priority(self, nice_delta: int = -10) -> None:
        """Ask the OS for more CPU priority (the command path must not starve behind a busy
        companion computer). Needs root or CAP_SYS_NICE; otherwise it says so and goes on."""
        try:
            os.nice(nice_delta)
            self.log.info("scheduling priority raised (nice %+d)", nice_delta)
        except OSError as exc:
            self.log.warning("cannot raise scheduling priority (%s): running at normal", exc)

    def _on_fault(self, command: FaultCommand, _key: str) -> None:
        try:
            self.faults.add(command)
        except ValueError as exc:
            self.log.warning("fault refused: %s", exc)
            return
        self.count(f"faults.{command.kind}")
        self.log.warning(
            "FAULT %s on %s for %.1f s", command.kind, command.key_expr, command.duration_s
        )

    def _on_signal(self, sig: signal.Signals) -> None:
        """On the SignalWatcher's thread, never in the handler itself (see signals.py)."""
        stop_and_name_a_hang(self.stop_event, sig, self.log)

    @property
    def stopping(self) -> bool:
        return self.stop_event.is_set()

    # ---- status & counters -----------------------------------------------------------------

    def count(self, name: str, n: int = 1) -> None:
        with self._counter_lock:
            self._counters[name] += n

    def set_gauges(self, values: dict[str, int]) -> None:
        """Set counters to absolute values (figures owned by a core, mirrored into status)."""
        with self._counter_lock:
            for k, v in values.items():  # not Counter.update(): that would add
                self._counters[k] = int(v)

    def counters(self) -> dict[str, int]:
        with self._counter_lock:
            return dict(self._counters)

    def set_state(self, state: ServiceState, detail: str = "", **fields: Any) -> None:
        """``fields``: typed ServiceStatus fields (e.g. ``bridge_phase``); a change publishes."""
        changed = state is not self.state or any(
            self.status_fields.get(k) != v for k, v in fields.items()
        )
        # A detail that counts (e.g. "held 3 s (it clears 0.12 of 1.50 m/s)") changes every
        # tick: say it at most once a second; the periodic status says one held back.
        if (detail != self._said_detail
                and time.monotonic() - self._detail_said_mono_s >= DETAIL_PERIOD_S):
            changed = True
        self.state, self.detail = state, detail
        self.status_fields.update(fields)
        if changed:
            self._say_state(fields)
            self._publish_status()

    def _say_state(self, fields: dict[str, Any]) -> None:
        """Log the state, with the typed fields of this change and the detail."""
        detail = self.detail
        self._said_detail, self._detail_said_mono_s = detail, time.monotonic()
        said = [f"{k}={v}" for k, v in fields.items()]
        self.log.info("state %s", " ".join([self.state.value, *said, detail]).rstrip())

    def _publish_status(self) -> None:
        if self._session is None:
            return
        self._status_seq += 1
        try:
            self._status_pub.put(
                ServiceStatus(
                    stamp=time.time(),
                    seq=self._status_seq,
                    service=self.service,
                    instance=self.instance,
                    state=self.state,
                    detail=self.detail[:1024],
                    uptime_s=time.monotonic() - self._started_mono_s,
                    counters=self.counters(),
                    **self.status_fields,
                )
            )
        except Exception as exc:  # status is best effort; the service goes on
            log.warning("status publish failed: %s", exc)

    def _status_loop(self) -> None:
        while not self.stop_event.wait(self.settings.status_period_s):
            if self.detail != self._said_detail:
                # a detail set_state held back: said with the typed fields that are words
                self._say_state({k: v for k, v in self.status_fields.items()
                                 if isinstance(v, str | int | float)})
            self._publish_status()

    # ---- zenoh entities --------------------------------------------------------------------

    def _track(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    @overload
    def publisher(self, key: Topic[M], *, signed: bool = False) -> TypedPublisher[M]: ...
    @overload
    def publisher(self, key: str, model: type[M], *, signed: bool = False) -> TypedPublisher[M]: ...
    def publisher(
        self, key: str | Topic[M], model: type[M] | None = None, *, signed: bool = False
    ) -> TypedPublisher[M]:
        """A publisher of one topic (or of ``key`` with ``model``, the older form).

        ``signed``: tag every sample with the command key (when one is configured)."""
        key_s, model_t = _key_and_model(key, model)
        signer = self.signer if signed else None
        return self._track(TypedPublisher(self.session, key_s, model_t, self.faults, signer))

    def publish(self, topic: Topic[M], message: M, *, signed: bool = False) -> None:
        """Put ``message`` on ``topic`` (its publisher is declared on first use and kept)."""
        topic.check(message)
        publisher = self._topic_publishers.get((topic.key, signed))
        if publisher is None:
            publisher = self.publisher(topic, signed=signed)
            self._topic_publishers[(topic.key, signed)] = publisher
        publisher.put(message)

    @overload
    def subscribe(
        self,
        key: Topic[M],
        model: Callable[[M, str], None],
        /,
        *,
        authenticated: bool = False,
    ) -> None: ...
    @overload
    def subscribe(
        self,
        key: str,
        model: type[M],
        on_message: Callable[[M, str], None],
        *,
        authenticated: bool = False,
    ) -> None: ...
    def subscribe(
        self,
        key: str | Topic[M],
        model: type[M] | Callable[[M, str], None],
        on_message: Callable[[M, str], None] | None = None,
        *,
        authenticated: bool = False,
    ) -> None:
        """Decode samples on a topic (or ``key`` as ``model``) and hand each good one to
        ``on_message``: ``subscribe(topic, on_message)`` or ``subscribe(key, model, on_message)``.

        ``on_message(message, key)`` runs on a zenoh thread: it must be quick (store, signal).
        ``authenticated``: with a command key configured, refuse samples without a valid tag.
        """
        if isinstance(key, Topic):
            if on_message is not None:
                raise TypeError("subscribe(topic, on_message): the topic names the model")
            handler: Callable[[M, str], None] = model  # type: ignore[assignment]
            self._subscribe(key.key, key.model, handler, authenticated=authenticated)
            return
        if on_message is None or not isinstance(model, type):
            raise TypeError(f"subscribe({key!r}, model, on_message): takes a model and a handler")
        self._subscribe(key, model, on_message, authenticated=authenticated)

    def _subscribe(
        self,
        key: str,
        model: type[M],
        on_message: Callable[[M, str], None],
        *,
        authenticated: bool,
    ) -> None:
        counter_prefix = f"rx.{model.SCHEMA_NAME}"

        signer = self.signer if authenticated else None

        def _callback(sample: zenoh.Sample) -> None:
            if signer is not None:
                attachment = sample.attachment
                tag = attachment.to_bytes() if attachment is not None else None
                if not signer.verify(model.schema_id(), sample.payload.to_bytes(), tag):
                    self.count(f"{counter_prefix}.unauthenticated")
                    self._bad_payload_log.warning(
                        "auth",
                        "unauthenticated %s on %s refused",
                        model.SCHEMA_NAME,
                        sample.key_expr,
                    )
                    return
            try:
                message = decode(sample.payload.to_bytes(), model, encoding=str(sample.encoding))
            except PayloadError as exc:
                self.count(f"{counter_prefix}.rejected")
                self.count(f"rejected.{exc.kind.value}")
                self._bad_payload_log.warning(
                    str(sample.key_expr), "rejected payload on %s: %s", sample.key_expr, exc
                )
                return
            except Exception as exc:  # never raise into zenoh's thread
                self.count(f"{counter_prefix}.error")
                self._bad_payload_log.warning("decode", "decode crashed: %r", exc)
                return
            self.count(f"{counter_prefix}.ok")
            try:
                on_message(message, str(sample.key_expr))
            except Exception as exc:
                self.count(f"{counter_prefix}.handler_error")
                self._bad_payload_log.error("handler", "handler failed on %s: %r", key, exc)

        self._track(self.session.declare_subscriber(key, _callback))

    @overload
    def mailbox(self, key: Topic[M], *, authenticated: bool = False) -> Mailbox[M]: ...
    @overload
    def mailbox(self, key: str, model: type[M], *, authenticated: bool = False) -> Mailbox[M]: ...
    def mailbox(
        self, key: str | Topic[M], model: type[M] | None = None, *, authenticated: bool = False
    ) -> Mailbox[M]:
        """Newest sample of a topic (or of ``key`` as ``model``), by stamp."""
        key_s, model_t = _key_and_model(key, model)
        box: Mailbox[M] = Mailbox()
        self._subscribe(key_s, model_t, lambda msg, _key: box.put(msg), authenticated=authenticated)
        return box

    @overload
    def inbox(self, key: Topic[M], *, maxlen: int = 1024) -> Inbox[M]: ...
    @overload
    def inbox(self, key: str, model: type[M], maxlen: int = 1024) -> Inbox[M]: ...
    def inbox(
        self, key: str | Topic[M], model: type[M] | None = None, maxlen: int = 1024
    ) -> Inbox[M]:
        """Every sample of a topic (or of ``key`` as ``model``) in a bounded FIFO."""
        key_s, model_t = _key_and_model(key, model)
        box: Inbox[M] = Inbox(maxlen)
        self._subscribe(key_s, model_t, lambda msg, _key: box.put(msg), authenticated=False)
        return box

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        def _callback(query: zenoh.Query) -> None:
            try:
                handler(query)
            except Exception as exc:
                self.count("query.handler_error")
                self._bad_payload_log.error("query", "query handler failed: %r", exc)

        self._track(self.session.declare_queryable(key, _callback))

    def liveliness_subscriber(
        self, key: str, on_change: Callable[[str, bool], None], *, history: bool = True
    ) -> None:
        def _callback(sample: zenoh.Sample) -> None:
            try:
                on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:
                self._bad_payload_log.error("liveliness", "liveliness handler failed: %r", exc)

        self._track(self.session.liveliness().declare_subscriber(key, _callback, history=history))

    # ---- loops -----------------------------------------------------------------------------

    def every(self, rate_hz: float) -> Iterator[Tick]:
        """Yield at a fixed rate until stopped; ticks that fall a whole period behind are
        skipped (and counted as ``ticks.missed``) rather than bunched up."""
        period_s = 1.0 / rate_hz
        next_mono_s = time.monotonic()
        index = 0
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now < next_mono_s:
                if self.stop_event.wait(next_mono_s - now):
                    return
                now = time.monotonic()
            late_s = now - next_mono_s
            if late_s > period_s:
                missed = int(late_s // period_s)
                self.count("ticks.missed", missed)
                next_mono_s += missed * period_s
            yield Tick(index=index, now_mono_s=now, late_s=now - next_mono_s)
            index += 1
            next_mono_s += period_s

    def triggered(self, event: threading.Event, deadline_hz: float) -> Iterator[Tick]:
        """Yield as soon as ``event`` is set (a new input: the event-driven path), and at the
        latest ``1/deadline_hz`` after the previous yield without one (a keep-alive). The event
        is cleared before each yield, so an input arriving while the caller works wakes the
        next iteration at once; deadlines missed by whole periods count as ``ticks.missed``."""
        period_s = 1.0 / deadline_hz
        last_mono_s = time.monotonic() - period_s
        index = 0
        while not self.stop_event.is_set():
            deadline_mono_s = last_mono_s + period_s
            wait_s = deadline_mono_s - time.monotonic()
            if wait_s > 0.0:
                event.wait(wait_s)
            if self.stop_event.is_set():
                return
            event.clear()
            now = time.monotonic()
            late_s = max(0.0, now - deadline_mono_s)
            if late_s > period_s:
                self.count("ticks.missed", int(late_s // period_s))
            yield Tick(index=index, now_mono_s=now, late_s=late_s)
            index += 1
            last_mono_s = now

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s``; True if the service is stopping."""
        return self.stop_event.wait(timeout_s)
