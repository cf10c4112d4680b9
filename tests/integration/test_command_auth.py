"""Only the safety filter can steer: a rogue publisher's plausible commands reach MAVLink 0
times, a replayed genuine command is refused, and with mutual TLS a peer without a
certificate cannot join. Real processes: the bridge against the PX4 emulation over UDP."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from schemas import (
    BridgePhase,
    FilterStatus,
    Keys,
    SafeCommand,
    ServiceStatus,
    decode,
    encode,
    encoding_for,
)
from services.runtime.auth import CommandSigner, load_key
from tests.support import REPO, Collector, ServiceProcess, TakeoffClearance, free_port, wait_for

KEYS = Keys()


def _keys(tmp_path: Path, *tls: str) -> Path:
    args = [sys.executable, "-m", "services.cli", "keys", "init", str(tmp_path / "keys")]
    if tls:
        args += ["--tls", *tls]
    subprocess.run(args, cwd=REPO, check=True, capture_output=True, timeout=60)
    return tmp_path / "keys"


def _command(seq: int, vx: float, stamp: float | None = None) -> SafeCommand:
    now = time.time() if stamp is None else stamp
    return SafeCommand(stamp=now, seq=seq, follower="follower", velocity_ned_mps=(vx, 0.0, 0.0),
                       desired_velocity_ned_mps=(vx, 0.0, 0.0), filter_mode="aware",
                       status=FilterStatus.UNCHANGED, h_m=5.0, solver_status="ok",
                       solve_time_us=0.0, input_stamp=now, valid_for_s=0.3)


class BridgeRig:
    """px4 emulation + bridge (with a command key), statuses collected from zenoh."""

    def __init__(self, tmp_path: Path, endpoint: str, session: zenoh.Session, key_file: Path):
        onboard, local = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
        self.px4 = ServiceProcess(["--local-port", str(local), "--remote-port", str(onboard),
                                   "--estimator-ready-delay", "0.5"], tmp_path / "px4.log",
                                  module="services.sim.px4_standalone")
        self.bridge = ServiceProcess(
            ["service", "mavlink-bridge", "--connect", endpoint,
             "--autopilot", f"udpin:127.0.0.1:{onboard}"], tmp_path / "bridge.log",
            env={"SAFEFOLLOW__RUNTIME__COMMAND_KEY_FILE": str(key_file),
                 "SAFEFOLLOW__BRIDGE__TAKEOFF_ALTITUDE_M": "2.0",
                 "SAFEFOLLOW__BRIDGE__HOLD_AFTER_S": "30"})
        self.status = Collector()
        self._sub = session.declare_subscriber(
            KEYS.status("follower", "mavlink-bridge"),
            lambda s: self.status.add(decode(s.payload.to_bytes(), ServiceStatus)))

    def latest(self) -> ServiceStatus | None:
        items = self.status.snapshot()
        return items[-1] if items else None

    def counter(self, name: str) -> int:
        st = self.latest()
        return st.counters.get(name, 0) if st else 0

    def wait_phase(self, phase: BridgePhase, timeout_s: float) -> None:
        wait_for(lambda: (st := self.latest()) is not None and st.bridge_phase is phase,
                 timeout_s, f"bridge phase {phase} (log: {self.bridge.log_path})")

    def close(self) -> None:
        self._sub.undeclare()
        self.bridge.close()
        self.px4.close()


@pytest.fixture
def rig(tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session):
    keys_dir = _keys(tmp_path)
    r = BridgeRig(tmp_path, zenoh_endpoint, zsession, keys_dir / "command.key")
    r.signer = CommandSigner(load_key(keys_dir / "command.key"))  # type: ignore[attr-defined]
    # The filter's part in the take-off, signed like the filter's commands.
    clearance = TakeoffClearance(zsession, signer=r.signer)  # type: ignore[attr-defined]
    try:
        r.wait_phase(BridgePhase.FOLLOW, 40)
        clearance.close()
        yield r
    finally:
        r.close()


def _settled(rig: BridgeRig, name: str) -> int:
    """The counter once two status reports (1 s apart) agree: statuses lag the bridge."""
    last = -1
    for _ in range(10):
        n = len(rig.status.snapshot())
        wait_for(lambda n=n: len(rig.status.snapshot()) > n, 3, "a new bridge status")
        value = rig.counter(name)
        if value == last:
            return value
        last = value
    raise AssertionError(f"{name} never settled")


def _put(session: zenoh.Session, cmd: SafeCommand, tag: bytes | None) -> tuple[bytes, bytes | None]:
    payload = encode(cmd)
    session.put(KEYS.cmd_safe("follower"), payload, encoding=encoding_for(SafeCommand),
                attachment=tag)
    return payload, tag


def test_that_a_rogue_publisher_gets_zero_commands_to_mavlink(rig: BridgeRig,
                                                              zsession: zenoh.Session) -> None:
    wrong = CommandSigner(bytes(32))
    taken_off = _settled(rig, "bridge.setpoints.filter")  # the take-off's filtered climb
    for i in range(60):
        cmd = _command(10_000 + i, 4.0)
        _put(zsession, cmd, None)  # unsigned
        _put(zsession, cmd, wrong.tag(SafeCommand.schema_id(), encode(cmd)))  # wrong key
        _put(zsession, cmd, b"\x00" * 31)  # malformed tag
        time.sleep(0.02)
    time.sleep(1.5)  # two status periods
    assert rig.counter("rx.SafeCommand.unauthenticated") >= 150
    assert rig.counter("bridge.setpoints.filter") == taken_off, rig.latest()
    # The genuine filter (same key) does steer, so the zero above is not vacuous.
    for i in range(40):
        cmd = _command(i + 1, 0.5)
        _put(zsession, cmd, rig.signer.tag(SafeCommand.schema_id(), encode(cmd)))  # type: ignore[attr-defined]
        time.sleep(0.05)
    wait_for(lambda: rig.counter("bridge.setpoints.filter") > taken_off + 10, 5,
             "genuine commands forwarded")


def test_that_a_replayed_genuine_command_is_refused(rig: BridgeRig, zsession: zenoh.Session) -> None:
    recorded = []
    taken_off = _settled(rig, "bridge.setpoints.filter")  # the take-off's filtered climb
    for i in range(40):
        cmd = _command(i + 1, 0.5)
        recorded.append(_put(zsession, cmd, rig.signer.tag(SafeCommand.schema_id(), encode(cmd))))  # type: ignore[attr-defined]
        time.sleep(0.05)
    wait_for(lambda: rig.counter("bridge.setpoints.filter") > taken_off + 10, 5,
             "genuine commands forwarded")
    forwarded_before = _settled(rig, "bridge.setpoints.filter")
    for payload, tag in recorded * 3:  # the genuine, signed bytes, one second later
        zsession.put(KEYS.cmd_safe("follower"), payload, encoding=encoding_for(SafeCommand),
                     attachment=tag)
        time.sleep(0.01)
    assert _settled(rig, "bridge.setpoints.filter") == forwarded_before
    assert rig.counter("rx.SafeCommand.unauthenticated") == 0  # refused as stale, not as forged


def test_that_with_mutual_tls_a_peer_without_a_certificate_cannot_join(tmp_path: Path) -> None:
    tls = _keys(tmp_path, "router", "client") / "tls"
    port = free_port()

    def conf(mode: str, listen: list[str], connect: list[str], cert: str | None) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("listen/endpoints", json.dumps(listen))
        c.insert_json5("connect/endpoints", json.dumps(connect))
        c.insert_json5("scouting/multicast/enabled", "false")
        t = {"root_ca_certificate": str(tls / "ca.pem"), "enable_mtls": True}
        if cert:
            for side in ("listen", "connect"):
                t[f"{side}_private_key"] = str(tls / f"{cert}.key")
                t[f"{side}_certificate"] = str(tls / f"{cert}.pem")
        c.insert_json5("transport/link/tls", json.dumps(t))
        return c

    got = Collector()
    with zenoh.open(conf("router", [f"tls/127.0.0.1:{port}"], [], "router")) as router:
        sub = router.declare_subscriber("safefollow/**", lambda s: got.add(s.payload.to_bytes()))
        with zenoh.open(conf("peer", [], [f"tls/localhost:{port}"], None)) as intruder:
            time.sleep(1.5)
            intruder.put("safefollow/follower/cmd/safe", b"intruder")
            time.sleep(0.5)
            assert intruder.info.routers_zid() == []
        with zenoh.open(conf("peer", [], [f"tls/localhost:{port}"], "client")) as member:
            wait_for(lambda: member.info.routers_zid(), 5, "the certified peer to join")
            member.put("safefollow/follower/cmd/safe", b"member")
            wait_for(lambda: b"member" in got.snapshot(), 5, "the certified peer's sample")
        sub.undeclare()
    assert b"intruder" not in got.snapshot()
