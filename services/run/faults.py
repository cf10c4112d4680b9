"""Fault injection for ``safefollow run --fault SPEC`` and ``safefollow fault SPEC``.

SPEC is ``KIND:TARGET@START[+DURATION][=PARAM]``; times in s (``6s``, ``6``) or ms
(``500ms``); START counts from when the target starts its trajectory (``run``) or from now
(``fault``). Kinds:

| kind | target | what happens |
|---|---|---|
| ``kill`` | service | SIGKILL; the launcher restarts it per its restart policy |
| ``freeze`` | service | SIGSTOP, SIGCONT after DURATION (a hung process with stale state) |
| ``dropout`` | source | the source's adapter drops every pose for DURATION |
| ``latency`` | source | the source's poses are held back PARAM (e.g. ``=500ms``) extra |
| ``drop``, ``delay``, | key expr | every service publishing on it drops, delays by |
| ``duplicate``, ``reorder`` | | PARAM, duplicates or jitters its samples |
| ``corrupt`` | key expr | random bytes, wrong schemas and NaN values published on it at 50 Hz |
| ``stale`` | key expr | samples recorded on it 2 s earlier replayed at 50 Hz (old stamps) |

Key expressions are relative to the prefix (``follower/cmd/safe``) or absolute.
"""

from __future__ import annotations

import math
import random
import re
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import zenoh

from schemas import FaultCommand, encode, encoding_for
from schemas.keys import Keys

PROCESS_KINDS = ("kill", "freeze")
SENSING_KINDS = ("dropout", "latency")
MESSAGE_KINDS = ("drop", "delay", "duplicate", "reorder")
INJECT_KINDS = ("corrupt", "stale")
KINDS = PROCESS_KINDS + SENSING_KINDS + MESSAGE_KINDS + INJECT_KINDS
STALE_REPLAY_AGE_S = 2.0
INJECT_RATE_HZ = 50.0

_SPEC = re.compile(
    r"^(?P<kind>[a-z]+):(?P<target>[^@]+)@(?P<start>[0-9.]+(?:ms|s)?)"
    r"(?:\+(?P<dur>[0-9.]+(?:ms|s)?))?(?:=(?P<param>[0-9.]+(?:ms|s)?))?$"
)


class FaultSpecError(ValueError):
    pass


def _seconds(text: str, what: str, spec: str) -> float:
    m = re.fullmatch(r"([0-9]+(?:\.[0-9]+)?)(ms|s)?", text)
    if not m:
        raise FaultSpecError(f"fault {spec!r}: {what} {text!r} is not a time like 6s or 500ms")
    value = float(m.group(1))
    return value / 1000.0 if m.group(2) == "ms" else value


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    target: str
    start_s: float
    duration_s: float
    param_s: float
    text: str

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        m = _SPEC.match(text.strip())
        if not m:
            raise FaultSpecError(
                f"fault {text!r} is not KIND:TARGET@START[+DURATION][=PARAM] "
                "(e.g. kill:safety-filter@6s, freeze:safety-filter@6s+2s, "
                "latency:gps@6s+3s=500ms)"
            )
        kind = m.group("kind")
        if kind not in KINDS:
            raise FaultSpecError(f"fault {text!r}: kind {kind!r} is not one of {', '.join(KINDS)}")
        duration = _seconds(m.group("dur"), "duration", text) if m.group("dur") else 0.0
        param = _seconds(m.group("param"), "parameter", text) if m.group("param") else 0.0
        if (
            kind in ("freeze", "dropout", "latency", *MESSAGE_KINDS, *INJECT_KINDS)
            and duration <= 0
        ):
            raise FaultSpecError(f"fault {text!r}: {kind} needs a +DURATION")
        if kind in ("latency", "delay") and param <= 0:
            raise FaultSpecError(f"fault {text!r}: {kind} needs =DELAY (e.g. =500ms)")
        return cls(
            kind,
            m.group("target"),
            _seconds(m.group("start"), "start", text),
            duration,
            param,
            text,
        )


@dataclass
class FaultRecord:
    spec: FaultSpec
    started_unix: float | None = None
    ended_unix: float | None = None
    detail: str = ""


@dataclass
class FaultContext:
    """What an executor needs: zenoh, the key builder, the services, and process control."""

    session: zenoh.Session
    keys: Keys
    services: list[str]
    signal_service: Callable[[str, int], bool]
    stop: threading.Event = field(default_factory=threading.Event)


