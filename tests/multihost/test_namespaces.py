"""The stack across three hosts (network namespaces on one Linux bridge), then the vehicle's link
cut for ~3 s mid-flight.

Hosts and what runs where (docs/architecture.md "Deployment"; docs/deploy.md):

    vehicle 10.201.0.20  zenoh router, sim (PX4 stand-in), mavlink-bridge, an observer
    sensing 10.201.0.30  localisation (mocap)
    ground  10.201.0.10  tracker, safety-filter

Every service is a zenoh client of the one router, configured by
``deploy/zenoh/clients-via-router.toml`` with ``--connect tcp/10.201.0.20:7461``. The router
is on the vehicle so that the vehicle's own zenoh traffic (sim truth, bridge status, the
observer that records them) does not depend on the radio link: during the cut the vehicle side
can still be watched, and the ground and sensing hosts reconnect when the link returns. (With
the router on the ground, the vehicle would lose all of zenoh in a cut; the bridge would still
hold the vehicle on its own, but nothing on board could show it.)

The test checks: the follower took off and followed (truth), min distance >= d_min for the whole
flight, commands flowed end to end (cmd/safe from the ground reached the vehicle and the bridge
forwarded them to MAVLink); the pre-cut part of the flight matches a single-host
``safefollow run`` of the same scenario; during the cut the bridge braked then held (phase
HOLD, follower speed ~0) and it followed again once the link returned. It prints the figures.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas import TargetState, VehicleState
from services.run.recorder import read_recording
from tests.multihost.netns import REPO, Network, NsProcess, network_for_test

pytestmark = pytest.mark.timeout(240)

CONFIG = REPO / "deploy" / "zenoh" / "clients-via-router.toml"
HOSTS = {"ground": 10, "vehicle": 20, "sensing": 30}
ZENOH_PORT = 7461  # each namespace has its own port space: the real defaults are free there
D_MIN_M = 3.0
SCENARIO, SOURCE = "forward", "mocap"
# Cut the vehicle's link this long after the target starts flying: the follower is then at
# ~3.7 m/s chasing the target, so braking and holding is visible in its speed, and the target
# moves away (forward scenario), so the held follower is not run into.
CUT_AT_S = 3.0
CUT_FOR_S = 3.0
# The follower is scored until the trajectory has ended and it settled (as `safefollow run`).
TRAJECTORY_END_S = 12.0
SETTLE_S = 2.0
# Speed that counts as stopped in the last 0.5 s of the cut (brake at +0.3 s, HOLD at ~+1.3 s;
# PX4's loiter then takes ~1 s to bleed off the last ~0.7 m/s: 0.68 -> 0.29 m/s in the first
# 0.64 s of HOLD, ~0.05 m/s after 1.5 s, measured). 0.3 m/s is 8 % of the speed at the cut.
HELD_SPEED_MPS = 0.3
# Agreement with a single-host `safefollow run` of the same scenario. Both fly the same
# deterministic target trajectory; the follower's minimum distance (set by the filter when it
# closes in on the hovering target) and its settled stand-off behind it are properties of the
# control law, not of the transport: 0.5 m, i.e. one control period (20 ms) at 4 m/s is 0.08 m,
# the start state at the target's start differs by up to ~0.3 m (it is still finishing its
# climb), the rest is scheduling on a loaded 2-core machine. A broken distributed path (stale
# commands, missed setpoints) shows up as metres or as a violation.
MIN_TOLERANCE_M = 0.5
# The whole-flight minimum is reached while the follower closes in on the hovering target at
# the end, and the aware barrier (alpha = 1/s) only approaches d_min exponentially. The cut
# held the multi-host follower back 3 s, so it starts that approach later and its minimum can
# only be larger: 3.81 m multi-host against 3.30 m single-host in one CI run. Closer than the
# single-host run is what a broken path would show; farther is bounded by this.
MIN_LATE_APPROACH_M = 1.5
# The pre-cut mean is taken while the target accelerates away at ~2.7 m/s^2: the distance there
# is the follower's lag, sensitive to end-to-end latency and to its start state. Two single-host
# runs on this machine gave 5.75 and 6.18 m over [0, 3] s and the multi-host run (three router
# hops per command on a machine running 8 processes) 6.95 m: 1.5 m bounds that honestly; the
# end-to-end latencies are printed next to it.
PRE_CUT_MEAN_TOLERANCE_M = 1.5
# The vehicle's own zenoh traffic (sim truth to the on-board observer) must keep flowing through
# the on-board router while the link is down. The observer keeps every 2nd sample of the 100 Hz
# truth, 20 ms apart. With zenoh's default 2 receive threads the router stopped routing for
# 1.8-2.1 s from ~1 s into the cut (the ground clients' leases expiring, their TCP closes
# lingering on unsent data) in 3 runs of 3 here, and in CI the truth of the cut's last 0.5 s
# never arrived at all (services/runtime/zenoh_config.py).
VEHICLE_GAP_MAX_S = 0.5
# The settled stand-off behind the hovering target at the end.
SETTLED_TOLERANCE_M = 0.5
# Both runs fly the emulated PX4 without its clock and estimate errors: they are slow random
# processes of their own (up to ~2 m), and this test compares transports, not estimators.
IDEAL_PX4_ENV = {"SAFEFOLLOW__PX4_REALITIES": "false"}


def _service(net: Network, logs: Path, name: str, host: str, args: list[str],
             env: dict[str, str] | None = None) -> NsProcess:
    common = ["--config", str(CONFIG), "--connect", f"tcp/{net.addr('vehicle')}:{ZENOH_PORT}"]
    return NsProcess(name, net.ns(host), ["service", *args, *common], logs / f"{name}.log", env)


def _wait(what: str, timeout_s: float, predicate: Any, procs: list[NsProcess]) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        for p in procs:
            if not p.alive():
                raise AssertionError(f"{p.name} exited ({p.proc.returncode}) while waiting for "
                                     f"{what}:\n{p.tail()}")
        if time.monotonic() > deadline:
            tails = "\n".join(f"--- {p.name}\n{p.tail(600)}" for p in procs)
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}\n{tails}")
        time.sleep(0.05)


class Observed:
    """Reads the observer's JSON lines incrementally."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = ""
        self.truth: dict[str, list[dict[str, Any]]] = {"follower": [], "target": []}
        self.bridge: list[dict[str, Any]] = []
        self.cmds: list[dict[str, Any]] = []
        self.hello = False

    def poll(self) -> None:
        if not self.path.exists():
            return
        with self.path.open() as fh:
            fh.seek(self._offset)
            chunk = fh.read()
            self._offset = fh.tell()
        text = self._partial + chunk
        lines = text.split("\n")
        self._partial = lines.pop()
        for line in lines:
            if not line:
                continue
            item = json.loads(line)
            kind = item["k"]
            if kind == "truth":
                self.truth.setdefault(item["v"], []).append(item)
            elif kind == "status" and item["svc"] == "mavlink-bridge":
                item["phase"] = item["phase"] or "?"  # the observer's typed bridge_phase
                self.bridge.append(item)
            elif kind == "cmd":
                self.cmds.append(item)
            elif kind == "hello":
                self.hello = True

    def phase(self) -> str:
        return self.bridge[-1]["phase"] if self.bridge else "?"

    def flying_since(self) -> float | None:
        return next((s["t"] for s in self.truth["target"] if s["mode"] == TargetState.FLYING), None)

    def finished_since(self) -> float | None:
        return next((s["t"] for s in self.truth["target"] if s["mode"] == TargetState.FINISHED), None)


