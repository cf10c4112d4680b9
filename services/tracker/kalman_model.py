"""The constant-velocity Kalman filter's parts (see ``kalman.py`` for how the tracker uses them):
its config, the outcome of a sample, the estimate, the filter state and history entry, the switch
blend, and the prediction / re-anchoring maths."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

_I3 = np.eye(3)
_I6 = np.eye(6)


class TrackerConfig(BaseModel):
    """Tuning of one vehicle's tracker."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    accel_psd_m2ps3: float = Field(
        default=4.0,
        gt=0.0,
        description="white-noise acceleration PSD per axis (m²/s³) for a source not in "
        "accel_psd_by_source_m2ps3; see for_accel_bound",
    )
    accel_psd_by_source_m2ps3: dict[str, float] = Field(
        # Tuned by `safefollow consistency` (docs/robust-cbf.md, "Is the track's covariance
        # true?"): at 4.0 the velocity covariance of mocap and uips was 8x and 5x too large
        # (NEES/dof 0.12 and 0.18 over 50 seeds of 3-D erratic targets); at 0.1 / 0.5 it is
        # 0.76 / 0.74. GPS: 1.5, once its slowly varying bias is kept out of the update and
        # added to the output (the sample's bias_covariance): position 0.99, velocity 0.96
        # over 30 seeds; at 2.0 velocity was 0.75, at 4.0 0.44, at 1.0 over-confident (1.40).
        default_factory=lambda: {"mocap": 0.1, "uips": 0.5, "gps": 1.5},
        description="accel_psd_m2ps3 for these sources (the rest use accel_psd_m2ps3)",
    )
    history_s: float = Field(
        default=2.0, gt=0.0, le=60.0, description="how far back late samples are replayed (s)"
    )
    gate_chi2: float = Field(
        default=21.1,
        gt=0.0,
        description="squared Mahalanobis gate on the 3-D innovation (21.1: p = 1e-4)",
    )
    reset_after_rejections: int = Field(
        default=5, ge=1, description="consecutive rejections that re-initialise the position"
    )
    init_velocity_std_mps: float = Field(
        default=5.0, gt=0.0, description="velocity std at start and after a reset (m/s)"
    )
    min_measurement_std_m: float = Field(
        default=1e-4, gt=0.0, description="floor on a measurement's stated std (m)"
    )
    initial_source: str = Field(default="mocap", min_length=1, description="active source")
    switch_blend_s: float = Field(
        default=2.0, ge=0.0, description="shortest time a switch offset takes to decay (s)"
    )
    switch_max_rate_mps: float = Field(
        default=0.5, gt=0.0, description="fastest the switch offset may move the output (m/s)"
    )

    @field_validator("accel_psd_by_source_m2ps3")
    @classmethod
    def _positive_psd(cls, v: dict[str, float]) -> dict[str, float]:
        for source, q in v.items():
            if not (math.isfinite(q) and q > 0.0):
                raise ValueError(f"accel_psd_by_source_m2ps3[{source!r}] must be > 0, got {q}")
        return v

    def accel_psd_for(self, source: str) -> float:
        """The process noise the tracker uses while ``source`` is the active one (m²/s³)."""
        return self.accel_psd_by_source_m2ps3.get(source, self.accel_psd_m2ps3)

    @classmethod
    def for_accel_bound(
        cls, accel_max_mps2: float, manoeuvre_s: float = 1.0, **kwargs: Any
    ) -> TrackerConfig:
        """Size q so the velocity change over ``manoeuvre_s`` is ~ ``accel_max·manoeuvre_s``.

        For white-noise acceleration the velocity random walk over T has std √(qT); setting
        it to a_max·T gives q = a_max²·T.
        """
        if not (accel_max_mps2 > 0.0 and manoeuvre_s > 0.0):
            raise ValueError(
                f"accel_max_mps2 ({accel_max_mps2}) and manoeuvre_s ({manoeuvre_s}) must be > 0"
            )
        kwargs.setdefault("accel_psd_by_source_m2ps3", {})  # this q for every source
        return cls(accel_psd_m2ps3=accel_max_mps2**2 * manoeuvre_s, **kwargs)


class UpdateOutcome(Enum):
    """What :meth:`VehicleTracker.update` did with a sample."""

    INITIALISED = "initialised"
    ACCEPTED = "accepted"
    SWITCHED = "switched"  # first sample of the new source: filter re-anchored on it
    REJECTED = "rejected"  # outside the gate
    RESET = "reset"  # too many rejections in a row: position re-initialised at the sample
    IGNORED_SOURCE = "ignored_source"
    TOO_OLD = "too_old"
    DUPLICATE = "duplicate"
    INVALID = "invalid"


@dataclass(slots=True)
class TrackerStats:
    """Counters of sample outcomes on arrival (replays do not count again)."""

    counts: dict[UpdateOutcome, int] = field(
        default_factory=lambda: dict.fromkeys(UpdateOutcome, 0)
    )
    replays: int = 0  # late samples that made the filter re-run
    replayed_steps: int = 0

    def __getitem__(self, outcome: UpdateOutcome) -> int:
        return self.counts[outcome]


