"""Fuzzing the real processes: every zenoh subscriber of the tracker, the safety filter, the
bridge and a localisation adapter gets >= 100k random and mutated payloads, and the bridge's
MAVLink port gets 100k random and mutated datagrams. Zero crashes and handler errors,
nothing forwarded to the autopilot, and every service still handles a valid message after the
flood (how much of a flood zenoh delivers depends on load, so it is not asserted)."""

from __future__ import annotations

import random
import socket
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from schemas import (
    FilterStatus,
    Keys,
    OperatorRequest,
    PoseEstimate,
    SafeCommand,
    ServiceStatus,
    SourceSelection,
    StateSource,
    TrackState,
    VehicleState,
    VelocityCommand,
    decode,
    encode,
    encoding_for,
)
from services.mavlink_common import mavlink2
from tests.support import Collector, ServiceProcess, free_port, wait_for

KEYS = Keys()
PAYLOADS_PER_SERVICE = 100_000
DATAGRAMS = 100_000

# Valid messages (stamped long ago, so that a mutation that stays valid is still stale).
OLD = 1_000.0
SAMPLES = {
    "pose": PoseEstimate(stamp=OLD, vehicle="target", source="mocap", position_ned_m=(1, 2, -3),
                         covariance_ned_m2=(1, 0, 0, 0, 1, 0, 0, 0, 1)),
    "truth": VehicleState(stamp=OLD, vehicle="target", source=StateSource.SIM,
                          position_ned_m=(1, 2, -3), velocity_ned_mps=(0, 0, 0)),
    "track": TrackState(stamp=OLD, follower="follower", target="target", source="mocap",
                        position_ned_m=(1, 2, -3), velocity_ned_mps=(0, 0, 0),
                        covariance=tuple(float(i == j) for i in range(6) for j in range(6)),
                        newest_measurement_stamp=OLD, measurement_age_s=0, oldest_input_stamp=OLD),
    "desired": VelocityCommand(stamp=OLD, follower="follower", velocity_ned_mps=(3, 0, 0),
                               law="follow", input_stamp=OLD),
    "safe": SafeCommand(stamp=OLD, follower="follower", velocity_ned_mps=(3, 0, 0),
                        desired_velocity_ned_mps=(3, 0, 0), filter_mode="aware",
                        status=FilterStatus.UNCHANGED, h_m=1.0, solver_status="ok",
                        solve_time_us=1.0, input_stamp=OLD),
    "operator": OperatorRequest(stamp=OLD, follower="follower", action="land"),
    "selection": SourceSelection(stamp=OLD, follower="follower", source="gps"),
}
# key -> the sample whose mutations go there (each service's subscribed keys).
TARGETS = {
    "tracker": [(KEYS.pose("target", "mocap"), "pose"), (KEYS.telemetry("follower"), "truth"),
                (KEYS.config_localisation("follower"), "selection")],
    "safety-filter": [(KEYS.track("follower", "target"), "track"),
                      (KEYS.cmd_desired("follower"), "desired")],
    "mavlink-bridge": [(KEYS.cmd_safe("follower"), "safe"), (KEYS.operator("follower"), "operator")],
    "localisation-mocap": [(KEYS.truth("target"), "truth")],
}
# What each service must still accept after the flood: a topic no other service publishes on
# in this test, so that only the probe can move its ok count (the bridge's cmd_safe gets the
# filter's own commands at 50 Hz: it would pass without the probe).
PROBES = {service: targets[0] for service, targets in TARGETS.items()}
PROBES["mavlink-bridge"] = TARGETS["mavlink-bridge"][1]


