"""Service runtime with real processes: messages cross between processes over zenoh, a killed
process's liveliness token goes at once, a frozen one's within its lease, SIGTERM stops a
service within 1 s with its session closed."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import zenoh

from schemas import Keys, ServiceState, ServiceStatus, decode
from tests.support import Collector, ServiceProcess, wait_for

KEYS = Keys()


def _service(tmp_path: Path, endpoint: str, instance: str, lease_ms: int = 1000) -> ServiceProcess:
    # The router service run as a plain peer is the smallest real service there is.
    return ServiceProcess(
        ["service", "router", "--zenoh-mode", "peer", "--listen", "tcp/127.0.0.1:0",
         "--connect", endpoint, "--instance", instance, "--lease-ms", str(lease_ms)],
        tmp_path / f"{instance}.log",
    )


def _watch_alive(session: zenoh.Session) -> tuple[Collector, object]:
    events = Collector()
    sub = session.liveliness().declare_subscriber(
        KEYS.alive("*", "*"),
        lambda s: events.add((str(s.key_expr), s.kind == zenoh.SampleKind.PUT, time.monotonic())),
        history=True,
    )
    return events, sub


def test_that_two_processes_exchange_messages_over_zenoh(tmp_path: Path, zenoh_endpoint: str) -> None:
    with _service(tmp_path, zenoh_endpoint, "pub-1") as publisher, ServiceProcess(
        ["echo", KEYS.status("system", "router"), "--count", "2", "--timeout", "20",
         "--connect", zenoh_endpoint],
        tmp_path / "echo.log",
    ) as echo:
        rc = echo.proc.wait(30)
        lines = [json.loads(line) for line in echo.log_text().splitlines() if line.startswith("{")]
        assert rc == 0, echo.log_text()
        assert len(lines) >= 2
        assert all(line["schema"] == ServiceStatus.schema_id() for line in lines)
        assert {line["instance"] for line in lines} == {"pub-1"}
        publisher.terminate()


def test_that_a_service_publishes_status_and_stops_within_one_second_on_sigterm(
    tmp_path: Path, zsession: zenoh.Session, zenoh_endpoint: str
) -> None:
    statuses = Collector()
    sub = zsession.declare_subscriber(
        KEYS.status("*", "*"), lambda s: statuses.add(decode(s.payload.to_bytes(), ServiceStatus))
    )
    with _service(tmp_path, zenoh_endpoint, "svc-term") as proc:
        wait_for(lambda: any(s.state is ServiceState.OK for s in statuses.snapshot()), 15,
                 "an OK status")
        rc, took_s = proc.terminate(timeout_s=5)
        assert rc == 0, proc.log_text()
        assert took_s < 1.0, f"SIGTERM took {took_s:.2f} s"
        wait_for(lambda: any(s.state is ServiceState.STOPPING for s in statuses.snapshot()), 2,
                 "a STOPPING status")
        assert "stopped" in proc.log_text()
    sub.undeclare()


def test_that_a_killed_process_liveliness_token_disappears(
    tmp_path: Path, zsession: zenoh.Session, zenoh_endpoint: str
) -> None:
    events, sub = _watch_alive(zsession)
    key = KEYS.alive("router", "svc-kill")
    with _service(tmp_path, zenoh_endpoint, "svc-kill") as proc:
        wait_for(lambda: any(k == key and up for k, up, _ in events.snapshot()), 15, "token up")
        t_kill = time.monotonic()
        proc.proc.send_signal(signal.SIGKILL)
        gone = wait_for(
            lambda: [t for k, up, t in events.snapshot() if k == key and not up], 5, "token gone"
        )
        assert gone[0] - t_kill < 1.0
    sub.undeclare()  # type: ignore[attr-defined]


def test_that_a_frozen_process_liveliness_token_disappears_within_its_lease(
    tmp_path: Path, zsession: zenoh.Session, zenoh_endpoint: str
) -> None:
    events, sub = _watch_alive(zsession)
    key = KEYS.alive("router", "svc-frozen")
    with _service(tmp_path, zenoh_endpoint, "svc-frozen", lease_ms=1000) as proc:
        wait_for(lambda: any(k == key and up for k, up, _ in events.snapshot()), 15, "token up")
        t_stop = time.monotonic()
        proc.signal(signal.SIGSTOP)
        try:
            gone = wait_for(
                lambda: [t for k, up, t in events.snapshot() if k == key and not up], 6,
                "token of the frozen process gone",
            )
            assert gone[0] - t_stop < 2.5, f"took {gone[0] - t_stop:.2f} s"
        finally:
            proc.signal(signal.SIGCONT)
    sub.undeclare()  # type: ignore[attr-defined]