def _key(keys: Keys, target: str) -> str:
    return target if target.startswith(keys.prefix + "/") else f"{keys.prefix}/{target}"


def _send_fault(
    ctx: FaultContext,
    service: str,
    kind: str,
    key: str,
    spec: FaultSpec,
    delay_s: float = 0.0,
    jitter_s: float = 0.0,
) -> None:
    cmd = FaultCommand(
        stamp=time.time(),
        service=service,
        kind=kind,
        key_expr=key,  # type: ignore[arg-type]
        duration_s=spec.duration_s,
        delay_s=delay_s,
        jitter_s=jitter_s,
    )
    ctx.session.put(ctx.keys.fault(service), encode(cmd), encoding=encoding_for(FaultCommand))


class StaleTap:
    """Keeps what was said on a key so ``stale`` can replay it later with its old stamps."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        # (arrival, payload, encoding, attachment): a replay of genuine, signed samples.
        self.samples: deque[tuple[float, bytes, str, bytes | None]] = deque(maxlen=2000)
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        att = sample.attachment
        self.samples.append((time.monotonic(), sample.payload.to_bytes(), str(sample.encoding),
                             att.to_bytes() if att is not None else None))

    def close(self) -> None:
        self._sub.undeclare()


def _garbage(rng: random.Random, key: str) -> bytes:
    choice = rng.randrange(3)
    if choice == 0:
        return rng.randbytes(rng.randint(0, 200))
    if choice == 1:
        return msgpack.packb({"schema": "safefollow.Nonsense/v1", "data": {"x": 1}})
    # A plausible command whose numbers are NaN: must be refused by validation.
    return msgpack.packb(
        {
            "schema": "safefollow.SafeCommand/v1",
            "data": {
                "stamp": time.time(),
                "seq": 10**9,
                "follower": "follower",
                "velocity_ned_mps": [math.nan, 0.0, 0.0],
                "desired_velocity_ned_mps": [0.0, 0.0, 0.0],
                "filter_mode": "aware",
                "status": "filtered",
                "h_m": 1.0,
                "solver_status": "ok",
                "solve_time_us": 1.0,
                "input_stamp": time.time(),
            },
        }
    )


def execute(ctx: FaultContext, record: FaultRecord, taps: dict[str, StaleTap]) -> None:
    """Carry out one fault now (blocking for its duration where it must act throughout)."""
    spec = record.spec
    record.started_unix = time.time()
    if spec.kind == "kill":
        ok = ctx.signal_service(spec.target, signal.SIGKILL)
        record.detail = "killed" if ok else f"no running service {spec.target!r}"
    elif spec.kind == "freeze":
        ok = ctx.signal_service(spec.target, signal.SIGSTOP)
        record.detail = "frozen" if ok else f"no running service {spec.target!r}"
        ctx.stop.wait(spec.duration_s)
        ctx.signal_service(spec.target, signal.SIGCONT)
    elif spec.kind in SENSING_KINDS:
        key = ctx.keys.pose("*", spec.target)
        kind = "drop" if spec.kind == "dropout" else "delay"
        _send_fault(ctx, f"localisation-{spec.target}", kind, key, spec, delay_s=spec.param_s)
        record.detail = f"{kind} on {key}"
        ctx.stop.wait(spec.duration_s)
    elif spec.kind in MESSAGE_KINDS:
        key = _key(ctx.keys, spec.target)
        kind = "delay" if spec.kind == "reorder" else spec.kind
        jitter = 0.1 if spec.kind == "reorder" else 0.0
        for service in ctx.services:
            _send_fault(ctx, service, kind, key, spec, delay_s=spec.param_s, jitter_s=jitter)
        record.detail = f"{spec.kind} on {key} at {len(ctx.services)} services"
        ctx.stop.wait(spec.duration_s)
    elif spec.kind == "corrupt":
        key = _key(ctx.keys, spec.target)
        rng = random.Random(0)
        n = 0
        end = time.monotonic() + spec.duration_s
        while time.monotonic() < end and not ctx.stop.is_set():
            ctx.session.put(key, _garbage(rng, key))
            n += 1
            ctx.stop.wait(1.0 / INJECT_RATE_HZ)
        record.detail = f"{n} corrupt payloads on {key}"
    elif spec.kind == "stale":
        key = _key(ctx.keys, spec.target)
        tap = taps.get(key)
        n = 0
        end = time.monotonic() + spec.duration_s
        while tap is not None and time.monotonic() < end and not ctx.stop.is_set():
            cutoff = time.monotonic() - STALE_REPLAY_AGE_S
            old = [s for s in list(tap.samples) if s[0] <= cutoff]
            if old:
                _t, payload, enc, tag = old[n % len(old)]
                ctx.session.put(key, payload, encoding=enc, attachment=tag)
                n += 1
            ctx.stop.wait(1.0 / INJECT_RATE_HZ)
        record.detail = f"{n} replayed samples (>= {STALE_REPLAY_AGE_S} s old) on {key}"
    record.ended_unix = time.time()


class FaultScheduler:
    """Runs each fault at its start time, counted from ``t0`` (set when the target flies)."""

    def __init__(self, ctx: FaultContext, specs: list[FaultSpec]) -> None:
        self.ctx = ctx
        self.records = [FaultRecord(s) for s in specs]
        self.taps = {
            _key(ctx.keys, s.target): StaleTap(ctx.session, _key(ctx.keys, s.target))
            for s in specs
            if s.kind == "stale"
        }
        self._threads: list[threading.Thread] = []
        self._t0: float | None = None

    def start(self, t0_mono: float) -> None:
        if self._t0 is not None:
            return
        self._t0 = t0_mono
        for record in self.records:
            th = threading.Thread(target=self._run_one, args=(record,), daemon=True)
            th.start()
            self._threads.append(th)

    def _run_one(self, record: FaultRecord) -> None:
        assert self._t0 is not None
        wait_s = self._t0 + record.spec.start_s - time.monotonic()
        if wait_s > 0 and self.ctx.stop.wait(wait_s):
            return
        try:
            execute(self.ctx, record, self.taps)
        except Exception as exc:
            record.detail = f"failed: {exc!r}"

    def last_end_s(self) -> float:
        return max((s.spec.start_s + s.spec.duration_s for s in self.records), default=0.0)

    def close(self) -> None:
        self.ctx.stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        for tap in self.taps.values():
            tap.close()

    def summary(self) -> list[dict[str, Any]]:
        return [
            {
                "spec": r.spec.text,
                "kind": r.spec.kind,
                "target": r.spec.target,
                "started_unix": r.started_unix,
                "ended_unix": r.ended_unix,
                "detail": r.detail,
            }
            for r in self.records
        ]


def fault_main(argv: list[str] | tuple[str, ...]) -> int:
    """``safefollow fault SPEC...`` against a running stack (START counts from now).

    Process faults find their target by its liveliness token (instance ``<service>-<pid>``)
    and signal it, so they work only on the host the service runs on.
    """
    import os
    import sys

    from pydantic import BaseModel, ConfigDict

    from services.runtime import RuntimeSettings, load_config
    from services.runtime.args import runtime_overrides, service_parser
    from services.runtime.service import build_zenoh_config

    parser = service_parser("safefollow fault", "inject faults into a running stack")
    parser.add_argument("spec", nargs="+", help="KIND:TARGET@START[+DURATION][=PARAM]")
    args = parser.parse_args(list(argv))
    try:
        specs = [FaultSpec.parse(t) for t in args.spec]
    except FaultSpecError as exc:
        parser.error(str(exc))

    class _Cfg(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        runtime: RuntimeSettings = RuntimeSettings()

    settings = load_config(_Cfg, args.config, overrides=runtime_overrides(args)).runtime
    keys = settings.keys()
    with zenoh.open(build_zenoh_config(settings.zenoh)) as session:
        time.sleep(0.5)  # meet the peers before asking who is alive
        alive: dict[str, list[str]] = {}
        for reply in session.liveliness().get(keys.alive("*", "*"), timeout=2.0):
            if reply.ok is not None:
                service, instance = keys.parse_alive(str(reply.ok.key_expr))
                alive.setdefault(service, []).append(instance)

        def signal_service(name: str, signum: int) -> bool:
            sent = False
            for instance in alive.get(name, []):
                pid_text = instance.rpartition("-")[2]
                if pid_text.isdigit():
                    try:
                        os.kill(int(pid_text), signum)
                        sent = True
                    except ProcessLookupError:
                        pass
            return sent

        ctx = FaultContext(session, keys, sorted(alive), signal_service)
        scheduler = FaultScheduler(ctx, specs)
        scheduler.start(time.monotonic())
        time.sleep(scheduler.last_end_s() + 0.2)
        scheduler.close()
    for row in scheduler.summary():
        print(f"{row['spec']}: {row['detail']}", file=sys.stdout)
    return 0
