"""Helpers for tests that start real processes and open real zenoh sessions on loopback."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import zenoh

from schemas import (
    FilterStatus,
    Keys,
    NominalLaw,
    SafeCommand,
    SolverOutcome,
    VelocityCommand,
    decode,
    encode,
    encoding_for,
)
from services.runtime.zenoh_config import size_zenoh_runtime

REPO = Path(__file__).resolve().parents[2]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def zenoh_config(connect: Sequence[str] = (), listen: Sequence[str] = ("tcp/127.0.0.1:0",),
                 mode: str = "peer", lease_ms: int = 1000) -> zenoh.Config:
    size_zenoh_runtime()  # the tests' sessions run on the runtime the services' do
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(lease_ms))
    return conf


def wait_for(predicate: Callable[[], Any], timeout_s: float, what: str, poll_s: float = 0.02) -> Any:
    """Poll ``predicate`` until truthy; fail with ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}")
        time.sleep(poll_s)


class ServiceProcess:
    """A real child process (``python -m services.cli ...``) with its log in a file."""

    def __init__(self, args: Sequence[str], log_path: Path, env: dict[str, str] | None = None,
                 module: str = "services.cli") -> None:
        self.args = list(args)
        self.log_path = log_path
        self._log = log_path.open("wb")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, *self.args],
            stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            cwd=REPO, env=full_env, start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    def terminate(self, timeout_s: float = 5.0) -> tuple[int | None, float]:
        """SIGTERM and wait; returns (exit code or None if it had to be killed, seconds)."""
        if self.proc.poll() is not None:
            return self.proc.returncode, 0.0
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGCONT)
        self.proc.terminate()
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return None, time.monotonic() - t0
        return rc, time.monotonic() - t0

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def close(self) -> None:
        self.kill()
        self._log.close()

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Collector:
    """Thread-safe list filled from a zenoh callback, with an event per arrival."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._lock = threading.Lock()
        self.event = threading.Event()

    def add(self, item: Any) -> None:
        with self._lock:
            self.items.append(item)
        self.event.set()

    def snapshot(self) -> list[Any]:
        with self._lock:
            return list(self.items)


class TakeoffClearance:
    """Stand-in for the safety filter during take-off, for tests that fly the bridge without
    one: each ``cmd/takeoff`` request the bridge publishes is answered at once on ``cmd/safe``
    with the climb passed through (``nominal_law`` TAKEOFF), tagged by ``signer`` if given.

    ``answer=False``: only keep the newest request (a test publisher answers it itself, see
    :meth:`fresh_request`), so that one publisher owns ``cmd/safe``.
    """

    def __init__(self, session: zenoh.Session, follower: str = "follower", *,
                 signer: Any = None, answer: bool = True) -> None:
        keys = Keys()
        self._signer = signer
        self._answer = answer
        self._lock = threading.Lock()
        self._latest: VelocityCommand | None = None
        self._seq = 0
        self._pub = session.declare_publisher(keys.cmd_safe(follower),
                                              encoding=encoding_for(SafeCommand))
        self._sub = session.declare_subscriber(keys.cmd_takeoff(follower), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        request = decode(sample.payload.to_bytes(), VelocityCommand)
        with self._lock:
            self._latest = request
        if self._answer:
            self.put(self.answer_to(request, seq=None))

    def fresh_request(self, max_age_s: float = 0.3) -> VelocityCommand | None:
        with self._lock:
            r = self._latest
        return r if r is not None and time.time() - r.stamp <= max_age_s else None

    def answer_to(self, request: VelocityCommand, seq: int | None) -> SafeCommand:
        if seq is None:
            self._seq += 1
            seq = self._seq
        now = time.time()
        return SafeCommand(
            stamp=now, seq=seq, follower=request.follower,
            velocity_ned_mps=request.velocity_ned_mps,
            desired_velocity_ned_mps=request.velocity_ned_mps, nominal_law=NominalLaw.TAKEOFF,
            filter_mode="aware", status=FilterStatus.UNCHANGED, h_m=10.0,
            solver_status=SolverOutcome.OK, solve_time_us=0.0, input_stamp=request.stamp,
            valid_for_s=0.3,
        )

    def put(self, cmd: SafeCommand) -> None:
        payload = encode(cmd)
        tag = self._signer.tag(SafeCommand.schema_id(), payload) if self._signer else None
        self._pub.put(payload, attachment=tag)

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()
