"""The safety filter's one configuration: every parameter, and the only copy of its defaults.

The CBF core (``cbf.py``), the per-tick node (``node.py``), the service shell, the lock-step
evaluator and every CLI entry read this model; nothing else states a default. Safety defaults:
``robust`` mode (paper and aware are shown unsafe behind PX4 in docs/results.md), d_min 3 m,
α 1/s (the paper), ``k_sigma_vel`` 1.5 (0.5 let 7 % of 200 GPS Monte Carlo runs inside d_min),
the target bounds the robust guarantee assumes (speed 4 m/s, acceleration 3.5 m/s², jerk
10 m/s³) and PX4's velocity limits (MPC_XY_VEL_MAX 12, MPC_Z_VEL_MAX_UP 3, _DN 1.5 m/s).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from enum import StrEnum
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from schemas.models import CarryRelease, FilterMode, FilterTrigger


class LimitShape(StrEnum):
    NORM = "norm"  # inscribed N-gon of |u_xy| ≤ v_xy_max (never above the true norm limit)
    BOX = "box"  # |u_x|, |u_y| ≤ v_xy_max (the paper's per-axis limit; √2 on diagonals)
    NONE = "none"  # no input limits (closed-form cross-check)


Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vec3 = tuple[float, float, float]


class FilterConfig(BaseModel):
    """Safety-filter parameters (NED, SI units). Frozen and hashable: the core caches the rows
    that depend on the configuration only."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    # --- the barrier, every mode ---------------------------------------------------------------
    mode: FilterMode = FilterMode.ROBUST
    alpha_per_s: Positive = Field(1.0, le=100.0, description="class-K gain α of paper/aware (1/s)")
    d_min_m: Positive = Field(3.0, le=1000.0, description="minimum distance kept (m)")
    v_xy_max_mps: Positive = Field(12.0, le=50.0, description="PX4 MPC_XY_VEL_MAX")
    v_z_up_max_mps: Positive = Field(3.0, le=20.0, description="PX4 MPC_Z_VEL_MAX_UP")
    v_z_dn_max_mps: Positive = Field(1.5, le=20.0, description="PX4 MPC_Z_VEL_MAX_DN")
    limit_shape: LimitShape = LimitShape.NORM
    polygon_sides: int = Field(16, ge=3, le=1024, description="sides of the xy speed polygon")
    retreat_speed_mps: NonNegative = Field(2.0, le=20.0, description="fallback retreat speed")
    coincident_tol_m: Positive = Field(1e-3, le=1.0, description="closer counts as coincident")
    active_tol: Positive = Field(1e-6, le=1.0, description="row reported active within (m/s)")
    barrier_tol: Positive = Field(1e-6, le=1.0, description="barrier row violation allowed")
    altitude_floor_m: float | None = Field(
        # A retreat straight down from a target above must not end in the ground.
        2.0,
        ge=-1000.0,
        le=10000.0,
        allow_inf_nan=False,
        description="keep altitude (−z, NED) at or above this (m); None: no floor",
    )
    geofence_ned_m: tuple[Vec3, Vec3] | None = Field(
        None, description="box geofence ((min n, e, d), (max n, e, d)) in the local NED frame (m)"
    )
    # --- the target's bounds (the robust guarantee assumes them; every mode checks them) --------
    v_target_max_mps: Positive = Field(4.0, le=100.0, description="bound on |target velocity|")
    a_target_max_mps2: Positive = Field(3.5, le=50.0, description="bound on |target accel|")
    j_target_max_mps3: Positive = Field(10.0, le=1000.0, description="bound on |target jerk|")
    # --- robust mode (docs/robust-cbf.md); paper/aware ignore these -----------------------------
    max_age_s: Positive = Field(
        0.5, le=5.0, description="oldest track the guarantee covers; older tracks retreat (s)"
    )
    stale_retreat_limit_s: Positive = Field(
        10.0,
        le=120.0,
        description="a stale track younger than this makes the follower back away from where "
        "the target may be; older than this it only brakes (s)",
    )
    k_sigma_pos: NonNegative = Field(2.5, le=10.0, description="k-sigma of position cov. along n")
    k_sigma_vel: NonNegative = Field(
        # 1.5: with 0.5, 7 % of 200 GPS Monte Carlo runs came inside d_min (GPS tracks carry
        # ~2 m/s of velocity uncertainty); 1.5 cleared every one of them.
        1.5,
        le=10.0,
        description="k-sigma of the track velocity covariance along n",
    )
    # 1.0: PX4 v1.15.4 SITL's velocity estimate was off its truth by up to 0.89 and 0.96 m/s
    # (rms 0.42, 0.40) in escape-like flight; the emulation's by 0.63 (docs/px4.md, "The
    # velocity response")
    v_follower_err_mps: NonNegative = Field(
        1.0, le=5.0, description="bound on the autopilot's velocity-estimate error"
    )
    follower_gain_per_s: Positive = Field(
        1.8, le=20.0, description="velocity-loop gain K: a ≈ K(u − v_f) (MPC_XY_VEL_P_ACC)"
    )
    follower_accel_err_mps2: NonNegative = Field(
        2.0, le=20.0, description="bound on the loop's deviation from a = K(u − v_f)"
    )
    a_brake_mps2: Positive = Field(
        3.0, le=20.0, description="relative braking deceleration the barrier plans with"
    )
    # 0.2: the dead time that fits PX4 SITL's and the emulation's response best (0.15–0.2 s);
    # with the error ball below, every recorded flight stays inside it for a true delay
    # anywhere in 0.15–0.3 s (docs/px4.md, "The velocity response")
    dead_time_s: Positive = Field(
        0.2, le=2.0, description="command to response: transport + PX4's loops + attitude lag"
    )
    robust_alpha_per_s: Positive = Field(
        8.0, le=100.0, description="class-K gain of the robust barrier (1/s)"
    )
    # --- robust mode: the 3-D backup certificate's flight model (docs/robust-cbf.md) ----------
    follower_gain_z_per_s: Positive = Field(
        4.0, le=50.0, description="vertical velocity-loop gain (MPC_Z_VEL_P_ACC, 1/s)"
    )
    follower_integral_per_s2: NonNegative = Field(
        0.4, le=50.0, description="horizontal velocity-loop integral gain (MPC_XY_VEL_I_ACC)"
    )
    follower_integral_z_per_s2: NonNegative = Field(
        2.0, le=50.0, description="vertical velocity-loop integral gain (MPC_Z_VEL_I_ACC)"
    )
    backup_speed_xy_mps: Positive = Field(
        11.0, le=50.0, description="horizontal speed of the backup flight's setpoint (m/s)"
    )
    follower_drag_per_s: NonNegative = Field(
        1.0, le=20.0, description="linear drag per mass the loop fights (SIH_KDV/SIH_MASS, 1/s)"
    )
    follower_accel_max_mps2: Positive = Field(
        8.0, le=50.0, description="|acceleration| the backup plan may count on (tilt, thrust)"
    )
    # 3.2: with e_f 1.0, a ball growing 1.0 + 3.2/2.8 = 2.14 m/s; PX4 SITL needed up to 2.12,
    # the emulation 2.10, flying escape-like steps (docs/px4.md, "The velocity response")
    backup_accel_err_mps2: NonNegative = Field(
        3.2, le=50.0, description="unmodelled acceleration the backup plan's error ball covers"
    )
    hold_s: Positive = Field(
        0.07,
        le=1.0,
        description="longest one command acts: a filter period plus the next one's lateness "
        "(0.02 + 0.05 s: one period of the bridge's 20 Hz keep-alive); at least the period (s)",
    )
    # The certificate holds a command for one tick and then escapes, so the largest certified
    # approach now falls about one-for-one with the last command's approach: the nearest safe
    # command alternates tick to tick (approach, retreat, ...). Carrying part of the last
    # correction into this tick's reference is the cost (1+w)||u − u_ref||², i.e. the QP also
    # penalises changing the correction; it damps the alternation to about its 1/(1+2w)
    # (docs/robust-cbf.md, "Smoothness"). No constraint changes: every command is still
    # judged by its exact certificate.
    # 0.9 (time constant 0.2 s at 50 Hz): the smallest that brought mocap's command jump p99
    # under 1 m/s in all four lock-step scenarios, at +0.01–0.12 m of mean distance.
    correction_carry: float = Field(
        0.9,
        ge=0.0,
        lt=1.0,
        allow_inf_nan=False,
        description="share β = w/(1+w) of the last correction (u_safe − u_des) carried into "
        "the next reference, per filter period of elapsed time (only its part pointing away "
        "from every vehicle); 0 keeps u_des itself",
    )
    # STEADY: lock-step, seed 0, the four scenarios: command jump p99 mocap 0.60–1.01 →
    # 0.45–0.61, uips 1.48–1.99 → 0.90–1.32, gps 2.10–2.59 → 1.32–1.87 m/s, at +0.05–0.21 m
    # of mean distance; one or two more plans and certificates per carrying tick.
    carry_release: CarryRelease = Field(
        CarryRelease.STEADY,
        description="decay: release the carried correction by β per period always; steady: "
        "only where the released reference is certified for a follower already flying it",
    )
    backup_horizon_s: Positive = Field(
        6.0, le=60.0, description="backup rollout length; beyond it the gap must be opening"
    )
    backup_step_s: Positive = Field(
        0.1, le=0.5, description="backup rollout grid step over the first 2 s (s)"
    )
    # --- live target-bounds monitor (node.py) ---------------------------------------------------
    bounds_k_sigma: NonNegative = Field(
        3.0,
        le=10.0,
        description="the track breaks a bound only when it does so by more than this many "
        "standard deviations of its own velocity estimate",
    )
    bounds_window_s: Positive = Field(
        0.5, le=5.0, description="acceleration seen from the track over this window (s)"
    )
    bounds_hold_s: Positive = Field(
        10.0, le=600.0, description="a widened bound is kept this long after the last breach (s)"
    )
    bounds_widen_factor: float = Field(
        1.5,
        ge=1.0,
        le=10.0,
        allow_inf_nan=False,
        description="on a breach the barrier plans with max(bound, seen) × this",
    )
    # --- the node's clock and deadlines -------------------------------------------------------
    rate_hz: float = Field(
        50.0,
        ge=1.0,
        le=1000.0,
        allow_inf_nan=False,
        description="trigger=track: a command goes out at least this often (the deadline); "
        "trigger=clock: the loop rate (Hz)",
    )
    trigger: FilterTrigger = FilterTrigger.TRACK
    track_deadline_s: Positive = Field(
        0.5, le=5.0, description="oldest target measurement the filter will act on"
    )
    state_deadline_s: Positive = Field(0.3, le=5.0, description="oldest follower state")
    desired_deadline_s: Positive = Field(0.3, le=5.0, description="oldest nominal command")
    valid_for_s: Positive = Field(
        0.3, le=5.0, description="how long the bridge may use a published command"
    )

    @model_validator(mode="after")
    def _fence_ordered(self) -> FilterConfig:
        if self.geofence_ned_m is not None:
            lo, hi = self.geofence_ned_m
            if not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(
                    f"geofence_ned_m needs min < max per axis, got {self.geofence_ned_m}"
                )
        return self

    @model_validator(mode="after")
    def _hold_covers_a_tick(self) -> FilterConfig:
        # A command flies at least until the next one: a hold shorter than the period would
        # plan with a command replaced sooner than it really is.
        if self.hold_s < self.tick_s - 1e-12:
            raise ValueError(
                f"hold_s {self.hold_s} s is shorter than the filter period 1/rate_hz "
                f"{self.tick_s:.4g} s: a command acts until the next one"
            )
        return self

    @model_validator(mode="after")
    def _horizon_reaches_the_backup(self) -> FilterConfig:
        # The certificate judges the escape by its last point (the gap must be opening there):
        # a horizon that ends before the escape starts would judge nothing.
        start_s = self.dead_time_s + self.hold_s
        if self.backup_horizon_s < start_s + 2.5 * self.backup_step_s:
            raise ValueError(
                f"backup_horizon_s {self.backup_horizon_s} s must reach past the dead time and "
                f"the hold ({start_s:.4g} s) by a grid step ({2.5 * self.backup_step_s:.4g} s)"
            )
        return self

    @property
    def tick_s(self) -> float:
        """The filter's period (its deadline when track-triggered): the longest a command goes
        unreplaced, never a second setting that could disagree with ``rate_hz``."""
        return 1.0 / self.rate_hz

    @property
    def effective_track_deadline_s(self) -> float:
        """Robust mode never acts on a track older than the age its guarantee covers."""
        if self.mode is FilterMode.ROBUST:
            return min(self.track_deadline_s, self.max_age_s)
        return self.track_deadline_s

    @property
    def dead_time_ticks(self) -> int:
        """How many commands at the deadline rate fill the dead time (the fixed-rate case of
        the robust core's memory; the core itself keeps each command with its issue time)."""
        return max(1, round(self.dead_time_s / self.tick_s))


