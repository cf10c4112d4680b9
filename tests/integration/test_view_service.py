"""`safefollow view` as a real process on a real zenoh router: bad payloads on the keys it
reads do not stop it, valid ones reach a real Foxglove WebSocket client, and it puts nothing
on zenoh (the test's own subscriber to everything sees only what the test put)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
import zenoh

from schemas import encode, encoding_for
from schemas.models import FilterStatus, SafeCommand, SolverOutcome, VehicleState
from tests.support import ServiceProcess, free_port, wait_for
from tests.support.foxglove_ws import collect

pytestmark = pytest.mark.integration

PREFIX = "viewsvc"


def test_that_the_view_survives_bad_payloads_serves_good_ones_and_puts_nothing_on_zenoh(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session
) -> None:
    seen: list[str] = []
    spy = zsession.declare_subscriber("**", lambda s: seen.append(str(s.key_expr)))
    port = free_port()
    with ServiceProcess(["view", "--connect", zenoh_endpoint, "--prefix", PREFIX,
                         "--port", str(port)], tmp_path / "view.log") as view:
        wait_for(lambda: "serving ws://" in view.log_text(), 30, "the view to serve")
        time.sleep(1.0)  # its subscriber reaches the router
        stop = threading.Event()
        put: list[str] = []

        def feed() -> None:
            k = 0
            while not stop.is_set():
                t = time.time()
                for key in (f"{PREFIX}/follower/truth", f"{PREFIX}/follower/cmd/safe"):
                    zsession.put(key, b"\x93\x01garbage")  # never decodes
                    put.append(key)
                truths = [("target", 6.0 + 0.01 * k), ("follower", 0.01 * k)]
                for vehicle, north in truths:
                    m = VehicleState(stamp=t, seq=k, vehicle=vehicle, source="sim",
                                     position_ned_m=(north, 0.0, -10.0),
                                     velocity_ned_mps=(1.0, 0.0, 0.0))
                    key = f"{PREFIX}/{vehicle}/truth"
                    zsession.put(key, encode(m), encoding=encoding_for(VehicleState))
                    put.append(key)
                c = SafeCommand(stamp=t, seq=k, follower="follower",
                                velocity_ned_mps=(1.0, 0.0, 0.0),
                                desired_velocity_ned_mps=(1.0, 0.0, 0.0), filter_mode="aware",
                                status=FilterStatus.UNCHANGED, h_m=3.0, solver_status=SolverOutcome.OK,
                                solve_time_us=50.0, input_stamp=t)
                zsession.put(f"{PREFIX}/follower/cmd/safe", encode(c),
                             encoding=encoding_for(SafeCommand))
                put.append(f"{PREFIX}/follower/cmd/safe")
                k += 1
                stop.wait(0.02)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            got = collect(f"ws://127.0.0.1:{port}", {"/view/scene", "/view/filter"}, 60.0,
                          until=lambda g: len(g.messages.get("/view/filter", [])) >= 30
                          and len(g.messages.get("/view/scene", [])) >= 10)
        finally:
            stop.set()
            feeder.join(5)
        assert view.proc.poll() is None, view.log_text()[-2000:]
        rc, _ = view.terminate()
        log = view.log_text()
    spy.undeclare()
    rows = [m for _, m in got.messages["/view/filter"]]
    assert len(rows) >= 30 and all(r["status"] == "unchanged" for r in rows)
    assert all(abs(r["distance_m"] - 6.0) < 1e-6 for r in rows if "distance_m" in r)
    assert len(got.messages["/view/scene"]) >= 10
    assert rc == 0, log[-2000:]
    assert "undecodable sample" in log
    # Everything on zenoh under any key came from the test itself.
    assert seen and set(seen) <= set(put), set(seen) - set(put)