@dataclass(frozen=True, slots=True)
class TrackEstimate:
    """The estimate predicted to ``stamp_s`` (the query time)."""

    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    covariance: np.ndarray  # 6x6 of [position_ned_m, velocity_ned_mps]
    stamp_s: float
    newest_measurement_stamp_s: float
    age_s: float  # stamp_s - newest_measurement_stamp_s
    source: str
    switch_offset_ned_m: np.ndarray  # remaining switch offset included in position_ned_m


def covariance_is_psd(cov: np.ndarray) -> bool:
    """A usable measurement covariance: no negative eigenvalue (beyond rounding).

    An indefinite one gives a negative Mahalanobis distance along its negative direction, so a
    far-off sample would pass the gate and pull the estimate the wrong way.
    """
    return bool(np.linalg.eigvalsh(cov)[0] >= -1e-9 * max(1.0, float(np.trace(cov))))


class PositionSample(Protocol):
    """What :meth:`VehicleTracker.add` needs (a sensing ``Measurement`` has it)."""

    @property
    def source(self) -> str: ...
    @property
    def t_true_s(self) -> float: ...
    @property
    def position_ned_m(self) -> np.ndarray: ...
    @property
    def covariance_ned_m2(self) -> np.ndarray: ...
    @property
    def bias_covariance_ned_m2(self) -> np.ndarray | None: ...


@dataclass(slots=True)
class _State:
    x: np.ndarray
    P: np.ndarray  # of the filter, against the biased position the samples measure
    t_s: float
    newest_meas_s: float
    rejects: int
    initialised: bool
    B: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # the samples' bias (m²)

    def copy(self) -> _State:
        # shallow: the filter replaces x, P and B, never writes into them
        return _State(self.x, self.P, self.t_s, self.newest_meas_s, self.rejects,
                      self.initialised, self.B)


@dataclass(slots=True)
class _Entry:
    stamp_s: float
    source: str
    z: np.ndarray
    R: np.ndarray  # the white part of the sample's covariance: what the update averages
    B: np.ndarray  # the bias part: the same in the next samples, added to the output
    switch: bool
    post: _State | None = None  # checkpoint: the state after this entry


@dataclass(frozen=True, slots=True)
class _Blend:
    start_s: float
    offset0_ned_m: np.ndarray
    duration_s: float

    def offset_at(self, t_s: float) -> np.ndarray:
        if self.duration_s <= 0.0 or t_s >= self.start_s + self.duration_s:
            return np.zeros(3)
        s = max(0.0, (t_s - self.start_s) / self.duration_s)
        return self.offset0_ned_m * (1.0 - s * s * (3.0 - 2.0 * s))


def _empty_state() -> _State:
    return _State(np.zeros(6), np.eye(6), -math.inf, -math.inf, 0, False)


def _predict(x: np.ndarray, P: np.ndarray, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """CV prediction over dt (dt < 0 extrapolates back, with the noise of |dt|)."""
    adt = abs(dt)
    xn = x.copy()
    xn[:3] += dt * x[3:]
    Ppp, Ppv, Pvv = P[:3, :3], P[:3, 3:], P[3:, 3:]
    Pn = np.empty((6, 6))
    # F P Fᵀ + Q in blocks, F = [[I, dt I], [0, I]]
    Pn_pv = Ppv + dt * Pvv
    Pn[:3, :3] = Ppp + dt * (Ppv + Ppv.T) + (dt * dt) * Pvv + (q * adt**3 / 3.0) * _I3
    Pn[:3, 3:] = Pn_pv + (q * adt * dt / 2.0) * _I3
    Pn[3:, :3] = Pn[:3, 3:].T
    Pn[3:, 3:] = Pvv + (q * adt) * _I3
    return xn, Pn


def _inv3(S: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 (symmetric positive definite) matrix; far cheaper than np.linalg.inv."""
    (a, b, c), (d, e, f), (g, h, i) = S.tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    if not det > 0.0:
        return np.linalg.pinv(S)
    inv = [
        [A, c * h - b * i, b * f - c * e],
        [B, a * i - c * g, c * d - a * f],
        [C, b * g - a * h, a * e - b * d],
    ]
    return np.array(inv) / det


def _reanchor(st: _State, e: _Entry, velocity_var: float | None) -> None:
    """Position := the sample (with its covariance); velocity kept, optionally re-inflated."""
    st.x = st.x.copy()
    st.x[:3] = e.z
    P = np.zeros((6, 6))
    P[:3, :3] = e.R
    P[3:, 3:] = st.P[3:, 3:] if velocity_var is None else _I3 * velocity_var
    st.P = P
    st.B = e.B
    st.rejects = 0
    st.newest_meas_s = e.stamp_s
