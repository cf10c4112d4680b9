"""Measure PX4's offboard-loss behaviour: arm, climb in OFFBOARD by velocity, stop the
setpoint stream, and time every mode change PX4 reports after it. Run inside PX4's netns.

    python -m tests.px4.probe_loss --out loss.json [--timeout S]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--timeout", type=float, default=120.0)
    args = p.parse_args(argv)
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:14540", source_system=254,
                                      source_component=191)
    deadline = time.time() + args.timeout
    hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
    if hb is None:
        return 1
    sysid = hb.get_srcSystem()
    out: dict = {"modes": []}
    last = {"mode": None}

    def pump(seconds: float, stream: bool, vz: float = -1.0) -> None:
        end = time.time() + seconds
        next_sp = 0.0
        while time.time() < end:
            if stream and time.time() >= next_sp:
                next_sp = time.time() + 0.05
                conn.mav.set_position_target_local_ned_send(
                    0, sysid, 1, 1, 0b0000_1101_1100_0111, 0, 0, 0, 0, 0, vz, 0, 0, 0, 0, 0)
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.02)
            if msg is not None and msg.get_srcComponent() == 1:
                mode = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
                if mode != last["mode"]:
                    last["mode"] = mode
                    out["modes"].append([time.time(), list(mode), bool(msg.base_mode & 128)])

    armed = False
    while time.time() < deadline and not armed:
        conn.mav.heartbeat_send(18, 8, 0, 0, 0)
        conn.mav.command_long_send(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        armed = ack is not None and ack.command == 400 and ack.result == 0
    if not armed:
        return 1
    out["armed_unix"] = time.time()
    pump(1.0, True)
    conn.mav.command_long_send(sysid, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)  # DO_SET_MODE OFFBOARD
    pump(6.0, True)
    out["stop_unix"] = time.time()
    pump(10.0, False)
    conn.mav.command_long_send(sysid, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0)  # NAV_LAND
    out["after_stop"] = [[round(t - out["stop_unix"], 2), m, a] for t, m, a in out["modes"]
                         if t > out["stop_unix"]]
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