def _series(follower: list[tuple[float, Any, Any]], target: list[tuple[float, Any]],
            t0: float) -> dict[str, np.ndarray]:
    """Distance and follower speed on the follower's samples, target interpolated; t from t0."""
    tf = np.array([s[0] for s in follower]) - t0
    pf = np.array([s[1] for s in follower], dtype=float)
    vf = np.array([s[2] for s in follower], dtype=float)
    tt = np.array([s[0] for s in target]) - t0
    pt = np.array([s[1] for s in target], dtype=float)
    pti = np.column_stack([np.interp(tf, tt, pt[:, i]) for i in range(3)])
    return {"t": tf, "d": np.linalg.norm(pti - pf, axis=1), "speed": np.linalg.norm(vf, axis=1),
            "alt": -pf[:, 2], "north": pf[:, 0]}


def _window(s: dict[str, np.ndarray], a: float, b: float) -> dict[str, np.ndarray]:
    sel = (s["t"] >= a) & (s["t"] <= b)
    return {k: v[sel] for k, v in s.items()}


def _single_host_series(tmp: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    out = tmp / "single-host"
    ideal = tmp / "ideal-px4.toml"
    ideal.write_text("[sim]\npx4_realities = false\n")
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "run", "--scenario", SCENARIO, "--source", SOURCE,
         "--mode", "aware", "--no-land", "--quiet", "--out", str(out), "--config", str(ideal)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, f"single-host run failed:\n{proc.stdout}\n{proc.stderr}"
    truth: dict[str, list[VehicleState]] = {"follower": [], "target": []}
    for rec in read_recording(out / "recording.mcap"):
        m = rec.message
        if isinstance(m, VehicleState) and rec.key.endswith("/truth"):
            truth.setdefault(m.vehicle, []).append(m)
    t0 = next(s.stamp for s in truth["target"] if s.mode == TargetState.FLYING)
    series = _series(
        [(s.stamp, s.position_ned_m, s.velocity_ned_mps) for s in truth["follower"]],
        [(s.stamp, s.position_ned_m) for s in truth["target"]], t0)
    return series, json.loads((out / "metrics.json").read_text())


@pytest.fixture
def network() -> Iterator[Network]:
    with network_for_test(HOSTS) as net:
        yield net


def test_that_the_stack_flies_across_three_hosts_and_survives_a_cut_vehicle_link(
    network: Network, tmp_path: Path
) -> None:
    net = network
    logs = tmp_path / "logs"
    logs.mkdir()
    subprocess.run([sys.executable, "-m", "services.cli", "keys", "init", str(tmp_path / "keys")],
                   cwd=REPO, check=True, capture_output=True, timeout=60)
    key_env = {"SAFEFOLLOW__RUNTIME__COMMAND_KEY_FILE": str(tmp_path / "keys" / "command.key")}
    observed = Observed(tmp_path / "vehicle-observer.jsonl")
    procs: list[NsProcess] = []
    t_test = time.monotonic()
    cut: dict[str, float] = {}
    try:
        router = NsProcess("router", net.ns("vehicle"), [
            "service", "router", "--listen", f"tcp/{net.addr('vehicle')}:{ZENOH_PORT}"],
            logs / "router.log")
        procs.append(router)
        _wait("the router to listen", 30, lambda: "started" in router.tail(), procs)
        procs.append(NsProcess("observer", net.ns("vehicle"), [
            "--connect", f"tcp/{net.addr('vehicle')}:{ZENOH_PORT}", "--out", str(observed.path)],
            logs / "observer.log", module="tests.multihost.observer"))
        procs += [
            _service(net, logs, "sim", "vehicle", [
                "sim", "--scenario", SCENARIO, "--seed", "0", "--mavlink-local-port", "14580",
                "--mavlink-remote", "127.0.0.1:14540"], env=IDEAL_PX4_ENV),
            _service(net, logs, "localisation", "sensing", [
                "localisation", "--source", SOURCE, "--seed", "0"]),
            _service(net, logs, "tracker", "ground", [
                "tracker", "--source", SOURCE, "--law", "follow"]),
            _service(net, logs, "safety-filter", "ground", [
                "safety-filter", "--mode", "aware", "--alpha", "1.0", "--rate", "50"],
                env=key_env),
            _service(net, logs, "mavlink-bridge", "vehicle", [
                "mavlink-bridge", "--autopilot", "udpin:127.0.0.1:14540"],
                env={**key_env, "SAFEFOLLOW__RUNTIME__STATUS_PERIOD_S": "0.2"}),
        ]

        def seen() -> bool:
            observed.poll()
            return observed.flying_since() is not None and observed.phase() == "follow"

        _wait("the bridge to take off and follow, and the target to fly", 90, seen, procs)
        t_flying = observed.flying_since()
        assert t_flying is not None
        # --- the cut, CUT_AT_S after the target started (stamps are Unix time, one clock)
        time.sleep(max(0.0, t_flying + CUT_AT_S - time.time()))
        cut["down_unix"] = time.time()
        net.set_link("vehicle", up=False)
        cut["down_done_unix"] = time.time()  # the link is down from here for sure
        time.sleep(CUT_FOR_S)
        cut["up_called_unix"] = time.time()  # ... and until here
        net.set_link("vehicle", up=True)
        cut["up_unix"] = time.time()

        def resumed() -> bool:
            observed.poll()
            return any(b["phase"] == "follow" and b["t"] > cut["up_unix"] for b in observed.bridge)

        _wait("the bridge to follow again after the link returned", 30, resumed, procs)

        def settled() -> bool:
            observed.poll()
            fin = observed.finished_since()
            return fin is not None and time.time() > fin + SETTLE_S

        _wait("the target to finish and the follower to settle", 60, settled, procs)
        observed.poll()
    finally:
        codes = {p.name: p.stop() for p in reversed(procs)}
    multi_wall_s = time.monotonic() - t_test
    assert all(c == 0 for c in codes.values()), f"exit codes {codes}"

    # ---------------------------------------------------------------- what the vehicle saw
    t0 = observed.flying_since()
    assert t0 is not None
    multi = _series([(s["t"], s["p"], s["vel"]) for s in observed.truth["follower"]],
                    [(s["t"], s["p"]) for s in observed.truth["target"]], t0)
    flight = _window(multi, 0.0, TRAJECTORY_END_S + SETTLE_S)
    # Took off and followed.
    assert flight["alt"].min() > 8.0, f"follower altitude {flight['alt'].min():.1f} m"
    assert flight["north"].max() > 8.0, "the follower did not follow the target north"
    # Safe all the way, cut included.
    assert flight["d"].min() >= D_MIN_M, f"min distance {flight['d'].min():.2f} m < {D_MIN_M}"
    # Commands flowed end to end: cmd/safe made on the ground arrived on the vehicle, and the
    # bridge forwarded filter setpoints to MAVLink before and after the cut.
    cut_down, cut_up = cut["down_unix"], cut["up_unix"]
    before = [c for c in observed.cmds if c["rx"] < cut_down]
    after = [c for c in observed.cmds if c["rx"] > cut_up]
    # A command made while the link was surely down ("t", the filter's stamp: one clock
    # across the namespaces) that arrived before it surely came back crossed the cut. Judged
    # on stamps: the observer's own arrival time can be late on a loaded machine, never early.
    during = [c for c in observed.cmds
              if c["t"] > cut["down_done_unix"] and c["rx"] < cut["up_called_unix"]]
    assert len(before) > 50 and len(after) > 50, (len(before), len(after))
    assert not during, f"{len(during)} commands crossed a cut link"
    forwarded = [b["c"].get("bridge.setpoints.filter", b["c"].get("setpoints.filter", 0))
                 for b in observed.bridge]
    assert forwarded and forwarded[-1] > 100, f"bridge forwarded {forwarded[-1:]} setpoints"

    # ---------------------------------------------------------------- the cut
    phases_during = [b["phase"] for b in observed.bridge if cut_down <= b["t"] <= cut_up]
    assert "hold" in phases_during, f"bridge phases during the cut: {sorted(set(phases_during))}"
    first_hold = next(b["t"] for b in observed.bridge if b["t"] >= cut_down and
                      b["phase"] == "hold")
    resumed_at = next(b["t"] for b in observed.bridge if b["t"] > cut_up and
                      b["phase"] == "follow")
    first_cmd_after = min(c["rx"] for c in after)
    in_cut = _window(multi, cut_down - t0, cut_up - t0)
    at_hold = _window(multi, first_hold - t0, cut_up - t0)
    held = _window(multi, cut_up - t0 - 0.5, cut_up - t0)  # the last half second of the cut
    # By arrival, not by stamp (a stalled router delivers the samples late, stamps intact); the
    # window's ends count as arrivals, so a stall that outlasts it is a gap too.
    window = (cut_down - 0.5, cut_up + 0.5)
    arrivals = [s["rx"] for s in observed.truth["follower"] if window[0] <= s["rx"] <= window[1]]
    vehicle_gap_s = float(np.diff([window[0], *arrivals, window[1]]).max())
    assert vehicle_gap_s < VEHICLE_GAP_MAX_S, (
        f"the on-board router stopped routing the vehicle's own truth for {vehicle_gap_s:.2f} s "
        "during the cut")
    assert held["t"].size > 10, "no follower truth seen on the vehicle during the cut"
    last_cmd_before = max(c["rx"] for c in before)

    # ---------------------------------------------------------------- single host
    t_single = time.monotonic()
    single, single_metrics = _single_host_series(tmp_path)
    single_wall_s = time.monotonic() - t_single
    pre_m, pre_s = _window(multi, 0.0, CUT_AT_S), _window(single, 0.0, CUT_AT_S)
    end = (TRAJECTORY_END_S, TRAJECTORY_END_S + SETTLE_S)
    end_m, end_s = _window(multi, *end), _window(single, *end)
    whole_s = _window(single, 0.0, TRAJECTORY_END_S + SETTLE_S)

    multi_e2e_ms = observed.bridge[-1]["c"].get("e2e_latency_p50_us", float("nan")) / 1000.0
    rows = [
        ("link down (ip link down -> up)", f"{cut_up - cut_down:.2f} s"),
        ("commands gap seen on the vehicle", f"{first_cmd_after - last_cmd_before:.2f} s"),
        ("follower speed when cut", f"{in_cut['speed'][0]:.2f} m/s"),
        ("longest gap in truth arriving on the vehicle, cut", f"{vehicle_gap_s:.2f} s"),
        ("bridge HOLD after cut", f"{first_hold - cut_down:.2f} s"),
        ("follower speed at HOLD", f"{at_hold['speed'][0]:.2f} m/s"),
        ("follower speed, last 0.5 s of cut, max", f"{held['speed'].max():.2f} m/s"),
        ("distance during cut, min / max", f"{in_cut['d'].min():.2f} / {in_cut['d'].max():.2f} m"),
        ("first cmd/safe after link up", f"{first_cmd_after - cut_up:.2f} s"),
        ("bridge FOLLOW again after link up", f"{resumed_at - cut_up:.2f} s"),
        ("min distance, whole flight (multi)", f"{flight['d'].min():.2f} m"),
        ("min distance, whole flight (single)", f"{whole_s['d'].min():.2f} m"),
        (f"pre-cut [0,{CUT_AT_S:.0f}] s min: multi / single",
         f"{pre_m['d'].min():.2f} / {pre_s['d'].min():.2f} m"),
        (f"pre-cut [0,{CUT_AT_S:.0f}] s mean: multi / single",
         f"{pre_m['d'].mean():.2f} / {pre_s['d'].mean():.2f} m"),
        ("settled (last 2 s) mean: multi / single",
         f"{end_m['d'].mean():.2f} / {end_s['d'].mean():.2f} m"),
        ("e2e latency p50: multi / single",
         f"{multi_e2e_ms:.1f} / {single_metrics['e2e_latency_ms']['p50']:.1f} ms"),
        ("wall time: multi-host / single-host", f"{multi_wall_s:.0f} / {single_wall_s:.0f} s"),
    ]
    width = max(len(r[0]) for r in rows)
    print("\nmulti-host flight, vehicle link cut (observed on the vehicle):")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    (tmp_path / "partition.json").write_text(json.dumps(dict(rows), indent=2))

    assert held["speed"].max() < HELD_SPEED_MPS, f"held speed {held['speed'].max():.2f} m/s"
    assert flight["d"].min() > whole_s["d"].min() - MIN_TOLERANCE_M
    assert flight["d"].min() < whole_s["d"].min() + MIN_LATE_APPROACH_M
    assert abs(pre_m["d"].min() - pre_s["d"].min()) < MIN_TOLERANCE_M
    assert abs(pre_m["d"].mean() - pre_s["d"].mean()) < PRE_CUT_MEAN_TOLERANCE_M
    assert abs(end_m["d"].mean() - end_s["d"].mean()) < SETTLED_TOLERANCE_M
    assert resumed_at - cut_up < 10.0
