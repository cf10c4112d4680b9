"""SIGTERM must stop a process even when it lands while the main thread holds a lock.

The CI failure this guards against: a service's main thread sat in ``stop_event.wait()``; the
SIGTERM handler ran inside that call, just after ``Condition.wait`` had re-taken the event's
lock, and called ``stop_event.set()``, which waits for that same lock: the process never
exited. Here the lock is held on purpose when the signal is delivered, so the old handler
deadlocks every time, not one run in a hundred.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.fast

EXIT_LIMIT_S = 10.0

# The child holds stop's condition lock while SIGTERM is delivered to itself; the handler runs
# at the next bytecode, lock still held. It must then stop within the limit, exit code 0.
_HOLD_THE_LOCK = """
import os, signal, threading
stop = threading.Event()
{install}
with stop._cond:  # what Event.wait() holds when it re-takes its lock
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(1000):  # bytecodes for the handler to run in, lock held
        pass
if not stop.wait(5.0):
    raise SystemExit("the signal never set the stop event")
print("stopped")
"""


def _run_code(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=EXIT_LIMIT_S)


def _run(install: str) -> subprocess.CompletedProcess[str]:
    return _run_code(textwrap.dedent(_HOLD_THE_LOCK).format(install=install))


def test_that_the_watcher_stops_a_process_whose_main_thread_holds_the_lock() -> None:
    done = _run("from services.runtime.signals import install_stop_signals\n"
                "install_stop_signals(stop)")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "stopped"


def test_that_the_naive_handler_deadlocks_there_which_is_why_the_watcher_exists() -> None:
    # The control: the handler every service used to have. If this stops deadlocking (a
    # CPython change), the test above no longer proves anything and should be rethought.
    with pytest.raises(subprocess.TimeoutExpired):
        subprocess.run(
            [sys.executable, "-c", textwrap.dedent(_HOLD_THE_LOCK).format(
                install="signal.signal(signal.SIGTERM, lambda *_: stop.set())")],
            capture_output=True, text=True, timeout=3.0,
        )


def test_that_a_service_runtime_stops_on_sigterm_with_the_lock_held() -> None:
    # The real shell, with a real (peer, loopback-free) zenoh session, in its own process.
    install = textwrap.dedent("""
        from services.runtime.config import RuntimeSettings
        from services.runtime.service import ServiceRuntime
        settings = RuntimeSettings.model_validate(
            {"zenoh": {"mode": "peer", "connect": [], "listen": ["tcp/127.0.0.1:0"]}})
        rt = ServiceRuntime("signaltest", settings).__enter__()
        stop = rt.stop_event
    """)
    code = textwrap.dedent(_HOLD_THE_LOCK).format(install=install) + "rt._close()\n"
    done = _run_code(code)
    assert done.returncode == 0, done.stderr
    assert "stopped" in done.stdout
    assert "signal SIGTERM: stopping" in done.stderr, done.stderr


def test_that_a_second_signal_is_a_second_call_and_exit_restores_the_handlers() -> None:
    code = textwrap.dedent("""
        import os, signal, threading, time
        from services.runtime.signals import SignalWatcher
        seen = []
        both = threading.Event()
        def on(sig):
            seen.append(sig.name)
            if len(seen) == 2:
                both.set()
        before = signal.getsignal(signal.SIGINT)
        with SignalWatcher(on):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            os.kill(os.getpid(), signal.SIGTERM)
            assert both.wait(5.0), seen
        assert signal.getsignal(signal.SIGINT) is before
        print(",".join(seen))
    """)
    done = _run_code(code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "SIGINT,SIGTERM"


def test_that_a_failing_callback_does_not_swallow_the_next_signal() -> None:
    code = textwrap.dedent("""
        import os, signal, threading
        from services.runtime.signals import SignalWatcher
        calls = []
        second = threading.Event()
        def on(sig):
            calls.append(sig.name)
            if len(calls) == 1:
                raise RuntimeError("the first handler call fails")
            second.set()
        with SignalWatcher(on):
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
            assert second.wait(5.0), calls
        print(len(calls))
    """)
    done = _run_code(code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "2"
    assert "the handler failed" in done.stderr  # said, not hidden


def test_that_a_main_thread_blocked_in_native_code_is_still_told_to_stop() -> None:
    # libc's system() releases the GIL (ctypes) and waits for its child through any signal;
    # a Python-level handler would run only after it returns (3 s), the wake-up fd at once.
    code = textwrap.dedent("""
        import ctypes, os, signal, threading, time
        from services.runtime.signals import SignalWatcher
        t0 = time.monotonic()
        told = []
        def on(sig):
            told.append(time.monotonic() - t0)
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGTERM)).start()
        with SignalWatcher(on):
            ctypes.CDLL(None).system(b"sleep 3")
            blocked_s = time.monotonic() - t0
        print(f"{told[0]:.2f} {blocked_s:.2f}")
    """)
    done = _run_code(code)
    assert done.returncode == 0, done.stderr
    told_s, blocked_s = (float(x) for x in done.stdout.split())
    assert blocked_s >= 2.5, done.stdout  # the main thread really was held in native code
    assert told_s < 1.5, done.stdout


def test_that_an_asyncio_loop_taking_the_wakeup_fd_later_loses_no_signal() -> None:
    # asyncio sets its own wake-up fd for add_signal_handler and resets it to -1 on removal:
    # the watcher must notice at the signal, not trust what it found at entry.
    code = textwrap.dedent("""
        import asyncio, os, signal, threading
        from services.runtime.signals import SignalWatcher
        told = threading.Event()
        with SignalWatcher(lambda sig: told.set()):
            loop = asyncio.new_event_loop()
            loop.add_signal_handler(signal.SIGUSR1, lambda: None)
            loop.remove_signal_handler(signal.SIGUSR1)  # the wake-up fd is now -1
            loop.close()
            os.kill(os.getpid(), signal.SIGTERM)
            assert told.wait(5.0), "SIGTERM lost"
        print("ok")
    """)
    done = _run_code(code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"