def mutate(rng: random.Random, good: bytes) -> bytes:
    kind = rng.randrange(6)
    if kind == 0:
        return rng.randbytes(rng.randint(0, 400))
    buf = bytearray(good)
    if kind == 1:  # byte flips
        for _ in range(rng.randint(1, 6)):
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        return bytes(buf)
    if kind == 2:  # truncation / extension
        return bytes(buf[: rng.randrange(len(buf))]) + rng.randbytes(rng.randint(0, 8))
    obj = msgpack.unpackb(good)
    data = obj["data"]
    field = rng.choice(sorted(data))
    if kind == 3:  # a field replaced by something of another type or NaN/inf
        data[field] = rng.choice([float("nan"), float("inf"), -1e308, "x" * 300, [], {}, None,
                                  [float("nan")] * 3, 2**63 - 1, -(2**63)])
    elif kind == 4:  # a field dropped, or an unknown one added
        if rng.random() < 0.5:
            data.pop(field)
        else:
            data["surprise"] = 1
    else:  # wrong schema name or version
        obj["schema"] = rng.choice(["safefollow.Other/v1", obj["schema"].replace("/v1", "/v9"), 7])
    return msgpack.packb(obj)


def _status(session: zenoh.Session) -> Collector:
    got = Collector()
    session.declare_subscriber(KEYS.status("*", "*"),
                               lambda s: got.add(decode(s.payload.to_bytes(), ServiceStatus)))
    return got


def _rx(counters: dict[str, int]) -> int:
    return sum(v for k, v in counters.items()
               if k.startswith("rx.") and k.rsplit(".", 1)[-1] in ("ok", "rejected"))


def _rejected(counters: dict[str, int]) -> int:
    return sum(v for k, v in counters.items() if k.startswith("rx.") and k.endswith(".rejected"))


def _settled_counters(statuses: Collector, service: str, limit_s: float = 90.0) -> dict[str, int]:
    """A service's counters once its backlog is worked through: two status reports (1 s
    apart) with the same rejected count. Only the flood is rejected: the services' own traffic
    (the filter's safe command to the bridge, 50 Hz) keeps the ok counts moving, and waiting
    for those to stop took the limit each time (3 min of the test). A loaded machine can take
    tens of seconds to work through a backlog."""
    deadline = time.monotonic() + limit_s
    last = -1
    while time.monotonic() < deadline:
        st = _latest(statuses, service)
        n = _rejected(st.counters) if st else -1
        if n == last and n > 0:
            return st.counters  # type: ignore[union-attr]
        last = n
        time.sleep(1.1)
    if last <= 0:
        raise AssertionError(f"{service} rejected nothing of the flood (did any reach it?)")
    raise AssertionError(f"{service} still rejecting the flood {limit_s:.0f} s after it ended")


# How far the flood may run ahead of what a service has counted. A BLOCK put that cannot be
# queued for zenoh's block/wait_before_close (5 s) closes the transport to that subscriber, and
# zenoh does not re-make a closed peer-to-peer link while both peers keep their router links
# (the router does not forward between peers): the service would be cut off from this session
# for good (CI: "... accepts valid messages after the flood" timed out, no status any more).
# A few thousand payloads stay well inside the link's queues and socket buffers.
MAX_AHEAD = 5000


def _keep_within_reach(statuses: Collector, service: str, counted: int) -> None:
    """Wait until ``service`` has counted (ok, rejected or failed) ``counted`` payloads, or its
    count has stopped moving (payloads lost on the way; whether it still works is checked
    after the flood)."""
    last, since = -2, time.monotonic()
    while True:
        st = _latest(statuses, service)
        n = sum(v for k, v in st.counters.items() if k.startswith("rx.") and k.rsplit(".", 1)[-1]
                in ("ok", "rejected", "error", "unauthenticated")) if st else -1
        if n >= counted:
            return
        if n != last:
            last, since = n, time.monotonic()
        elif time.monotonic() - since > 3.5:  # three status periods without one more count
            return
        time.sleep(0.05)


def _ok(counters: dict[str, int], sample: object) -> int:
    return counters.get(f"rx.{type(sample).SCHEMA_NAME}.ok", 0)


def _latest(statuses: Collector, service: str) -> ServiceStatus | None:
    mine = [s for s in statuses.snapshot() if s.service == service]
    return mine[-1] if mine else None


