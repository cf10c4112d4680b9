"""A service's startup objects are frozen out of the garbage collector's walks
(services/runtime/service.py, ``freeze_startup_objects``): a full collection in a flight
must not walk the ~120 000 objects the imports and the warm-up built.

In a child process of its own (freezing is for the life of a process), with the safety
filter's imports and warm-up, a real zenoh session (a lone peer on loopback).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

_CHILD = textwrap.dedent("""
    import gc, time
    from services.runtime import RuntimeSettings
    from services.runtime.service import ServiceRuntime
    from services.safety_filter.config import FilterConfig
    from services.safety_filter.service import warm_up

    warm_up(FilterConfig(), time.time())
    before = gc.get_freeze_count()
    settings = RuntimeSettings.model_validate(
        {"zenoh": {"mode": "peer", "connect": [], "listen": ["tcp/127.0.0.1:0"]}})
    with ServiceRuntime("gc-test", settings, install_signals=False):
        print(before, gc.get_freeze_count(), len(gc.get_objects()))
""")


def test_that_a_service_freezes_what_it_built_at_start() -> None:
    proc = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    before, frozen, still_tracked = (int(v) for v in proc.stdout.split()[-3:])
    assert before == 0, f"{before} objects frozen before the runtime started"
    # the filter's imports and warm-up build ~120 000 objects: frozen, bar what the runtime's
    # own threads and session made after the freeze
    assert frozen > 50_000, f"only {frozen} objects frozen"
    assert still_tracked < frozen // 10, f"{still_tracked} objects still walked, {frozen} frozen"
