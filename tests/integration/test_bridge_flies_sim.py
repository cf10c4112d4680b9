"""The MAVLink bridge flying the sim's PX4 emulation, both as real processes over real UDP and
zenoh. The test itself stands in for the safety filter: it publishes ``SafeCommand`` on
``cmd/safe`` (a zenoh peer like any other), and plays the operator.

Timing tolerances are for a 2-core machine shared with other test runs. The bridge's own
deadlines (``BridgeConfig`` defaults) set the expectations: a command is stale 0.3 s after its
stamp (``valid_for_s``), the bridge brakes at once and asks PX4 for HOLD after another 1.0 s;
it resumes after 0.5 s of fresh commands. PX4's offboard loss: no setpoint for 1 s, then the
failsafe action 1 s later. Each bound below is that figure plus a margin for scheduling.
"""

from __future__ import annotations

import bisect
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Generic, TypeVar

import msgpack
import pytest
import zenoh

from schemas import (
    BridgePhase,
    FilterStatus,
    Keys,
    Message,
    OperatorRequest,
    SafeCommand,
    ServiceStatus,
    SolverOutcome,
    VehicleState,
    decode,
    encode,
    encoding_for,
)
from services.mavlink_common import mavlink2
from services.sim.autopilot import AutopilotConfig
from tests.support import ServiceProcess, TakeoffClearance, free_port, wait_for

KEYS = Keys()
M = TypeVar("M", bound=Message)


# ---- helpers ----------------------------------------------------------------------------------


def free_udp_pair() -> tuple[int, int]:
    return free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)


class Watch(Generic[M]):
    """Every sample of one model on one key expression, with its arrival time."""

    def __init__(self, session: zenoh.Session, key: str, model: type[M]) -> None:
        self._model = model
        self._lock = threading.Lock()
        self.items: list[tuple[float, M]] = []
        self._times: list[float] = []
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), self._model, encoding=str(sample.encoding))
        now = time.monotonic()
        with self._lock:
            self.items.append((now, msg))
            self._times.append(now)

    def since(self, t_mono: float) -> list[M]:
        return [m for _, m in self.timed(t_mono)]

    def timed(self, since: float = 0.0) -> list[tuple[float, M]]:
        """(arrival, message) from ``since`` on (bisect: the test polls this often)."""
        with self._lock:
            return self.items[bisect.bisect_left(self._times, since) :]

    def latest(self) -> M | None:
        with self._lock:
            return self.items[-1][1] if self.items else None

    def close(self) -> None:
        self._sub.undeclare()


class CommandPublisher:
    """Stand-in for the safety filter: SafeCommands at 20 Hz on ``cmd/safe``.

    ``velocity`` and ``age_s`` (how old the stamp is when sent) can be changed while it runs.
    """

    def __init__(self, session: zenoh.Session, follower: str = "follower") -> None:
        self._pub = session.declare_publisher(
            KEYS.cmd_safe(follower), encoding=encoding_for(SafeCommand)
        )
        self.follower = follower
        # The filter's other job: it answers the bridge's take-off requests (passed through).
        self.takeoff = TakeoffClearance(session, follower, answer=False)
        self.velocity = (0.0, 0.0, 0.0)
        self.age_s = 0.0
        self.seq = 0
        self.sent = 0
        self.last_put_mono = time.monotonic()
        self._run = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def command(self) -> SafeCommand:
        self.seq += 1
        request = self.takeoff.fresh_request()
        if request is not None:
            return self.takeoff.answer_to(request, self.seq)
        stamp = time.time() - self.age_s
        return SafeCommand(
            stamp=stamp, seq=self.seq, follower=self.follower,
            velocity_ned_mps=self.velocity, desired_velocity_ned_mps=self.velocity,
            filter_mode="aware", status=FilterStatus.UNCHANGED, h_m=10.0,
            solver_status=SolverOutcome.OK, solve_time_us=0.0, input_stamp=stamp, valid_for_s=0.3,
        )  # fmt: skip

    def _loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self._run.is_set():
                self._pub.put(encode(self.command()))
                self.sent += 1
                self.last_put_mono = time.monotonic()
            next_t += 0.05
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def start(self, velocity: tuple[float, float, float], age_s: float = 0.0) -> None:
        self.velocity, self.age_s = velocity, age_s
        self._run.set()

    def pause(self) -> float:
        """Stop sending; the time of the last command sent (what the bridge's deadlines run
        from: a stall of this process after it can only make them look longer)."""
        self._run.clear()
        time.sleep(0.06)  # let a put in progress finish
        return self.last_put_mono

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._pub.undeclare()
        self.takeoff.close()


