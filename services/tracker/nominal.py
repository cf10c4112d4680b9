"""Nominal following law: the velocity the follower would like before the safety filter.

``r = p_t − p_f``, ``λ = |r|``, ``n = r/λ`` (NED, metres).

- ``paper``: ``u = k·r`` with ``k = v_max_gain_1ps`` (the paper's law; no stand-off, it drives
  at the target and leaves distance keeping to the CBF).
- ``follow``: ``u = k_ff·v_t + k_d·(λ − d_follow)·n + k_path·(I − nnᵀ)(p_ref − p_f)``:
  target-velocity feed-forward, a P on the distance error to the stand-off ``d_follow ≥ d_min``
  along n (``d_follow`` = d_min + 1 m unless set), and optionally a lateral/vertical P toward
  ``p_ref = p_t − d_follow·w``, a point on
  the target's path behind it (``w`` blends from n to the target's direction of travel as its
  speed rises). The path term acts only across n, so it never drives the follower at the target;
  if the follower is exactly ahead of the target on its path the term vanishes (the law does
  not try to circle round; the safety filter keeps the distance either way).

  Vertically (``altitude_gain_1ps`` set, the default) the follower matches the target's
  altitude instead: ``u_z = k_ff·dz(v̂_z, k σ_vz) + k_alt·dz(z_t − z_f, max(k σ_z, h_s))``, dz
  the soft dead zone ``sign(x)·max(|x| − b, 0)``, σ the track's own standard deviations and
  ``h_s = √(d_follow² − ρ_h²)`` the stand-off sphere's height at horizontal distance ρ_h.
  Along n the track's altitude noise times the distance error became vertical speed (the
  safety filter holds a GPS follower metres beyond the stand-off: 0.9 m of noise over 9 m at a
  5 m error is 0.5 m/s); the dead zone keeps the follower from chasing noise the track itself
  declares. At the target's altitude λ is horizontal, so the stand-off is kept as before.
  Inside the stand-off sphere the vertical part of the distance term stays (the law backs
  away along n), and outside it the dead zone's h_s keeps a target overhead from being
  approached vertically. The path term is then
  level and across the level line of sight (the vertical is the channel's, along n the
  distance term's).

Limits (both laws unless ``apply_limits`` is false): horizontal speed ``≤ v_xy_max_mps``
(scaled, direction kept), vertical clipped to PX4's ``MPC_Z_VEL_MAX_UP``/``_DN`` defaults (NED z
down: ``−v_up_max ≤ u_z ≤ v_down_max``).

Bad input (NaN/inf anywhere): :func:`nominal_command` does not raise; it returns zero velocity
with ``valid=False`` and a ``reason`` — the caller (tracker service) publishes nothing or lets
the safety filter brake, and counts it.
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.models import NominalLaw
from services.safety_filter.config import FilterConfig

log = logging.getLogger(__name__)

_EPS_M = 1e-9


class NominalConfig(BaseModel):
    """Parameters of the nominal following law."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    law: NominalLaw = Field(
        default=NominalLaw.FOLLOW, description="paper: u = k·r; follow: stand-off with feed-forward"
    )
    v_max_gain_1ps: float = Field(default=1.0, gt=0.0, description="paper law gain k (1/s)")
    d_min_m: float = Field(
        # the safety filter's d_min (one default: services/safety_filter/config.py)
        default=FilterConfig.model_fields["d_min_m"].default,
        gt=0.0,
        description="safety distance (m): the stand-off follows it unless d_follow_m is set",
    )
    stand_off_margin_m: float = Field(
        default=1.0, ge=0.0, le=100.0, description="stand-off beyond d_min when d_follow_m unset"
    )
    d_follow_m: float = Field(
        default=None,  # type: ignore[assignment]  # resolved to d_min_m + margin before checks
        gt=0.0,
        description="stand-off distance (m); unset: d_min_m + stand_off_margin_m",
    )
    distance_gain_1ps: float = Field(
        default=1.0, gt=0.0, description="P gain on λ − d_follow along n (1/s)"
    )
    feedforward_gain: float = Field(
        default=1.0, ge=0.0, le=1.0, description="share of the target velocity fed forward"
    )
    path_gain_1ps: float = Field(
        default=0.3, ge=0.0, description="P gain across n toward the target's path (1/s); 0: off"
    )
    altitude_gain_1ps: float | None = Field(
        default=0.5,
        gt=0.0,
        le=10.0,
        description="follow: P gain on the altitude error to the target (1/s), in place of the "
        "vertical part of the distance and path terms; None: the 3-D law along n",
    )
    dead_zone_k_sigma: float = Field(
        default=1.0,
        ge=0.0,
        le=10.0,
        description="follow, vertical: the altitude error and the target's vertical velocity "
        "count only beyond this many of the track's own σ (soft dead zone)",
    )
    path_speed_full_mps: float = Field(
        default=1.0,
        gt=0.0,
        description="target speed at which the reference is fully behind it on its path (m/s)",
    )
    apply_limits: bool = Field(default=True, description="apply the speed limits below")
    v_xy_max_mps: float = Field(default=5.0, gt=0.0, description="horizontal speed limit (m/s)")
    v_up_max_mps: float = Field(default=3.0, gt=0.0, description="climb speed limit (m/s)")
    v_down_max_mps: float = Field(default=1.5, gt=0.0, description="descent speed limit (m/s)")

    @model_validator(mode="before")
    @classmethod
    def _stand_off_follows_d_min(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("d_follow_m") is None:
            fields = cls.model_fields
            d_min = data.get("d_min_m", fields["d_min_m"].default)
            margin = data.get("stand_off_margin_m", fields["stand_off_margin_m"].default)
            with contextlib.suppress(TypeError, ValueError):  # the fields quote a bad value
                data = {**data, "d_follow_m": float(d_min) + float(margin)}
        return data

    @property
    def stand_off_m(self) -> float:
        """The distance the follow law keeps (m)."""
        return self.d_follow_m

    @model_validator(mode="after")
    def _stand_off_outside_d_min(self) -> NominalConfig:
        if self.d_follow_m < self.d_min_m:
            raise ValueError(f"d_follow_m ({self.d_follow_m}) must be >= d_min_m ({self.d_min_m})")
        return self


@dataclass(frozen=True, slots=True)
class NominalCommand:
    """The desired follower velocity and how it came about."""

    velocity_ned_mps: np.ndarray  # (3,), always finite
    valid: bool
    saturated: bool  # a speed limit was active
    distance_m: float  # λ (nan when invalid)
    distance_error_m: float  # λ − d_follow (follow) or λ − d_min (paper); nan when invalid
    reason: str = ""


def _invalid(reason: str) -> NominalCommand:
    return NominalCommand(np.zeros(3), False, False, math.nan, math.nan, reason)


def apply_speed_limits(u_ned_mps: np.ndarray, config: NominalConfig) -> tuple[np.ndarray, bool]:
    """Scale the horizontal part to ``v_xy_max``, clip the vertical part to the PX4 limits."""
    u = u_ned_mps.copy()
    saturated = False
    speed_xy = math.hypot(u[0], u[1])
    if speed_xy > config.v_xy_max_mps:
        u[:2] *= config.v_xy_max_mps / speed_xy
        saturated = True
    if u[2] < -config.v_up_max_mps:
        u[2] = -config.v_up_max_mps
        saturated = True
    elif u[2] > config.v_down_max_mps:
        u[2] = config.v_down_max_mps
        saturated = True
    return u, saturated


def nominal_command(
    config: NominalConfig,
    follower_position_ned_m: np.ndarray,
    follower_velocity_ned_mps: np.ndarray,
    target_position_ned_m: np.ndarray,
    target_velocity_ned_mps: np.ndarray,
    target_covariance: np.ndarray | None = None,
) -> NominalCommand:
    """The nominal velocity command (pure). Never raises on bad numbers: see module docstring.

    ``follower_velocity_ned_mps`` is checked but not used by these laws (kept in the signature
    so a lag-aware law can drop in without changing callers). ``target_covariance``: the
    track's 6x6 covariance of [position, velocity] (NED), for the vertical dead zone; None or
    not a finite 6x6: no dead zone.
    """
    try:
        p_f = np.asarray(follower_position_ned_m, dtype=float).reshape(3)
        v_f = np.asarray(follower_velocity_ned_mps, dtype=float).reshape(3)
        p_t = np.asarray(target_position_ned_m, dtype=float).reshape(3)
        v_t = np.asarray(target_velocity_ned_mps, dtype=float).reshape(3)
    except (TypeError, ValueError) as exc:
        return _invalid(f"inputs must be 3-vectors: {exc}")
    if not (
        np.all(np.isfinite(p_f))
        and np.all(np.isfinite(v_f))
        and np.all(np.isfinite(p_t))
        and np.all(np.isfinite(v_t))
    ):
        return _invalid("non-finite input")

    r = p_t - p_f
    lam = float(np.linalg.norm(r))
    if config.law is NominalLaw.PAPER:
        u = config.v_max_gain_1ps * r
        err = lam - config.d_min_m
    else:
        err = lam - config.d_follow_m
        u = config.feedforward_gain * v_t
        if lam > _EPS_M:
            n = r / lam
            u = u + (config.distance_gain_1ps * err) * n
            if config.path_gain_1ps > 0.0:
                path = _path_term(config, r, n, v_t)
                if config.altitude_gain_1ps is not None:
                    path = _level_across(path, n)
                u = u + config.path_gain_1ps * path
        # at λ = 0 there is no direction to keep distance along: feed-forward only; the
        # safety filter owns the retreat.
        if config.altitude_gain_1ps is not None:
            u[2] = _vertical_command(config, r, lam, err, v_t, target_covariance)

    saturated = False
    if config.apply_limits:
        u, saturated = apply_speed_limits(u, config)
    if not np.all(np.isfinite(u)):  # overflow on huge but finite inputs
        return _invalid("non-finite command")
    return NominalCommand(u, True, saturated, lam, err)


def _vertical_command(
    config: NominalConfig,
    r: np.ndarray,
    lam: float,
    err: float,
    v_t: np.ndarray,
    target_covariance: np.ndarray | None,
) -> float:
    """The follow law's vertical command with the altitude channel (module docstring).

    The altitude error counts only beyond the larger of the track's own k·σ_z and the height
    the stand-off sphere leaves at this horizontal distance, √(d_follow² − ρ_h²): a follower
    on or outside the sphere is not pulled toward the target's altitude through it. Inside the
    sphere (err < 0) the distance term's vertical part is kept, so the law backs away along n
    as the 3-D law does, never toward the target.
    """
    assert config.altitude_gain_1ps is not None
    sigma_z_m, sigma_vz_mps = _vertical_sigmas(target_covariance)
    k = config.dead_zone_k_sigma
    rho_h_m = math.hypot(float(r[0]), float(r[1]))
    sphere_m = math.sqrt(max(config.d_follow_m**2 - rho_h_m**2, 0.0))
    u_z = config.feedforward_gain * _dead_zone(float(v_t[2]), k * sigma_vz_mps)
    u_z += config.altitude_gain_1ps * _dead_zone(float(r[2]), max(k * sigma_z_m, sphere_m))
    if lam > _EPS_M:
        u_z += config.distance_gain_1ps * min(err, 0.0) * float(r[2]) / lam
    return u_z


def _level_across(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """v's level part across the level line of sight: with the altitude channel the path term
    must neither climb (the channel owns the vertical) nor move along n (the distance term's)."""
    out = np.array([v[0], v[1], 0.0])
    nh = math.hypot(float(n[0]), float(n[1]))
    if nh > 1e-9:
        e = np.array([n[0] / nh, n[1] / nh, 0.0])
        out -= float(out @ e) * e
    return out


def _dead_zone(x: float, band: float) -> float:
    """sign(x)·max(|x| − band, 0): continuous, zero inside the band."""
    return math.copysign(max(abs(x) - band, 0.0), x)


def _vertical_sigmas(cov: np.ndarray | None) -> tuple[float, float]:
    """The track's vertical position and velocity σ (0 when unknown or not a covariance)."""
    if cov is None:
        return 0.0, 0.0
    try:
        c = np.asarray(cov, dtype=float).reshape(6, 6)
    except (TypeError, ValueError):
        return 0.0, 0.0
    var_z, var_vz = float(c[2, 2]), float(c[5, 5])
    if not (math.isfinite(var_z) and math.isfinite(var_vz)):
        return 0.0, 0.0
    return math.sqrt(max(var_z, 0.0)), math.sqrt(max(var_vz, 0.0))


def _path_term(config: NominalConfig, r: np.ndarray, n: np.ndarray, v_t: np.ndarray) -> np.ndarray:
    """Cross-n error to the point d_follow behind the target along its direction of travel."""
    speed_t = float(np.linalg.norm(v_t))
    if speed_t <= _EPS_M:
        return np.zeros(3)
    beta = min(1.0, speed_t / config.path_speed_full_mps)
    w = (1.0 - beta) * n + beta * (v_t / speed_t)
    w_norm = float(np.linalg.norm(w))
    if w_norm <= 1e-6:  # follower straight ahead of the target: no preferred side
        return np.zeros(3)
    w /= w_norm
    e = r - config.d_follow_m * w  # p_ref − p_f
    return e - float(e @ n) * n