# PX4 parameter -> the FilterConfig field that must equal it: the filter plans its escapes
# with what the vehicle will really fly (a command beyond PX4's limit is clipped by PX4, and a
# limit the filter overestimates is an escape it cannot make).
AUTOPILOT_LIMITS: dict[str, str] = {
    "MPC_XY_VEL_MAX": "v_xy_max_mps",
    "MPC_Z_VEL_MAX_UP": "v_z_up_max_mps",
    "MPC_Z_VEL_MAX_DN": "v_z_dn_max_mps",
}


def follow_autopilot_limits(
    config: FilterConfig, values: Mapping[str, float]
) -> tuple[FilterConfig, dict[str, str]]:
    """The config with its velocity limits set to the autopilot's own values.

    Returns the new config and, per PX4 parameter, why it was not used (absent, or a value
    the config refuses); those limits stay as configured. The backup flight's horizontal
    speed is kept within the new horizontal limit.
    """
    update: dict[str, float] = {}
    refused: dict[str, str] = {}
    for param, field in AUTOPILOT_LIMITS.items():
        if param not in values:
            refused[param] = "not reported"
            continue
        try:
            FilterConfig.model_validate({**config.model_dump(), field: values[param]})
        except ValidationError as exc:
            refused[param] = f"{values[param]!r} refused: {exc.errors()[0]['msg']}"
            continue
        update[field] = float(values[param])
    if "v_xy_max_mps" in update:
        update["backup_speed_xy_mps"] = min(
            config.backup_speed_xy_mps, update["v_xy_max_mps"] * 11.0 / 12.0
        )
    new = FilterConfig.model_validate({**config.model_dump(), **update}) if update else config
    return new, refused