def phase_of(status: ServiceStatus) -> BridgePhase | None:
    return status.bridge_phase


def speed(state: VehicleState) -> float:
    return math.hypot(*state.velocity_ned_mps)


def alt(state: VehicleState) -> float:
    return -state.position_ned_m[2]


class Flight:
    """sim + mavlink-bridge processes and the test's zenoh view of them."""

    def __init__(self, tmp_path: Path, session: zenoh.Session, endpoint: str) -> None:
        self.session = session
        local, remote = free_udp_pair()
        self.bridge_port = remote
        self.sim_port = local
        self.truth = Watch(session, KEYS.truth("follower"), VehicleState)
        self.telemetry = Watch(session, KEYS.telemetry("follower"), VehicleState)
        self.status = Watch(session, KEYS.status("follower", "mavlink-bridge"), ServiceStatus)
        self.commands = CommandPublisher(session)
        self.sim = ServiceProcess(
            ["service", "sim", "--scenario", "forward", "--mavlink-local-port", str(local),
             "--mavlink-remote", f"127.0.0.1:{remote}", "--estimator-ready-delay", "1.0",
             "--connect", endpoint, "--log-format", "text"],
            tmp_path / "sim.log",
        )  # fmt: skip
        self.bridge = ServiceProcess(
            ["service", "mavlink-bridge", "--autopilot", f"udpin:127.0.0.1:{remote}",
             "--connect", endpoint, "--log-format", "text"],
            tmp_path / "bridge.log",
        )  # fmt: skip

    def logs(self) -> str:
        return (f"\n--- bridge log ---\n{self.bridge.log_text()[-3000:]}"
                f"\n--- sim log ---\n{self.sim.log_text()[-1500:]}")  # fmt: skip

    def phase(self) -> BridgePhase | None:
        s = self.status.latest()
        return phase_of(s) if s else None

    def wait_phase(self, phase: BridgePhase, timeout_s: float, since: float = 0.0) -> float:
        """Arrival time of the first status in ``phase`` after ``since`` (waits for it)."""
        def seen() -> float | None:
            return next(
                (t for t, s in self.status.timed(since) if phase_of(s) == phase), None
            )
        try:
            return wait_for(seen, timeout_s, f"bridge phase {phase}")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; phase now {self.phase()}{self.logs()}") from None

    def wait_truth(self, pred: Callable[[VehicleState], bool], timeout_s: float, what: str,
                   since: float = 0.0) -> float:  # fmt: skip
        def seen() -> float | None:
            return next((t for t, s in self.truth.timed(since) if pred(s)), None)
        try:
            return wait_for(seen, timeout_s, what)
        except AssertionError as exc:
            raise AssertionError(f"{exc}; truth now {self.truth.latest()}{self.logs()}") from None

    def wait_mode(self, mode: str, timeout_s: float, since: float = 0.0) -> float:
        def seen() -> float | None:
            return next(
                (t for t, s in self.telemetry.timed(since) if s.mode == mode), None
            )
        try:
            return wait_for(seen, timeout_s, f"telemetry mode {mode}")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; telemetry {self.telemetry.latest()}{self.logs()}") from None

    def counters_after(self, t_mono: float, timeout_s: float = 4.0) -> dict[str, int]:
        """Counters of the first status whose gauges were refreshed after ``t_mono``.

        The bridge refreshes its gauges once a second (with its heartbeat) and publishes
        status at least once a second, so a status arriving 1.1 s after ``t_mono`` or later
        carries gauges taken after ``t_mono``.
        """
        def seen() -> dict[str, int] | None:
            return next(
                (s.counters for _, s in self.status.timed(t_mono + 1.1)), None
            )
        return wait_for(seen, timeout_s, "a fresh bridge status")

    def fly_to_follow(self) -> float:
        """Fresh zero commands from the start (as the filter would send while hovering)."""
        try:
            wait_for(self.truth.latest, 30, "sim truth")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; sim rc {self.sim.proc.poll()}{self.logs()}") from None
        self.commands.start((0.0, 0.0, 0.0))
        t_follow = self.wait_phase(BridgePhase.FOLLOW, 60)
        return t_follow

    def close(self) -> None:
        self.commands.close()
        for proc in (self.bridge, self.sim):
            proc.terminate(timeout_s=5)
            proc.close()
        for w in (self.truth, self.telemetry, self.status):
            w.close()


