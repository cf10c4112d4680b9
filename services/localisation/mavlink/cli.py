"""Command line of ``safefollow service localisation --source mavlink`` (also runnable as
``python -m services.localisation.mavlink.cli``): flags over the config file's section."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from schemas.keys import InvalidKeyError
from services.localisation.mavlink.config import (
    CONFIG_SECTION,
    MavlinkSourceConfig,
    converter_from_config,
)
from services.localisation.mavlink.service import run_mavlink_source
from services.runtime import load_config
from services.runtime.args import runtime_overrides, service_parser


def _parse_origin(text: str) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--origin {text!r}: expected LAT,LON,ALT") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"--origin {text!r}: expected LAT,LON,ALT")
    return values


def _parse_pair(text: str, flag: str) -> tuple[str, str]:
    key, sep, name = text.partition("=")
    if not sep or not key or not name:
        raise argparse.ArgumentTypeError(f"{flag} {text!r}: expected KEY=VEHICLE")
    return key.strip(), name.strip()


def _parse_local_frame(text: str) -> tuple[str, dict[str, Any]]:
    name, values = _parse_pair(text, "--local-frame")
    try:
        nums = [float(v) for v in values.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--local-frame {text!r}: expected V=N,E,D[,YAW]"
        ) from None
    if len(nums) not in (3, 4):
        raise argparse.ArgumentTypeError(f"--local-frame {text!r}: expected V=N,E,D[,YAW]")
    frame: dict[str, Any] = {"offset_ned_m": nums[:3]}
    if len(nums) == 4:
        frame["yaw_deg"] = nums[3]
    return name, frame


def build_parser() -> argparse.ArgumentParser:
    parser = service_parser(
        "safefollow service localisation --source mavlink",
        "positions from MAVLink (GLOBAL_POSITION_INT, ODOMETRY, ADSB_VEHICLE)",
    )
    parser.add_argument(
        "--source", choices=["mavlink"], help="(routing by the localisation service)"
    )
    parser.add_argument(
        "--listen-mavlink", metavar="URL", help="pymavlink URL, e.g. udpin:0.0.0.0:14550"
    )
    parser.add_argument(
        "--origin",
        type=_parse_origin,
        metavar="LAT,LON,ALT",
        help="geodetic origin of the NED frame (deg, deg, m AMSL)",
    )
    parser.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="SYSID=VEHICLE",
        type=lambda t: _parse_pair(t, "--map"),
        help="MAVLink sysid to vehicle",
    )
    parser.add_argument(
        "--map-icao",
        action="append",
        default=[],
        metavar="HEX=VEHICLE",
        type=lambda t: _parse_pair(t, "--map-icao"),
        help="ICAO address to vehicle",
    )
    parser.add_argument(
        "--local-frame",
        action="append",
        default=[],
        metavar="V=N,E,D[,YAW]",
        type=_parse_local_frame,
        help="vehicle V's ODOMETRY frame origin in our NED (m) and FRD heading (deg)",
    )
    parser.add_argument("--source-name", help="source chunk of the pose key (default mavlink)")
    parser.add_argument("--max-speed", type=float, help="jump gate: max plausible speed (m/s)")
    parser.add_argument("--adsb-latency", type=float, help="assumed ADSB_VEHICLE age (s)")
    parser.add_argument("--scope", help="status key scope (default system)")
    return parser


def overrides_from_args(args: argparse.Namespace) -> dict[str, Any]:
    overrides = runtime_overrides(args)
    if args.listen_mavlink:
        overrides["listen_mavlink"] = args.listen_mavlink
    if args.origin is not None:
        overrides["origin"] = args.origin
    if args.map:
        sysids: dict[int, str] = {}
        for key, name in args.map:
            try:
                sysids[int(key)] = name
            except ValueError:
                raise argparse.ArgumentTypeError(f"--map {key}={name}: sysid not an int") from None
        overrides["vehicles"] = sysids
    if args.map_icao:
        overrides["icao_vehicles"] = dict(args.map_icao)
    if args.local_frame:
        overrides["local_frames"] = dict(args.local_frame)
    if args.scope:
        overrides["scope"] = args.scope
    conv = {
        k: v
        for k, v in (
            ("source", args.source_name),
            ("max_speed_mps", args.max_speed),
            ("adsb_latency_s", args.adsb_latency),
        )
        if v is not None
    }
    if conv:
        overrides["converter"] = conv
    return overrides


def main_mavlink(argv: Sequence[str]) -> int:
    """``safefollow service localisation --source mavlink ...``."""
    parser = build_parser()
    args = parser.parse_args(list(argv))
    try:
        overrides = overrides_from_args(args)
    except argparse.ArgumentTypeError as exc:
        parser.error(str(exc))
    cfg = load_config(MavlinkSourceConfig, args.config, section=CONFIG_SECTION, overrides=overrides)
    if cfg.origin is None:
        parser.error("--origin LAT,LON,ALT is required (or origin in the config file)")
    try:
        converter_from_config(cfg)  # validate maps before opening anything
    except (ValueError, InvalidKeyError) as exc:
        parser.error(str(exc))
    return run_mavlink_source(cfg)


if __name__ == "__main__":
    from services.runtime.config import ConfigError

    try:
        sys.exit(main_mavlink(sys.argv[1:]))
    except ConfigError as exc:
        sys.stderr.write(f"localisation-mavlink: {exc}\n")
        sys.exit(2)