# CLI flag -> FilterConfig field, for every entry that sets safety parameters (run, up, the
# service, the sweeps): one list, so a new parameter reaches every entry at once.
SAFETY_FLAGS: dict[str, tuple[str, type, str]] = {
    "--mode": ("mode", FilterMode, "barrier row: paper, aware or robust"),
    "--alpha": ("alpha_per_s", float, "class-K gain α of paper/aware (1/s)"),
    "--d-min": ("d_min_m", float, "minimum distance the filter keeps (m)"),
    "--v-target-max": ("v_target_max_mps", float, "bound on |target velocity| (m/s)"),
    "--a-target-max": ("a_target_max_mps2", float, "bound on |target acceleration| (m/s²)"),
    "--j-target-max": ("j_target_max_mps3", float, "bound on |target jerk| (m/s³)"),
    "--k-sigma-pos": ("k_sigma_pos", float, "robust: k-sigma of the position estimate"),
    "--k-sigma-vel": ("k_sigma_vel", float, "robust: k-sigma of the velocity estimate"),
    "--robust-alpha": ("robust_alpha_per_s", float, "robust: class-K gain (1/s)"),
}


def add_safety_arguments(parser: argparse.ArgumentParser) -> None:
    """The safety flags; unset ones leave the config file, environment and defaults alone."""
    g = parser.add_argument_group("safety filter (defaults: services/safety_filter/config.py)")
    for flag, (field, kind, help_text) in SAFETY_FLAGS.items():
        default = FilterConfig.model_fields[field].default
        g.add_argument(
            flag,
            type=kind,
            choices=list(FilterMode) if kind is FilterMode else None,
            default=None,
            help=f"{help_text}; default {default}",
        )


def safety_overrides(
    args: argparse.Namespace, env: Mapping[str, str] | None = None
) -> dict[str, Any]:
    """The FilterConfig fields set on the command line, else (with ``env``) by the compose
    variables of the environment (``D_MIN=6 safefollow run``: what the filter will get)."""
    out: dict[str, Any] = {}
    for flag, (field, _kind, _help) in SAFETY_FLAGS.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"), None)
        if value is None and env is not None and env.get(compose_variable(flag), "") != "":
            value = env[compose_variable(flag)]
        if value is not None:
            out[field] = value
    return out


def safety_compose_variables(args: argparse.Namespace) -> dict[str, str]:
    """The compose variables (``D_MIN``, ``MODE``, ...) for the safety flags set; the compose
    file hands them to the filter (and d_min to the tracker's stand-off)."""
    out: dict[str, str] = {}
    for flag in SAFETY_FLAGS:
        value = getattr(args, flag.lstrip("-").replace("-", "_"), None)
        if value is not None:
            out[compose_variable(flag)] = str(value)
    return out


def compose_variable(flag: str) -> str:
    """``--d-min`` -> ``D_MIN``."""
    return flag.lstrip("-").replace("-", "_").upper()
