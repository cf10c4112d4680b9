"""Fly PX4 SITL through a seeded sequence of velocity setpoints and record what it did.

    SAFEFOLLOW_PX4_SITL=... python -m tests.px4.probe_response --out response.json [--seed 0]

Starts a fresh PX4 in its own namespace (as the PX4 tier does) and, inside it, streams
SET_POSITION_TARGET_LOCAL_NED velocity setpoints at 50 Hz: a climb, then ``--duration`` s of
segments like the ones the robust filter sends (escapes at 11 m/s level, 3 m/s up, 1.5 m/s down,
follow-like commands ≤ 4 m/s, stops, reversals), 0.1–2.5 s each; then it lands and waits until
PX4 reports disarmed. It records every setpoint change (wall time of the first datagram),
PX4's estimate (LOCAL_POSITION_NED) and SIH's truth (HIL_STATE_QUATERNION on UDP 19410), each
with its arrival wall time. ``--analyse`` compares the record with the robust filter's flight
model (services.evaluation.flight_model; docs/px4.md, "The velocity response").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from enum import StrEnum
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

SETPOINT_PERIOD_S = 0.02
# velocity only: ignore position, acceleration, yaw, yaw rate (MAV_FRAME_LOCAL_NED)
_VELOCITY_ONLY_MASK = 0b0000_1101_1100_0111
_PX4_OFFBOARD_MAIN_MODE = 6
_ALT_LOW_M, _ALT_HIGH_M = 15.0, 45.0


class Segment(StrEnum):
    """What a setpoint is, as recorded; the first three are not part of the scripted flight."""

    GROUND = "ground"
    CLIMB = "climb"
    HOVER = "hover"
    LEVEL_ESCAPE = "level_escape"
    FOLLOW = "follow"
    UP_ESCAPE = "up_escape"
    DOWN_ESCAPE = "down_escape"
    STOP = "stop"
    REVERSE = "reverse"


_UNSCRIPTED = (Segment.GROUND, Segment.CLIMB, Segment.HOVER)


def _segments(seed: int, duration_s: float) -> list[tuple[Segment, float, float]]:
    """(kind, heading rad, hold s): the altitude decides up or down when it runs out."""
    import numpy as np

    rng = np.random.default_rng(seed)
    kinds = [Segment.LEVEL_ESCAPE, Segment.FOLLOW, Segment.UP_ESCAPE, Segment.DOWN_ESCAPE,
             Segment.STOP, Segment.REVERSE]
    weights = np.array([0.3, 0.25, 0.1, 0.1, 0.1, 0.15])
    out: list[tuple[Segment, float, float]] = []
    total = 0.0
    while total < duration_s:
        kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
        hold = float(rng.uniform(0.1, 2.5))
        out.append((kind, float(rng.uniform(-math.pi, math.pi)), hold))
        total += hold
    return out


def _command(kind: Segment, heading: float, last: tuple[float, float, float], alt_m: float,
             rng_val: float) -> tuple[float, float, float]:
    c, s = math.cos(heading), math.sin(heading)
    if kind is Segment.LEVEL_ESCAPE:
        u = (11.0 * c, 11.0 * s, 0.0)
    elif kind is Segment.UP_ESCAPE:
        u = (6.0 * c, 6.0 * s, -3.0)
    elif kind is Segment.DOWN_ESCAPE:
        u = (6.0 * c, 6.0 * s, 1.5)
    elif kind is Segment.FOLLOW:
        u = (4.0 * rng_val * c, 4.0 * rng_val * s, 1.5 * (rng_val - 0.5))
    elif kind is Segment.REVERSE:
        u = (-last[0], -last[1], -last[2])
    else:
        u = (0.0, 0.0, 0.0)
    # keep the vehicle between 15 and 45 m above home whatever the draw
    if alt_m < _ALT_LOW_M and u[2] > 0.0:
        u = (u[0], u[1], -abs(u[2]) - 0.5)
    if alt_m > _ALT_HIGH_M and u[2] < 0.0:
        u = (u[0], u[1], abs(u[2]) * 0.5 + 0.5)
    return u


def fly(out_path: Path, seed: int, duration_s: float, arm_timeout_s: float) -> int:
    """Inside PX4's namespace: arm, climb, fly the segments, land; write the record."""
    import numpy as np
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection("udpin:127.0.0.1:14540", source_system=254,
                                      source_component=190)
    truth = mavutil.mavlink_connection("udpin:127.0.0.1:19410")
    rec: dict = {"seed": seed, "setpoints": [], "estimate": [], "truth": [], "events": []}
    hb = conn.wait_heartbeat(timeout=60)
    if hb is None:
        print("no HEARTBEAT", file=sys.stderr)
        return 1
    sysid = hb.get_srcSystem()
    t_boot = time.time()
    u = (0.0, 0.0, 0.0)
    alt_m = 0.0
    next_send = time.time()
    last_hb = 0.0

    def pump(until_s: float) -> None:
        nonlocal next_send, last_hb, alt_m
        while True:
            now = time.time()
            if now >= next_send:
                conn.mav.set_position_target_local_ned_send(
                    0, sysid, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, _VELOCITY_ONLY_MASK,
                    0, 0, 0, u[0], u[1], u[2], 0, 0, 0, 0, 0)
                next_send += SETPOINT_PERIOD_S
            if now - last_hb >= 1.0:
                conn.mav.heartbeat_send(18, 8, 0, 0, 0)
                last_hb = now
            for m in iter(lambda: conn.recv_match(blocking=False), None):
                t = m.get_type()
                if t == "LOCAL_POSITION_NED":
                    rec["estimate"].append([time.time(), m.time_boot_ms / 1e3, m.x, m.y, m.z,
                                            m.vx, m.vy, m.vz])
                    alt_m = -m.z
                elif t == "COMMAND_ACK":
                    rec["events"].append([time.time(), "ack", m.command, m.result])
            for m in iter(lambda: truth.recv_match(blocking=False), None):
                if m.get_type() == "HIL_STATE_QUATERNION":
                    rec["truth"].append([time.time(), m.time_usec / 1e6, m.lat / 1e7,
                                         m.lon / 1e7, m.alt / 1e3, m.vx / 100.0,
                                         m.vy / 100.0, m.vz / 100.0])
            if now >= until_s:
                return
            time.sleep(0.002)

    def set_u(new: tuple[float, float, float], kind: Segment) -> None:
        nonlocal u, next_send
        u = new
        next_send = time.time()  # the new command goes out now, not at the next period
        rec["setpoints"].append([time.time(), *u, kind.value])

    # arm and switch to offboard once PX4 accepts (it refuses until its estimator is ready)
    set_u((0.0, 0.0, 0.0), Segment.GROUND)
    armed = False
    deadline = time.time() + arm_timeout_s
    while time.time() < deadline and not armed:
        conn.mav.command_long_send(sysid, 1, 176, 0, 1, _PX4_OFFBOARD_MAIN_MODE, 0, 0, 0, 0, 0)
        conn.mav.command_long_send(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        pump(time.time() + 1.0)
        armed = any(e[1] == "ack" and e[2] == 400 and e[3] == 0 for e in rec["events"])
    if not armed:
        print("PX4 did not accept arming", file=sys.stderr)
        rec["error"] = "not armed"
        out_path.write_text(json.dumps(rec))
        return 1
    rec["armed_after_s"] = time.time() - t_boot
    conn.mav.command_long_send(sysid, 1, 176, 0, 1, _PX4_OFFBOARD_MAIN_MODE, 0, 0, 0, 0, 0)
    set_u((0.0, 0.0, -3.0), Segment.CLIMB)
    pump(time.time() + 8.0)
    set_u((0.0, 0.0, 0.0), Segment.HOVER)
    pump(time.time() + 3.0)
    rng = np.random.default_rng(seed + 1)
    for kind, heading, hold in _segments(seed, duration_s):
        set_u(_command(kind, heading, u, alt_m, float(rng.uniform())), kind)
        pump(time.time() + hold)
    set_u((0.0, 0.0, 0.0), Segment.HOVER)
    pump(time.time() + 3.0)
    conn.mav.command_long_send(sysid, 1, 21, 0, 0, 0, 0, 0, math.nan, math.nan, math.nan)
    land_deadline = time.time() + 90.0
    landed = False
    while time.time() < land_deadline and not landed:
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if m is not None and m.get_srcComponent() == 1:
            landed = not (m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    rec["landed_disarmed"] = landed
    out_path.write_text(json.dumps(rec))
    return 0 if landed else 1


def load_record(rec: dict):
    """The JSON record as a :class:`FlightRecord` on the wall clock, truth in NED from its first
    sample, and the window of the scripted segments."""
    import numpy as np
    import pymap3d

    from services.evaluation.flight_model import FlightRecord

    sp = rec["setpoints"]
    est = np.array(rec["estimate"], float)
    tru = np.array(rec["truth"], float)
    n, e, d = pymap3d.geodetic2ned(tru[:, 2], tru[:, 3], tru[:, 4], tru[0, 2], tru[0, 3],
                                   tru[0, 4])
    scripted = [k for k, s in enumerate(sp) if Segment(s[4]) not in _UNSCRIPTED]
    window = (float(sp[scripted[0]][0]), float(sp[scripted[-1] + 1][0]))
    record = FlightRecord(
        setpoint_t_s=np.array([s[0] for s in sp]),
        setpoint_ned_mps=np.array([s[1:4] for s in sp], float),
        estimate_t_s=est[:, 0],
        estimate_pos_ned_m=est[:, 2:5],
        estimate_vel_ned_mps=est[:, 5:8],
        truth_t_s=tru[:, 0],
        truth_pos_ned_m=np.stack([n, e, d], axis=1),
        truth_vel_ned_mps=tru[:, 5:8],
    )
    return record, window


def analyse(rec: dict) -> dict:
    """The deviation envelope against the default robust configuration and the dead time that
    fits best (services.evaluation.flight_model)."""
    from services.evaluation import flight_model
    from services.safety_filter.config import FilterConfig

    record, window = load_record(rec)
    cfg = FilterConfig()
    env = flight_model.envelope(cfg, record, window)
    delays = flight_model.response_delay_s(cfg, record, window,
                                           [0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3])
    pick = [0.2, 0.5, 1.0, 1.5, 2.0, 3.0]
    rows = {f"{t:g}": (round(float(env.estimate_m[k]), 3), round(float(env.truth_m[k]), 3))
            for t in pick for k in [round(t / 0.05)]}
    return {
        "window_s": window[1] - window[0],
        "starts": env.starts,
        "ball_slope_mps": round(env.ball_slope_mps, 3),
        "needed_slope_estimate_mps": round(env.needed_slope_estimate_mps, 3),
        "needed_slope_truth_mps": round(env.needed_slope_truth_mps, 3),
        "estimate_offset_drift_m": round(env.estimate_offset_drift_m, 3),
        "truth_outside_ball": round(env.truth_outside_ball, 4),
        "deviation_at_tau_estimate_truth_m": rows,
        "needed_truth_slope_by_dead_time": {f"{k:g}": round(v, 3) for k, v in delays.items()},
        "estimate_rate_hz": len(rec["estimate"]) / (rec["estimate"][-1][0] - rec["estimate"][0][0]),
        "truth_rate_hz": len(rec["truth"]) / (rec["truth"][-1][0] - rec["truth"][0][0]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=120.0, help="s of scripted segments")
    p.add_argument("--fly", action="store_true", help="(inside the namespace) fly and record")
    p.add_argument("--arm-timeout", type=float, default=150.0)
    p.add_argument("--emulation", action="store_true",
                   help="fly the product's PX4 emulation instead of PX4 SITL")
    p.add_argument("--analyse", action="store_true",
                   help="do not fly: compare the record in --out with the flight model")
    args = p.parse_args(argv)
    out = Path(args.out).resolve()
    if args.analyse:
        print(json.dumps(analyse(json.loads(out.read_text())), indent=1))
        return 0
    if args.fly:
        return fly(out, args.seed, args.duration, args.arm_timeout)
    from tests.px4.sitl import REPO, Px4Sitl

    fly_args = [sys.executable, "-m", "tests.px4.probe_response", "--fly", "--out", str(out),
                "--seed", str(args.seed), "--duration", str(args.duration)]
    timeout_s = args.duration + args.arm_timeout + 150
    if args.emulation:
        return _fly_emulation(fly_args, timeout_s)
    with tempfile.TemporaryDirectory(prefix="sfpx4r-") as tmp, Px4Sitl(Path(tmp)) as px4:
        proc = subprocess.run(px4.exec_args(*fly_args), cwd=REPO, timeout=timeout_s,
                              check=False)
    return proc.returncode


def _fly_emulation(fly_args: list[str], timeout_s: float) -> int:
    """The same flight against the product's PX4 emulation (services.sim.px4_standalone,
    realities on), in a namespace of its own."""
    import uuid

    from tests.px4.sitl import REPO

    ns = f"sfemu-{uuid.uuid4().hex[:8]}"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    emu = None
    try:
        subprocess.run(["ip", "-n", ns, "link", "set", "lo", "up"], check=True)
        emu = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", "services.sim.px4_standalone",
             "--hil-state-port", "19410"], cwd=REPO)
        proc = subprocess.run(["ip", "netns", "exec", ns, *fly_args], cwd=REPO,
                              timeout=timeout_s, check=False)
        return proc.returncode
    finally:
        if emu is not None:
            emu.terminate()
            try:
                emu.wait(timeout=5)
            except subprocess.TimeoutExpired:
                emu.kill()
        subprocess.run(["ip", "netns", "del", ns], check=False)


if __name__ == "__main__":
    sys.exit(main())
