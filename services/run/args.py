"""The command lines of ``safefollow run`` and ``safefollow up``: what the target flies, every
safety parameter, checked before anything starts."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from pydantic import ValidationError

from schemas.models import FilterTrigger, LocalisationSource, NominalLaw, Scenario
from services.run.launcher import DEFAULT_COMPOSE
from services.runtime.args import _Parser
from services.runtime.config import ConfigError, load_config
from services.safety_filter.config import (
    add_safety_arguments,
    safety_compose_variables,
    safety_overrides,
)
from services.safety_filter.service import SafetyFilterServiceConfig
from services.sim.core import SimConfig
from services.sim.trajectories import read_track_csv, start_distance_m
from services.tracker.nominal import NominalConfig

SCENARIOS = tuple(Scenario)
SOURCES = tuple(LocalisationSource)
DESCRIPTION = "``safefollow run`` and ``safefollow up``."


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="safefollow run", description=DESCRIPTION)
    add_stack_arguments(p)
    p.add_argument("--source", choices=SOURCES, default="mocap")
    p.add_argument("--law", choices=tuple(NominalLaw), default=NominalLaw.FOLLOW)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--filter-rate", type=float, default=None,
                   help="filter deadline rate (Hz); with --filter-trigger clock its tick rate")
    p.add_argument("--filter-trigger", choices=tuple(FilterTrigger), default=None,
                   help="track (default): a new track runs the filter at once; clock: a "
                   "fixed-rate loop")
    p.add_argument("--out", default="out/run", help="output directory")
    p.add_argument("--prefix", default="safefollow")
    p.add_argument("--compose", default=str(DEFAULT_COMPOSE))
    p.add_argument("--timeout", type=float, default=120.0, help="give up after (s)")
    p.add_argument("--no-land", dest="land", action="store_false", help="skip landing")
    p.add_argument(
        "--autopilot",
        metavar="MAVLINK_URL",
        help="fly an external autopilot (PX4 SITL/hardware, or a second sim) instead of the "
        "built-in one: the bridge's connection, e.g. udpin:0.0.0.0:14540; the sim then only "
        "flies the target",
    )
    p.add_argument(
        "--autopilot-state",
        default="udpin:0.0.0.0:19410",
        metavar="MAVLINK_URL",
        help="with --autopilot: where the follower's true state arrives as "
        "HIL_STATE_QUATERNION (PX4 SIH display port); else its telemetry is used",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault, e.g. kill:safety-filter@6s, freeze:safety-filter@6s+2s, "
        "dropout:gps@5s+3s, latency:gps@5s+3s=500ms, corrupt:follower/cmd/safe@5s+1s "
        "(repeatable; see services/run/faults.py)",
    )
    p.add_argument("--verbose", action="store_true", help="service logs to stderr")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def add_stack_arguments(p: argparse.ArgumentParser) -> None:
    """What the target flies and every safety parameter (run and up alike)."""
    p.add_argument("--scenario", choices=SCENARIOS, default=None, help="default forward")
    p.add_argument(
        "--track",
        metavar="FILE.csv",
        help="fly this t_s,north_m,east_m,down_m track (scenario replay)",
    )
    p.add_argument(
        "--config", metavar="TOML", help="TOML file every service reads ([safety_filter.filter])"
    )
    p.add_argument(
        "--stand-off", type=float, help="follow-law stand-off (m); default d_min + 1 m"
    )
    p.add_argument(
        "--start-distance",
        type=float,
        metavar="M",
        help="how far south of the target's start the follower takes off (m); default the "
        "larger of 5 m and the stand-off. A target hovering above and near the take-off spot "
        "can hold the climb on the ground (docs/px4.md, 'Taking off near a target')",
    )
    add_safety_arguments(p)


def resolve_stack_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check the track and the safety parameters before anything starts; ``args.filter`` is
    the configuration the filter should report (file, environment and flags applied)."""
    if args.track is not None:
        if args.scenario not in (None, "replay"):
            parser.error(f"--track is flown as --scenario replay, not {args.scenario!r}")
        args.scenario = "replay"
        try:
            read_track_csv(args.track)
        except ValueError as exc:
            parser.error(f"--track: {exc}")
        args.track = str(Path(args.track).resolve())
    args.scenario = args.scenario or "forward"
    if args.config is not None:
        args.config = str(Path(args.config).resolve())
    overrides = {"filter": safety_overrides(args, os.environ)}
    if getattr(args, "filter_rate", None) is not None:
        overrides["filter"]["rate_hz"] = args.filter_rate
    if getattr(args, "filter_trigger", None) is not None:
        overrides["filter"]["trigger"] = args.filter_trigger
    try:
        args.filter = load_config(
            SafetyFilterServiceConfig, args.config, section="safety_filter", overrides=overrides
        ).filter
    except ConfigError as exc:
        parser.error(str(exc))
    if args.start_distance is not None:
        if not math.isfinite(args.start_distance):
            parser.error(f"--start-distance must be finite (m), got {args.start_distance}")
        try:  # the sim's own bounds, checked before anything starts
            SimConfig(start_distance_m=args.start_distance)
        except ValidationError as exc:
            parser.error(f"--start-distance {args.start_distance}: {exc.errors()[0]['msg']}")
        if args.start_distance <= args.filter.d_min_m:
            parser.error(f"--start-distance {args.start_distance} m is not beyond d_min "
                         f"({args.filter.d_min_m} m): the follower would climb to the target's "
                         "altitude inside it")


def stack_variables(args: argparse.Namespace) -> dict[str, str]:
    """The compose variables for the scenario, the track and the safety parameters."""
    out = {"SCENARIO": args.scenario, **safety_compose_variables(args)}
    stand_off = NominalConfig(d_min_m=args.filter.d_min_m, d_follow_m=args.stand_off).stand_off_m
    start = args.start_distance
    out["START_DISTANCE"] = str(start_distance_m(stand_off) if start is None else start)
    for name, value in (("TRACK", args.track), ("CONFIG", args.config),
                        ("STAND_OFF", args.stand_off)):
        if value is not None:
            out[name] = str(value)
    return out