# 400k payloads through pydantic validation in four processes: about a minute on an idle
# 2-core machine, several times that when the machine is shared.
@pytest.mark.timeout(1200)
def test_that_every_subscriber_survives_100k_random_and_mutated_payloads(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session
) -> None:
    c = ["--connect", zenoh_endpoint]
    procs = [
        ServiceProcess(["service", "tracker", "--source", "mocap", *c], tmp_path / "tracker.log"),
        ServiceProcess(["service", "safety-filter", *c], tmp_path / "filter.log"),
        ServiceProcess(["service", "mavlink-bridge", "--autopilot",
                        f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}", *c],
                       tmp_path / "bridge.log"),
        ServiceProcess(["service", "localisation", "--source", "mocap", *c],
                       tmp_path / "loc.log"),
    ]
    statuses = _status(zsession)
    try:
        for service in TARGETS:
            wait_for(lambda service=service: _latest(statuses, service), 30, f"{service} up")
        t0 = time.monotonic()
        rng = random.Random(7)
        encoded = {name: encode(msg) for name, msg in SAMPLES.items()}
        for service, targets in TARGETS.items():
            counted0 = _rx(_latest(statuses, service).counters)  # type: ignore[union-attr]
            for i in range(PAYLOADS_PER_SERVICE):
                if i % 1000 == 0:
                    _keep_within_reach(statuses, service, counted0 + i - MAX_AHEAD)
                key, sample = targets[i % len(targets)]
                # The right encoding, so the payload parser (not the encoding check) is
                # fuzzed; BLOCK so that no payload is lost on the way and each is counted.
                zsession.put(key, mutate(rng, encoded[sample]),
                             encoding=encoding_for(type(SAMPLES[sample])),
                             congestion_control=zenoh.CongestionControl.BLOCK)
        print(f"flood sent in {time.monotonic() - t0:.1f} s")
        for proc in procs:
            assert proc.proc.poll() is None, proc.log_text()[-3000:]
        for service in TARGETS:
            counters = _settled_counters(statuses, service)
            errors = sum(v for k, v in counters.items() if k.endswith((".error", "handler_error")))
            # What a service guarantees under a flood is not how much of it zenoh delivers
            # (it sheds under overload, and how much depends on the machine's load) but that
            # it parsed what reached it without one crash or handler error...
            assert _rx(counters) > 0, (service, counters)
            assert errors == 0, (service, counters)
        # ... that nothing of the flood reached the autopilot ...
        bridge = _latest(statuses, "mavlink-bridge").counters
        assert bridge.get("bridge.setpoints.filter", 0) == 0
        # ... and that it still works afterwards: valid, fresh messages to each service are
        # decoded and accepted (its ok counter moves), and the adapter's next pose is the newest
        # truth, not anything left over from the flood.
        for service, (key, sample) in PROBES.items():
            before = _ok(_settled_counters(statuses, service), SAMPLES[sample])

            def accepted(key: str = key, sample: str = sample, service: str = service,
                         before: int = before) -> bool:
                # A stream at 10 Hz, as a live service sees one, not a single put: right after
                # the flood zenoh may still shed one (CI lost it once, 30 s without a count),
                # and a flood sample stamped up to MAX_FUTURE_STAMP_S ahead is newer than "now"
                # until that second has passed.
                fresh = SAMPLES[sample].model_copy(update={"stamp": time.time()})
                zsession.put(key, encode(fresh), encoding=encoding_for(type(fresh)))
                return _ok(_latest(statuses, service).counters, SAMPLES[sample]) > before

            try:
                wait_for(accepted, 30, f"{service} accepts valid messages after the flood",
                         poll_s=0.1)
            except AssertionError as exc:
                # Say which half failed: no status any more (the process or its session is
                # wedged) or statuses arriving with the ok counter frozen (its subscriber is).
                st = _latest(statuses, service)
                age = time.time() - st.stamp if st else None
                proc = procs[list(TARGETS).index(service)]
                raise AssertionError(
                    f"{exc}; ok before {before}, latest status {age} s old, counters "
                    f"{st.counters if st else None}; log tail:\n{proc.log_text()[-3000:]}"
                ) from None
        # The bridge's cmd_safe subscriber is not probed above (the filter's own 50 Hz commands
        # would pass for the probe): those commands still being counted shows it works.
        safe_ok = _ok(_latest(statuses, "mavlink-bridge").counters, SAMPLES["safe"])
        wait_for(lambda: _ok(_latest(statuses, "mavlink-bridge").counters, SAMPLES["safe"])
                 > safe_ok, 10, "the bridge still takes the filter's commands after the flood")
        poses = Collector()
        zsession.declare_subscriber(KEYS.pose("target", "mocap"),
                                    lambda s: poses.add(decode(s.payload.to_bytes(), PoseEstimate)))
        probe_ned_m = (42.0, -17.0, -8.0)

        def newest_truth_seen() -> bool:
            now = time.time()
            zsession.put(KEYS.truth("target"), encode(SAMPLES["truth"].model_copy(
                update={"stamp": now, "position_ned_m": probe_ned_m})),
                encoding=encoding_for(VehicleState))
            return any(abs(p.position_ned_m[0] - probe_ned_m[0]) < 1.0 and p.stamp >= now - 5.0
                       for p in poses.snapshot())

        wait_for(newest_truth_seen, 30, "the adapter publishes the newest truth", poll_s=0.05)
        print(f"flood, backlog and probes in {time.monotonic() - t0:.1f} s")
        for proc in procs:
            assert proc.proc.poll() is None, proc.log_text()[-3000:]
    finally:
        for proc in procs:
            _rc, _ = proc.terminate()
            proc.close()


