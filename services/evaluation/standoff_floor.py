"""How close may the robust filter let the follower sit? The stand-off floor, and what sets it.

The robust certificate (docs/robust-cbf.md) accepts a command only if an escape exists against
every target inside the bounds, with the follower anywhere in the error ball around its
planned flight. With both vehicles at rest and the track exact, that leaves a distance below
which nothing is certified: the **floor**. No following law can hold the follower closer to a
hovering target than it, so it is the first number to compare a stand-off figure with.

This module finds the floor by bisection on the certificate of a fresh filter (no past),
per direction of the target, for the configuration and for relaxed copies of it (one
assumption removed each). ``hover_standoff_m`` flies the whole lock-step pipeline (sensing,
tracker, nominal law, filter, bridge gate, vehicle) against a hovering target and reports
where the follower settles: the floor plus what the track's uncertainty and the loop add.

``safefollow standoff`` prints both as tables.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from schemas.models import LocalisationSource
from services.safety_filter.cbf import FilterConfig, FilterInputs, FilterMode, SafetyFilter

# Where the target is, seen from the follower (NED, normalised on use).
DIRECTIONS_NED: dict[str, tuple[float, float, float]] = {
    "level": (1.0, 0.0, 0.0),
    "45° above": (1.0, 0.0, -1.0),
    "above": (0.0, 0.0, -1.0),
    "below": (0.0, 0.0, 1.0),
}
_FOLLOWER_AT_NED_M = np.array([0.0, 0.0, -10.0])


class Relaxation(StrEnum):
    """One assumption of the certificate removed, to show what it costs in distance."""

    NONE = "as configured"
    NO_VELOCITY_ERROR = "e_f = 0"  # the autopilot's velocity estimate taken as exact
    NO_LOOP_ERROR = "δ = 0"  # PX4's velocity loop taken to follow the model exactly
    NO_ERROR_BALL = "no error ball"  # both: the vehicle flies the plan exactly

    def overrides(self) -> dict[str, float]:
        return {
            Relaxation.NONE: {},
            Relaxation.NO_VELOCITY_ERROR: {"v_follower_err_mps": 0.0},
            Relaxation.NO_LOOP_ERROR: {"backup_accel_err_mps2": 0.0},
            Relaxation.NO_ERROR_BALL: {"v_follower_err_mps": 0.0, "backup_accel_err_mps2": 0.0},
        }[self]


class StandoffConfig(BaseModel):
    """The search and the hover flight (defaults: d_min and stand-off of the scenarios)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    d_min_m: float = Field(3.0, gt=0.0, le=50.0)
    search_max_m: float = Field(40.0, gt=0.0, le=500.0, description="give up above (m)")
    tolerance_m: float = Field(0.005, gt=0.0, le=1.0)
    hover_s: float = Field(25.0, gt=5.0, le=600.0, description="hover flight's length (s)")
    settle_s: float = Field(10.0, ge=0.0, le=300.0, description="scored after this (s)")


def robust_config(config: StandoffConfig, relaxation: Relaxation = Relaxation.NONE,
                  overrides: Mapping[str, Any] | None = None) -> FilterConfig:
    """The robust filter's configuration with ``relaxation`` applied (ValueError if refused)."""
    fields = {"mode": FilterMode.ROBUST, "d_min_m": config.d_min_m, **(overrides or {}),
              **relaxation.overrides()}
    return FilterConfig(**fields)


def certificate_at_rest_m(filter_config: FilterConfig, distance_m: float,
                          direction_ned: Sequence[float]) -> float:
    """The certificate of hovering, both vehicles at rest, the track exact and fresh
    (≥ 0: certified)."""
    d = np.asarray(direction_ned, dtype=float)
    target_ned_m = _FOLLOWER_AT_NED_M + distance_m * d / np.linalg.norm(d)
    inputs = FilterInputs(
        _FOLLOWER_AT_NED_M, target_ned_m, np.zeros(3), np.zeros(3),
        follower_velocity_ned_mps=np.zeros(3), target_covariance=np.zeros((6, 6)),
        target_age_s=0.0,
    )
    return float(SafetyFilter(filter_config).filter(inputs).certificate_m)