@pytest.fixture
def flight(tmp_path: Path, zsession: zenoh.Session, zenoh_endpoint: str) -> Iterator[Flight]:
    f = Flight(tmp_path, zsession, zenoh_endpoint)
    try:
        yield f
    finally:
        f.close()


# ---- tests ------------------------------------------------------------------------------------


def test_bridge_takes_off_follows_brakes_holds_resumes_and_lands(flight: Flight) -> None:
    f = flight
    t0 = time.monotonic()
    t_follow = f.fly_to_follow()
    figures: dict[str, Any] = {"takeoff_to_follow_s": round(t_follow - t0, 2)}
    # take-off to 10 m above the start (truth, not the autopilot's estimate)
    time.sleep(1.0)
    hover = f.truth.latest()
    assert hover is not None and hover.armed and hover.landed_state == "in_air"
    # PX4 flies its estimate to 10 m: the truth is off by the estimate's (emulated) error
    assert alt(hover) == pytest.approx(10.0, abs=0.7 + AutopilotConfig().estimate_error_z_m), hover
    assert speed(hover) < 0.5, hover
    f.wait_mode("OFFBOARD", 2.0, since=t_follow)

    # fresh commands move the follower: north at 2 m/s
    f.commands.velocity = (2.0, 0.0, 0.0)
    t_cmd = time.monotonic()
    time.sleep(3.0)
    moving = f.truth.latest()
    assert moving is not None
    # PX4's velocity loop against drag: ~50 % in 0.5 s, ~75 % after 3 s (services/sim/vehicle.py)
    assert 1.2 < moving.velocity_ned_mps[0] < 2.3, moving
    assert abs(moving.velocity_ned_mps[1]) < 0.3 and abs(moving.velocity_ned_mps[2]) < 0.3
    assert moving.position_ned_m[0] - hover.position_ned_m[0] > 2.0
    assert f.phase() is BridgePhase.FOLLOW
    assert time.monotonic() - t_cmd < 4.0

    # the filter goes silent: brake at once (zero velocity), HOLD after 1 s, never forward
    t_stop = f.commands.pause()
    t_brake = f.wait_truth(lambda s: speed(s) < 0.5, 4.0, "braking", since=t_stop)
    t_hold = f.wait_phase(BridgePhase.HOLD, 4.0, since=t_stop)
    t_loiter = f.wait_mode("AUTO.LOITER", 4.0, since=t_stop)
    figures.update(
        stale_to_speed_below_0_5_s=round(t_brake - t_stop, 2),
        stale_to_hold_phase_s=round(t_hold - t_stop, 2),
        stale_to_auto_loiter_s=round(t_loiter - t_stop, 2),
    )
    # deadline 0.3 s + deceleration from ~1.7 m/s (> 3 m/s^2) + scheduling
    assert t_brake - t_stop < 2.0, figures
    # deadline 0.3 s + hold_after 1.0 s
    assert 1.0 < t_hold - t_stop < 2.5, figures
    assert t_loiter - t_stop < 3.5, figures
    stale = f.counters_after(t_stop)
    f.wait_truth(lambda s: speed(s) < 0.15, 6.0, "holding still", since=t_loiter)

    # commands with 1 s old stamps (fresh arrivals) are never forwarded
    t_old = time.monotonic()
    f.commands.start((0.0, 3.0, 0.0), age_s=1.0)
    time.sleep(2.5)
    old = f.counters_after(t_old)
    after_old = f.truth.since(t_old + 0.5)
    f.commands.pause()
    assert old["bridge.setpoints.filter"] == stale["bridge.setpoints.filter"], (stale, old)
    assert old["bridge.cmd.stale_blocked"] > stale["bridge.cmd.stale_blocked"], (stale, old)
    assert max(speed(s) for s in after_old) < 0.3, "a stale command moved the follower"
    assert all(s.mode == "AUTO_LOITER" for s in after_old), {s.mode for s in after_old}
    assert f.phase() is BridgePhase.HOLD

    # fresh commands again: the bridge resumes (0.5 s of fresh commands, then OFFBOARD)
    t_fresh = time.monotonic()
    f.commands.start((0.0, 2.0, 0.0))
    t_resume = f.wait_phase(BridgePhase.FOLLOW, 5.0, since=t_fresh)
    f.wait_mode("OFFBOARD", 3.0, since=t_fresh)
    figures["fresh_to_follow_s"] = round(t_resume - t_fresh, 2)
    assert 0.4 < t_resume - t_fresh < 3.0, figures
    f.wait_truth(lambda s: s.velocity_ned_mps[1] > 1.0, 4.0, "moving east", since=t_resume)
    resumed = f.counters_after(t_resume)
    assert resumed["bridge.setpoints.filter"] > old["bridge.setpoints.filter"]

    # operator: land. PX4 lands (AUTO.LAND) and the bridge disarms on the ground.
    t_land = time.monotonic()
    f.session.put(
        KEYS.operator("follower"),
        encode(OperatorRequest(stamp=time.time(), follower="follower", action="land",
                               requested_by="test")),
        encoding=encoding_for(OperatorRequest),
    )  # fmt: skip
    f.wait_phase(BridgePhase.LANDING, 3.0, since=t_land)
    f.commands.pause()  # the filter would go on; the bridge ignores it while landing
    f.wait_mode("AUTO.LAND", 4.0, since=t_land)
    t_landed = f.wait_phase(BridgePhase.LANDED, 60.0, since=t_land)
    figures["land_s"] = round(t_landed - t_land, 1)
    ground = f.truth.latest()
    assert ground is not None
    assert alt(ground) < 0.1 and ground.landed_state == "on_ground" and not ground.armed, ground

    # the setpoint stream never had a gap above its deadline (20 Hz: 50 ms nominal)
    final = f.counters_after(t_landed)
    figures.update(
        setpoint_max_gap_ms=final["setpoint_max_gap_ms"],
        setpoint_late=final.get("setpoint.late", 0),
        e2e_latency_p50_us=final.get("e2e_latency_p50_us"),
        e2e_latency_p99_us=final.get("e2e_latency_p99_us"),
        stale_blocked=final["bridge.cmd.stale_blocked"],
        forwarded=final["bridge.setpoints.filter"],
    )
    print(f"bridge figures: {figures}")
    assert final["setpoint_max_gap_ms"] < 150, figures
    assert f.bridge.proc.poll() is None and f.sim.proc.poll() is None


