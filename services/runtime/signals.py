"""SIGTERM / SIGINT handling that cannot deadlock the process it is meant to stop.

A Python signal handler runs in the main thread between two bytecodes, and that thread may
hold a lock at that moment: ``threading.Event.wait()`` re-takes its condition's lock before it
returns. A handler that then calls ``set()`` on the same event waits for a lock its own thread
holds, forever. CI saw exactly that: a localisation service, its main thread in
``stop_event.wait()``, logged "signal SIGTERM: stopping" and never exited.

So nothing here takes a Python lock in the handler: the pipe's write end is the process's
wake-up fd (``signal.set_wakeup_fd``), to which CPython's C-level handler writes the signal's
number the moment it arrives, and the Python handler does nothing. A watcher thread reads the
pipe and does the real work (log, set the stop event, anything else) as an ordinary thread,
where taking a lock is safe. The wake-up fd also stops a main thread blocked in native code
that releases the GIL and does not return on a signal (a zenoh call, say), where a Python
handler would wait for the call to end. Where another wake-up fd is already set (an asyncio
loop's), the Python handler writes the byte instead.
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import signal
import threading
from collections.abc import Callable, Iterable
from types import FrameType, TracebackType

STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)
# A stop still running this long after the signal prints every thread's stack (faulthandler):
# below the launcher's (and compose's) 3 s grace period, so the stacks are out before SIGKILL.
STOP_STACK_DUMP_S = 2.0

log = logging.getLogger(__name__)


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
        self._write_fd = -1
        self._thread: threading.Thread | None = None
        self._wakeup_fd_is_ours = False

    def __enter__(self) -> SignalWatcher:
        if threading.current_thread() is not threading.main_thread():
            raise RuntimeError("signal handlers can only be installed from the main thread")
        read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)  # a full pipe drops a signal, never blocks
        # The thread owns the read end (a local: a closed fd's number may be reused).
        self._thread = threading.Thread(target=self._watch, args=(read_fd,), name=self._name,
                                        daemon=True)
        self._thread.start()
        previous_wakeup_fd = signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
        self._wakeup_fd_is_ours = previous_wakeup_fd == -1
        if not self._wakeup_fd_is_ours:  # someone's (an asyncio loop): theirs stays
            signal.set_wakeup_fd(previous_wakeup_fd)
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
            if previous is not None:  # None: installed from C, cannot be put back from Python
                signal.signal(sig, previous)  # type: ignore[arg-type]
        self._previous.clear()
        if self._wakeup_fd_is_ours:  # before the close: the C handler must not write to it
            current = signal.set_wakeup_fd(-1)
            if current != self._write_fd:  # set by someone since: theirs stays
                signal.set_wakeup_fd(current)
            self._wakeup_fd_is_ours = False
        write_fd, self._write_fd = self._write_fd, -1
        with contextlib.suppress(OSError):
            os.close(write_fd)  # the watcher reads EOF, ends and closes the read end
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None

    def _handler(self, signum: int, _frame: FrameType | None) -> None:
        if self._wakeup_fd_is_ours:
            # Still ours (an asyncio handler added since may have taken it, or reset it)?
            current = signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
            if current == self._write_fd:
                return  # the C-level handler has written the byte already
            if current != -1:  # theirs now: it stays, and this byte is ours to write
                signal.set_wakeup_fd(current)
                self._wakeup_fd_is_ours = False
        # Only os.write here: it takes no Python lock (see the module docstring).
        with contextlib.suppress(OSError):  # pipe full (hundreds of signals) or closed
            os.write(self._write_fd, bytes([signum]))

    def _watch(self, read_fd: int) -> None:
        try:
            while data := os.read(read_fd, 64):  # b"": the write end closed
                for signum in data:
                    if signum not in self._signals:  # the wake-up fd gets every signal
                        continue
                    try:
                        self._on_signal(signal.Signals(signum))
                    except Exception:  # the next signal must still get through
                        log.exception("signal %d: the handler failed", signum)
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                os.close(read_fd)


def stop_and_name_a_hang(stop: threading.Event, sig: signal.Signals,
                         logger: logging.Logger) -> None:
    """A service's answer to a stop signal (on the watcher's thread): set ``stop``, say so,
    and on the first signal arm ``faulthandler`` to print every thread's stack if the stop
    is still running after ``STOP_STACK_DUMP_S`` (a repeated Ctrl-C must not push it back).
    The caller cancels it (``faulthandler.cancel_dump_traceback_later``) once it has stopped."""
    first = not stop.is_set()
    stop.set()
    logger.info("signal %s: stopping", sig.name)
    if first:
        faulthandler.dump_traceback_later(STOP_STACK_DUMP_S, exit=False)


def stop_on_signals(stop: threading.Event) -> SignalWatcher:
    """The common case: SIGINT or SIGTERM sets ``stop``."""
    return SignalWatcher(lambda _sig: stop.set())


def install_stop_signals(stop: threading.Event) -> SignalWatcher:
    """For a process's ``main`` that runs until it exits: ``stop_on_signals``, left installed."""
    watcher = stop_on_signals(stop)
    watcher.__enter__()
    return watcher
