"""SIGTERM / SIGINT handling that cannot deadlock the process it is meant to stop.

A Python signal handler runs in the main thread between two bytecodes, and that thread may
hold a lock at that moment: ``threading.Event.wait()`` re-takes its condition's lock before it
returns. A handler that then calls ``set()`` on the same event waits for a lock its own thread
holds, forever. CI saw exactly that: a localisation service, its main thread in
``stop_event.wait()``, logged "signal SIGTERM: stopping" and never exited.

So the handler here takes no Python lock: it writes the signal number to a pipe
(``os.write``) and returns. A watcher thread reads the pipe and does the real work (log,
set the stop event, anything else) as an ordinary thread, where taking a lock is safe.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterable
from types import FrameType, TracebackType

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)
_WAKE_TO_CLOSE = 0  # not a signal number: tells the watcher thread to end


class SignalWatcher:
    """Calls ``on_signal(sig)`` on its own thread for each signal received.

    Use it as a context manager in the main thread: on entry it installs the handlers, on exit
    it restores the previous ones and ends the thread. ``on_signal`` runs once per signal, in
    order; a second SIGINT arrives as a second call (e.g. "stop waiting for the landing").
    """

    def __init__(
        self,
        on_signal: Callable[[signal.Signals], None],
        signals: Iterable[signal.Signals] = STOP_SIGNALS,
        name: str = "signals",
    ) -> None:
        self._on_signal = on_signal
        self._signals = tuple(signals)
        self._name = name
        self._previous: dict[signal.Signals, object] = {}
        self._read_fd = -1
        self._write_fd = -1
        self._thread: threading.Thread | None = None

    def __enter__(self) -> SignalWatcher:
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("signal handlers can only be installed from the main thread")
        self._read_fd, self._write_fd = os.pipe()
        self._thread = threading.Thread(target=self._watch, name=self._name, daemon=True)
        self._thread.start()
        for sig in self._signals:
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)  # type: ignore[arg-type]
        self._previous.clear()
        if self._thread is not None:
            with contextlib.suppress(OSError):
                os.write(self._write_fd, bytes([_WAKE_TO_CLOSE]))
            self._thread.join(timeout=1.0)
            self._thread = None
        for fd in (self._read_fd, self._write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._read_fd = self._write_fd = -1

    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        # Only os.write here: it takes no Python lock (see the module docstring).
        with contextlib.suppress(OSError):  # pipe full (hundreds of signals) or closed
            os.write(self._write_fd, bytes([signum]))

    def _watch(self) -> None:
        while True:
            try:
                data = os.read(self._read_fd, 64)
            except OSError:
                return
            for signum in data:
                if signum == _WAKE_TO_CLOSE:
                    return
                self._on_signal(signal.Signals(signum))
            if not data:
                return


def stop_on_signals(stop: threading.Event) -> SignalWatcher:
    """The common case: SIGINT or SIGTERM sets ``stop``."""
    return SignalWatcher(lambda _sig: stop.set())


def install_stop_signals(stop: threading.Event) -> SignalWatcher:
    """For a process's ``main`` that runs until it exits: ``stop_on_signals``, left installed."""
    watcher = stop_on_signals(stop)
    watcher.__enter__()
    return watcher
