"""The event-driven loop (``ServiceRuntime.triggered``) the bridge runs: an input wakes it at
once, and without inputs it still yields at its deadline rate (PX4's offboard keep-alive)."""

from __future__ import annotations

import threading
import time

from services.runtime import RuntimeSettings, ServiceRuntime, ZenohSettings


def _runtime(endpoint: str) -> ServiceRuntime:
    settings = RuntimeSettings(
        instance="triggered",
        zenoh=ZenohSettings(listen=("tcp/127.0.0.1:0",), connect=(endpoint,)),
    )
    return ServiceRuntime("triggered-test", settings, install_signals=False)


def test_that_an_input_wakes_the_loop_long_before_its_deadline(zenoh_endpoint: str) -> None:
    event = threading.Event()
    with _runtime(zenoh_endpoint) as rt:
        ticks = rt.triggered(event, deadline_hz=0.2)  # a 5 s deadline
        first = next(ticks)  # the first yield is immediate (nothing sent yet)
        set_at = time.monotonic() + 0.05
        threading.Timer(0.05, event.set).start()
        woken = next(ticks)
        # woken by the event, not by the 5 s deadline (lenient for a loaded machine)
        assert woken.now_mono_s - set_at < 2.0, woken.now_mono_s - set_at
        assert woken.index == first.index + 1 and woken.late_s == 0.0
        assert not event.is_set()  # cleared before the yield: the next input wakes it again


def test_that_without_inputs_the_loop_keeps_its_deadline_rate(zenoh_endpoint: str) -> None:
    event = threading.Event()
    with _runtime(zenoh_endpoint) as rt:
        t0 = time.monotonic()
        n = 0
        for tick in rt.triggered(event, deadline_hz=20.0):
            n += 1
            if tick.now_mono_s - t0 >= 1.0:
                break
        # 20 Hz for 1 s: ~21 yields; fewer than 5 would be a loop waiting for inputs only,
        # more than 40 one that spins
        assert 5 <= n <= 40, n