def _bad_safe_payloads() -> list[tuple[str, bytes, str]]:
    """(rejection kind, payload, encoding) for cmd/safe; each would fly east at 3 m/s."""
    good = SafeCommand(
        stamp=time.time(), seq=10**9, follower="follower", velocity_ned_mps=(0.0, 3.0, 0.0),
        desired_velocity_ned_mps=(0.0, 3.0, 0.0), filter_mode="aware",
        status=FilterStatus.UNCHANGED, h_m=10.0, solver_status=SolverOutcome.OK, solve_time_us=0.0,
        input_stamp=time.time(), valid_for_s=0.3,
    )  # fmt: skip
    enc = encoding_for(SafeCommand)
    data = good.model_dump(mode="json")

    def env(schema: str, **changes: Any) -> bytes:
        return msgpack.packb({"schema": schema, "data": {**data, **changes}}, use_bin_type=True)

    sid = SafeCommand.schema_id()
    state = VehicleState(stamp=time.time(), vehicle="follower", source="sim",
                         position_ned_m=(0, 0, 0), velocity_ned_mps=(0, 3, 0))  # fmt: skip
    return [
        ("not_msgpack", b"\xc1garbage\xff", enc),
        ("not_envelope", msgpack.packb([1, 2, 3]), enc),
        ("not_envelope", msgpack.packb({"schema": sid, "data": data, "x": 1}), enc),
        ("invalid", env(sid, velocity_ned_mps=[math.nan, 3.0, 0.0]), enc),
        ("invalid", env(sid, velocity_ned_mps=[0.0, math.inf, 0.0]), enc),
        ("invalid", env(sid, valid_for_s=-1.0), enc),
        ("invalid", env(sid, extra_field=1), enc),
        ("invalid", env(sid, velocity_ned_mps=[0.0, 3.0]), enc),
        ("wrong_version", env(sid.replace("/v1", "/v2")), enc),
        ("wrong_schema", encode(state), enc),  # a VehicleState dressed as a SafeCommand
        ("wrong_schema", encode(good), encoding_for(VehicleState)),
        ("wrong_schema", encode(good), "text/plain"),
    ]


