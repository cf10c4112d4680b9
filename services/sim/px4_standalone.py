"""Run one emulated PX4 + vehicle model at real time over UDP MAVLink, without zenoh.

    python -m services.sim.px4_standalone --local-port 14580 --remote-port 14540 [--sysid 1]
        [--param COM_OF_LOSS_T=0.5 ...] [--ideal] [--clock-rate R] [--hil-state-port 19410]

Defaults are :class:`AutopilotConfig`'s (the only copy): PX4 v1.15.4's parameter values, SIH's
home, and PX4's realities on (a slow clock, estimate errors, pre-fix drift, arming refused
until the estimator is ready). ``--ideal`` switches the realities off. ``--param`` sets PX4
parameters before the start, as ``start.sh PARAM=VALUE`` does for PX4 SITL.

SIGTERM / SIGINT stop it cleanly (exit 0 within 1 s).
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import math
import socket
import sys
import threading
import time

from services.mavlink_common import mavlink2
from services.runtime.signals import SignalWatcher, stop_and_name_a_hang
from services.sim.autopilot import (
    AutopilotConfig,
    OffboardLossAction,
    Px4AutopilotCore,
    ned_to_geodetic,
)
from services.sim.mavlink_endpoint import MavlinkUdpEndpoint
from services.sim.vehicle import MulticopterModel

log = logging.getLogger("services.sim.px4_standalone")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="PX4 SITL-like MAVLink autopilot emulation")
    p.add_argument("--local-host", default="0.0.0.0")
    p.add_argument("--local-port", type=int, default=14580)
    p.add_argument("--remote-host", default="127.0.0.1")
    p.add_argument("--remote-port", type=int, default=14540)
    p.add_argument("--sysid", type=int, default=None)
    p.add_argument("--estimator-ready-delay", type=float, default=None, metavar="S")
    p.add_argument(
        "--offboard-loss-timeout", type=float, default=None, metavar="S", help="COM_OF_LOSS_T"
    )
    p.add_argument(
        "--offboard-loss-action",
        type=int,
        default=None,
        choices=[int(a) for a in OffboardLossAction],
        help="COM_OBL_RC_ACT",
    )
    p.add_argument(
        "--failsafe-delay",
        type=float,
        default=None,
        metavar="S",
        help="COM_FAIL_ACT_T: delay between offboard loss and the failsafe action",
    )
    p.add_argument("--ideal", action="store_true",
                   help="PX4's realities off: exact clock, estimate = truth, no pre-fix drift")
    p.add_argument("--clock-rate", type=float, default=None,
                   help="PX4 boot-clock seconds per wall second")
    p.add_argument("--estimate-error", type=float, nargs=2, default=None,
                   metavar=("XY_M", "Z_M"), help="amplitudes of the estimate's position error")
    p.add_argument("--prefix-drift", type=float, default=None, metavar="MPS",
                   help="estimate drift before the estimator is ready")
    p.add_argument("--home", type=float, nargs=3, default=None,
                   metavar=("LAT", "LON", "ALT"), help="home (deg, deg, m AMSL); default SIH's")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a PX4 parameter before the start (repeatable)")
    p.add_argument("--physics-rate", type=float, default=250.0, metavar="HZ")
    p.add_argument(
        "--initial-ned", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("N", "E", "D")
    )
    p.add_argument("--initial-yaw", type=float, default=0.0, metavar="RAD")
    p.add_argument("--seed", type=int, default=0, help="vehicle and estimator seed")
    p.add_argument("--log-level", default="INFO")
    p.add_argument(
        "--hil-state-port",
        type=int,
        default=0,
        metavar="PORT",
        help="also send true state as HIL_STATE_QUATERNION at 50 Hz to this UDP port on "
        "127.0.0.1, as PX4's SIH does on its display port (19410); 0: off",
    )
    return p


class HilStateSender:
    """True vehicle state as HIL_STATE_QUATERNION, like PX4 SIH's display link (UDP 19410).

    Called from the endpoint's tick (under its lock) and rate-limited to 50 Hz.
    """

    PERIOD_S = 0.02

    def __init__(self, core: Px4AutopilotCore, address: tuple[str, int], sysid: int) -> None:
        self._core = core
        self._address = address
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self._next_s = 0.0

    def __call__(self, now_s: float) -> None:
        if now_s < self._next_s:
            return
        self._next_s = now_s + self.PERIOD_S
        cfg = self._core.config
        truth = self._core.vehicle.state
        lat, lon, alt = ned_to_geodetic(
            cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_amsl_m, truth.position_ned_m
        )
        cr, sr = math.cos(truth.roll_rad / 2), math.sin(truth.roll_rad / 2)
        cp, sp = math.cos(truth.pitch_rad / 2), math.sin(truth.pitch_rad / 2)
        cy, sy = math.cos(truth.yaw_rad / 2), math.sin(truth.yaw_rad / 2)
        q = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
             cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]
        v = truth.velocity_ned_mps
        a = truth.acceleration_ned_mps2
        msg = self._mav.hil_state_quaternion_encode(
            int(self._core.boot_clock_s(now_s) * 1e6), q, truth.rollspeed_radps,
            truth.pitchspeed_radps, truth.yawspeed_radps,
            int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
            int(v[0] * 100), int(v[1] * 100), int(v[2] * 100),
            int(math.hypot(v[0], v[1]) * 100), int(math.hypot(v[0], v[1]) * 100),
            int(a[0] / 9.80665 * 1000), int(a[1] / 9.80665 * 1000), int(a[2] / 9.80665 * 1000),
        )
        try:
            self._sock.sendto(msg.pack(self._mav), self._address)
        except OSError as exc:  # nobody listening is fine, as for PX4
            log.debug("HIL state send failed: %s", exc)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    given: dict[str, object] = {
        "system_id": args.sysid,
        "estimator_ready_delay_s": args.estimator_ready_delay,
        "offboard_loss_timeout_s": args.offboard_loss_timeout,
        "offboard_loss_action": (
            None if args.offboard_loss_action is None
            else OffboardLossAction(args.offboard_loss_action)
        ),
        "failsafe_action_delay_s": args.failsafe_delay,
        "clock_rate": args.clock_rate,
        "prefix_drift_mps": args.prefix_drift,
        "estimate_seed": args.seed,
    }
    if args.estimate_error is not None:
        given["estimate_error_xy_m"], given["estimate_error_z_m"] = args.estimate_error
    if args.home is not None:
        given["home_lat_deg"], given["home_lon_deg"], given["home_alt_amsl_m"] = args.home
    overrides = {k: v for k, v in given.items() if v is not None}
    config = AutopilotConfig.ideal(**overrides) if args.ideal else AutopilotConfig(**overrides)
    vehicle = MulticopterModel(
        initial_position_ned_m=tuple(args.initial_ned),
        initial_yaw_rad=args.initial_yaw,
        seed=args.seed,
    )
    core = Px4AutopilotCore(vehicle, config, boot_time_s=time.monotonic())
    for text in args.param:
        name, sep, value = text.partition("=")
        try:
            ok = bool(sep) and core.set_param(name.strip(), float(value))
        except ValueError:
            ok = False
        if not ok:
            log.error("--param %s: unknown parameter or value refused", text)
            return 2
    on_tick = None
    if args.hil_state_port:
        on_tick = HilStateSender(core, ("127.0.0.1", args.hil_state_port), config.system_id)
    endpoint = MavlinkUdpEndpoint(
        core,
        local_host=args.local_host,
        local_port=args.local_port,
        remote_host=args.remote_host,
        remote_port=args.remote_port,
        physics_rate_hz=args.physics_rate,
        on_tick=on_tick,
    )
    stop = threading.Event()

    with SignalWatcher(lambda sig: stop_and_name_a_hang(stop, sig, log)):
        try:
            endpoint.start()
        except OSError as e:
            log.error("cannot bind %s:%d: %s", args.local_host, args.local_port, e)
            return 2
        try:
            while not stop.wait(5.0):
                st = endpoint.stats()
                log.debug(
                    "ticks=%d dropped=%d max_late=%.4fs tx=%d rx=%d",
                    st.ticks,
                    st.ticks_dropped,
                    st.max_tick_lateness_s,
                    st.tx_messages,
                    st.rx_datagrams,
                )
        finally:
            endpoint.stop(timeout_s=0.8)
        faulthandler.cancel_dump_traceback_later()
        st = endpoint.stats()
        log.info(
            "stopped: ticks=%d dropped=%d tx=%d rx=%d",
            st.ticks,
            st.ticks_dropped,
            st.tx_messages,
            st.rx_datagrams,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
