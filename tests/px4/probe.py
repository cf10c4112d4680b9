"""Probe a PX4 (or the emulation) on the offboard link; run inside the autopilot's namespace.

    python -m tests.px4.probe --out probe.json [--timeout S] [--arm]

Binds ``udpin:127.0.0.1:14540`` (where PX4 sends), waits for the first HEARTBEAT and writes
its identity and wall time. With ``--arm`` it then asks to arm once a second until PX4
accepts (recording each refusal and PX4's STATUSTEXTs), disarms, and records the time of the
first acceptance, the HOME_POSITION values seen and the rate of PX4's clock against wall
time (``time_boot_ms`` of LOCAL_POSITION_NED) over the wait. Exit 0 on success, 1 otherwise.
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
    p.add_argument("--url", default="udpin:127.0.0.1:14540")
    p.add_argument("--out", required=True)
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--arm", action="store_true")
    p.add_argument("--params", nargs="*", default=[], metavar="NAME",
                   help="read these parameters (PARAM_REQUEST_READ) and record value and type")
    p.add_argument("--expect-landed", action="store_true",
                   help="after the HEARTBEAT, wait until PX4 itself reports disarmed and on "
                   "the ground (HEARTBEAT base_mode, EXTENDED_SYS_STATE)")
    args = p.parse_args(argv)
    t0 = time.time()
    conn = mavutil.mavlink_connection(args.url, source_system=254, source_component=190)
    out: dict = {"probe_start_unix": t0}
    deadline = t0 + args.timeout
    hb = None
    while time.time() < deadline:
        msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if msg is not None and msg.get_srcComponent() == 1:
            hb = msg
            break
    if hb is None:
        print("no HEARTBEAT", file=sys.stderr)
        return 1
    out.update(heartbeat_unix=time.time(), autopilot=hb.autopilot, type=hb.type,
               system=hb.get_srcSystem())
    if args.params:
        out["params"] = _params(conn, hb.get_srcSystem(), args.params, deadline)
    if args.arm:
        out.update(_arm(conn, hb.get_srcSystem(), deadline))
    if args.expect_landed:
        out.update(_landed(conn, deadline))
    conn.close()
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    ok = (not args.arm or out.get("arm_accepted_unix")) and (
        not args.expect_landed or out.get("landed_disarmed"))
    return 0 if ok else 1


def _params(conn, sysid: int, names: list[str], deadline: float) -> dict:
    """name -> [value as sent in the float field, MAV_PARAM_TYPE, value decoded bytewise]."""
    import struct

    got: dict = {}
    for name in names:
        for _ in range(5):
            conn.mav.param_request_read_send(sysid, 1, name.encode(), -1)
            msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            while msg is not None and msg.param_id != name:
                msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
            if msg is not None:
                raw = struct.pack("<f", msg.param_value)
                decoded = (struct.unpack("<i", raw)[0] if msg.param_type == 6
                           else msg.param_value)
                got[name] = [msg.param_value, msg.param_type, decoded, msg.param_count]
                break
        if time.time() > deadline:
            break
    return got


def _landed(conn, deadline: float) -> dict:
    """PX4's own word: disarmed (no SAFETY_ARMED bit) and MAV_LANDED_STATE_ON_GROUND."""
    armed = landed_state = None
    while time.time() < deadline:
        msg = conn.recv_match(type=["HEARTBEAT", "EXTENDED_SYS_STATE"], blocking=True,
                              timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & 128)
        elif msg.get_type() == "EXTENDED_SYS_STATE":
            landed_state = int(msg.landed_state)
        if armed is False and landed_state == 1:
            return {"landed_disarmed": True, "landed_unix": time.time()}
    return {"landed_disarmed": False, "last_armed": armed, "last_landed_state": landed_state}


def _arm(conn, sysid: int, deadline: float) -> dict:
    res: dict = {"arm_refusals": 0, "statustext": [], "home": [], "arm_results": {}}
    clock: list[tuple[float, float]] = []
    last_try = 0.0
    while time.time() < deadline:
        now = time.time()
        if now - last_try >= 1.0:
            last_try = now
            # a companion announces itself (MAV_TYPE_ONBOARD_CONTROLLER), as the bridge does
            conn.mav.heartbeat_send(18, 8, 0, 0, 0)
            conn.mav.command_long_send(sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is None:
            continue
        t = msg.get_type()
        res.setdefault("types", {})[t] = res.setdefault("types", {}).get(t, 0) + 1
        if t == "STATUSTEXT" and len(res["statustext"]) < 50:
            res["statustext"].append([round(time.time(), 2), msg.text])
        elif t == "HOME_POSITION":
            res["home"].append([msg.latitude, msg.longitude, msg.altitude])
        elif t == "LOCAL_POSITION_NED":
            clock.append((time.time(), msg.time_boot_ms / 1000.0))
        elif t == "COMMAND_ACK" and msg.command == 400:
            key = str(msg.result)
            res["arm_results"][key] = res["arm_results"].get(key, 0) + 1
            if msg.result == 0:
                res["arm_accepted_unix"] = time.time()
                conn.mav.command_long_send(sysid, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)
                break
            res["arm_refusals"] += 1
    if len(clock) > 10:
        (w0, b0), (w1, b1) = clock[0], clock[-1]
        res["clock_rate"] = (b1 - b0) / (w1 - w0)  # PX4 seconds per wall second
        res["clock_span_s"] = w1 - w0
    return res


if __name__ == "__main__":
    sys.exit(main())