def _bad_operator_payloads() -> list[tuple[str, bytes, str]]:
    enc = encoding_for(OperatorRequest)
    sid = OperatorRequest.schema_id()
    land = {"stamp": time.time(), "seq": 1, "follower": "follower", "action": "land",
            "requested_by": "intruder"}  # fmt: skip
    pack = lambda schema, d: msgpack.packb({"schema": schema, "data": d})  # noqa: E731
    return [
        ("not_msgpack", b"\xc1\xc1", enc),
        ("invalid", pack(sid, {**land, "action": "explode"}), enc),
        ("invalid", pack(sid, {**land, "stamp": math.nan}), enc),
        ("invalid", pack(sid, {**land, "follower": "a/b"}), enc),
        ("wrong_version", pack(sid.replace("/v1", "/v9"), land), enc),
        ("wrong_schema", pack(SafeCommand.schema_id(), land), enc),
    ]


def test_bad_payloads_and_udp_garbage_are_rejected_and_counted(flight: Flight) -> None:
    f = flight
    f.fly_to_follow()
    time.sleep(1.0)
    before = f.counters_after(time.monotonic() - 1.1)
    t_bad = time.monotonic()
    safe, oper = _bad_safe_payloads(), _bad_operator_payloads()
    rounds = 3
    for _ in range(rounds):
        for _kind, payload, encoding in safe:
            f.session.put(KEYS.cmd_safe("follower"), payload, encoding=encoding)
        for _kind, payload, encoding in oper:
            f.session.put(KEYS.operator("follower"), payload, encoding=encoding)
        time.sleep(0.2)

    # garbage datagrams to the bridge's MAVLink port, from a socket that then goes away
    garbage = [b"\xfd\x09garbage", b"\x00" * 300, os.urandom(64), b"\xfe\x05abc",
               b"\xfd" + os.urandom(40), os.urandom(1400), b""]  # fmt: skip
    mav = mavlink2.MAVLink(None, srcSystem=77, srcComponent=1)
    # well-formed MAVLink from a system that is not our autopilot: ignored
    fake_hb = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0, 3
    ).pack(mav)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for payload in [*garbage, fake_hb] * 5:
            s.sendto(payload, ("127.0.0.1", f.bridge_port))
            time.sleep(0.01)
    t_garbage = time.monotonic()
    time.sleep(2.0)

    after = f.counters_after(t_garbage)
    expected: dict[str, int] = {}
    for kind, _payload, _encoding in safe + oper:
        expected[kind] = expected.get(kind, 0) + rounds
    for kind, n in expected.items():
        got = after.get(f"rejected.{kind}", 0) - before.get(f"rejected.{kind}", 0)
        assert got == n, f"rejected.{kind}: {got} != {n}; {after}"
    assert after["rx.SafeCommand.rejected"] - before.get("rx.SafeCommand.rejected", 0) == (
        rounds * len(safe)
    )
    assert after["rx.OperatorRequest.rejected"] - before.get("rx.OperatorRequest.rejected", 0) == (
        rounds * len(oper)
    )
    assert "rx.OperatorRequest.ok" not in after
    # nothing forwarded: the follower hovered on the good zero commands, the bridge followed on
    during = f.truth.since(t_bad)
    assert max(speed(s) for s in during) < 0.3, "a rejected command moved the follower"
    assert {s.mode for s in during} == {"OFFBOARD"}, "the autopilot left OFFBOARD"
    assert {phase_of(s) for s in f.status.since(t_bad)} == {BridgePhase.FOLLOW}
    assert after["bridge.setpoints.filter"] > before["bridge.setpoints.filter"]
    assert f.bridge.proc.poll() is None, f.logs()
    assert "rejected payload" in f.bridge.log_text()
    # the MAVLink link is still healthy: telemetry flows and commands still move the follower
    n_tel = len(f.telemetry.since(t_garbage + 1.0))
    assert n_tel > 20, f"telemetry after garbage: {n_tel} samples in ~1 s"
    t_go = time.monotonic()
    f.commands.velocity = (1.5, 0.0, 0.0)
    f.wait_truth(lambda s: s.velocity_ned_mps[0] > 0.7, 4.0, "moving north", since=t_go)
    rejected = {k: v for k, v in after.items() if "reject" in k}
    link = {k: v for k, v in after.items() if k.startswith("mavlink.") and ".rx." not in k}
    print(f"rejected counters: {rejected}; MAVLink errors: {link}")