def rest_floor_m(filter_config: FilterConfig, direction_ned: Sequence[float],
                 config: StandoffConfig) -> float:
    """The smallest distance at which hovering is certified (bisection); inf if not even at
    ``search_max_m``. Above the floor the certificate only grows with distance at rest."""
    lo, hi = filter_config.d_min_m, config.search_max_m
    if certificate_at_rest_m(filter_config, hi, direction_ned) < 0.0:
        return math.inf
    while hi - lo > config.tolerance_m:
        mid = 0.5 * (lo + hi)
        if certificate_at_rest_m(filter_config, mid, direction_ned) >= 0.0:
            hi = mid
        else:
            lo = mid
    return hi


@dataclass(frozen=True)
class HoverResult:
    source: str
    relaxation: str
    min_m: float
    mean_settled_m: float  # mean λ after settle_s
    floor_level_m: float  # rest_floor_m, level, same configuration


def hover_standoff_m(source: LocalisationSource, relaxation: Relaxation,
                     config: StandoffConfig, seed: int = 0) -> HoverResult:
    """Fly the lock-step pipeline (follow law, robust filter) at a target hovering where the
    forward scenario starts; where does the follower settle?"""
    from services.lockstep.scenario import run_scenario  # the whole pipeline: import on use
    from services.sim import trajectories

    start = trajectories.make_trajectory("forward").sample(0.0).position_ned_m
    hover = trajectories.RampTrajectory("forward", start, [], config.hover_s)
    run = run_scenario(
        "forward", source=source.value, mode=FilterMode.ROBUST.value, seed=seed,
        d_min_m=config.d_min_m, trajectory=hover, replay_check=False,
        filter_overrides=relaxation.overrides() or None,
    )
    settled = run.distance_m[run.t_s >= config.settle_s]
    return HoverResult(
        source=source.value, relaxation=relaxation.value,
        min_m=float(run.distance_m.min()), mean_settled_m=float(settled.mean()),
        floor_level_m=rest_floor_m(robust_config(config, relaxation),
                                   DIRECTIONS_NED["level"], config),
    )


def floor_table(config: StandoffConfig,
                overrides: Mapping[str, Any] | None = None) -> dict[str, dict[str, float]]:
    """Floor − d_min (m) per relaxation and direction."""
    table = {}
    for relaxation in Relaxation:
        fc = robust_config(config, relaxation, overrides)
        table[relaxation.value] = {
            name: rest_floor_m(fc, d, config) - config.d_min_m
            for name, d in DIRECTIONS_NED.items()
        }
    return table


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="safefollow standoff",
        description="The robust filter's stand-off floor at rest, per direction, and what each "
        "assumption costs; --hover: where the whole pipeline settles at a hovering target.",
    )
    defaults = StandoffConfig()
    p.add_argument("--d-min", type=float, default=defaults.d_min_m, help="d_min (m)")
    p.add_argument("--hover", action="store_true", help="also fly the hover (lock-step)")
    p.add_argument(
        "--sources", type=lambda s: [LocalisationSource(x) for x in s.split(",")],
        default=list(LocalisationSource), help="for --hover: comma-separated",
    )
    p.add_argument("--out", type=Path, default=None, help="write standoff.json here")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        cfg = StandoffConfig(d_min_m=args.d_min)
    except ValueError as exc:
        p.error(str(exc))
    table = floor_table(cfg)
    names = list(DIRECTIONS_NED)
    print(f"Stand-off floor at rest, floor − d_min (m), d_min {cfg.d_min_m:g} m, robust "
          "defaults; the target is (direction) of the follower:")
    print("| assumption | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for relaxation, row in table.items():
        print(f"| {relaxation} | " + " | ".join(f"{row[n]:.2f}" for n in names) + " |")
    hovers: list[dict[str, Any]] = []
    if args.hover:
        print("\nHovering target, the lock-step pipeline (follow law, stand-off "
              f"d_min + 1 m), λ − d_min after {cfg.settle_s:g} s (m):")
        print("| source | assumption | settled mean | min | floor (level) |")
        print("|---|---|---|---|---|")
        for src in args.sources:
            for relaxation in Relaxation:
                h = hover_standoff_m(src, relaxation, cfg)
                hovers.append(asdict(h))
                print(f"| {h.source} | {h.relaxation} | {h.mean_settled_m - cfg.d_min_m:.2f} "
                      f"| {h.min_m - cfg.d_min_m:.2f} | {h.floor_level_m - cfg.d_min_m:.2f} |",
                      flush=True)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "standoff.json").write_text(json.dumps(
            {"config": cfg.model_dump(), "floor_minus_d_min_m": table, "hover": hovers},
            indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