def _mavlink_datagrams(rng: random.Random) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    base = [
        mav.heartbeat_encode(2, 12, 0, (3 << 24) | (4 << 16), 3).pack(mav),
        mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(mav),
        mav.local_position_ned_encode(1000, float("nan"), 2.0, -3.0, 0.1, 0.2, 0.3).pack(mav),
        mav.command_ack_encode(400, 0).pack(mav),
        mav.statustext_encode(4, b"Arming denied: fuzz").pack(mav),
        mav.extended_sys_state_encode(0, 2).pack(mav),
        mav.attitude_encode(1000, float("inf"), 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav),
    ]
    out = []
    for _ in range(DATAGRAMS):
        b = bytearray(rng.choice(base))
        k = rng.randrange(4)
        if k == 0:
            out.append(rng.randbytes(rng.randint(1, 280)))
            continue
        if k == 1:
            for _ in range(rng.randint(1, 4)):
                b[rng.randrange(len(b))] = rng.randrange(256)
        elif k == 2:
            b = b[: rng.randrange(1, len(b))]
        out.append(bytes(b))
    return out


def test_that_the_bridge_survives_100k_random_and_mutated_mavlink_datagrams(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    statuses = _status(zsession)
    telemetry = Collector()
    zsession.declare_subscriber(KEYS.telemetry("follower"),
                                lambda s: telemetry.add(decode(s.payload.to_bytes(), VehicleState)))
    with ServiceProcess(["service", "mavlink-bridge", "--autopilot", f"udpin:127.0.0.1:{port}",
                         "--connect", zenoh_endpoint], tmp_path / "bridge.log") as bridge:
        wait_for(lambda: _latest(statuses, "mavlink-bridge"), 30, "bridge up")
        datagrams = _mavlink_datagrams(random.Random(11))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for i, d in enumerate(datagrams):
                sock.sendto(d, ("127.0.0.1", port))
                if i % 500 == 0:
                    time.sleep(0.002)  # a UDP socket buffer is finite: pace, do not flood
        time.sleep(3.0)
        assert bridge.proc.poll() is None, bridge.log_text()[-3000:]
        counters = _latest(statuses, "mavlink-bridge").counters
        assert counters.get("mavlink.handler_error", 0) == 0 and counters.get("tick_error", 0) == 0
        assert counters.get("mavlink.bad_data", 0) > 1000, counters
        # Whatever telemetry it published from the survivors is finite and schema-valid.
        assert all(all(abs(v) < 1e9 for v in m.position_ned_m) for m in telemetry.snapshot())
        rc, _took_s = bridge.terminate()
        assert rc == 0