def test_killed_bridge_leaves_px4_to_its_offboard_loss_failsafe(flight: Flight) -> None:
    f = flight
    f.fly_to_follow()
    f.commands.velocity = (2.0, 0.0, 0.0)
    f.wait_truth(lambda s: s.velocity_ned_mps[0] > 1.0, 5.0, "moving north")
    t_kill = time.monotonic()
    f.bridge.signal(signal.SIGKILL)
    f.bridge.proc.wait(5)
    # PX4 as the bridge set it over the parameter protocol: offboard signal lost after
    # COM_OF_LOSS_T 0.5 s without a setpoint, failsafe action (Position) at once
    # (COM_FAIL_ACT_T 0): the mode leaves OFFBOARD ~0.5 s after the last setpoint.
    t_left = f.wait_truth(lambda s: s.mode != "OFFBOARD", 4.0, "mode leaving OFFBOARD",
                          since=t_kill)  # fmt: skip
    left = f.truth.since(t_left)[0]
    assert t_left - t_kill < 2.5, f"left OFFBOARD {t_left - t_kill:.2f} s after the kill"
    # (measured from the kill: the last setpoint went out up to one stream gap before it)
    assert t_left - t_kill > 0.05, "left OFFBOARD at the kill, before any loss timeout"
    # and holds position: speed to ~0, armed, in the air
    t_still = f.wait_truth(lambda s: speed(s) < 0.15, 8.0, "holding still", since=t_left)
    held = f.truth.latest()
    assert held is not None and held.armed and held.landed_state == "in_air" and alt(held) > 8.0
    time.sleep(1.0)
    later = f.truth.latest()
    assert later is not None
    drift = math.dist(later.position_ned_m, held.position_ned_m)
    assert drift < 0.3, f"drifted {drift:.2f} m while holding"
    print(f"SIGKILL -> mode {left.mode} after {t_left - t_kill:.2f} s, "
          f"still after {t_still - t_kill:.2f} s")  # fmt: skip
    assert f.sim.proc.poll() is None
