"""The sensing model's frozen, validated config (the only copy of its defaults) and the
defaults per source, after the paper's Table II (docs/paper.md)."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas.models import LocalisationSource

SourceName = LocalisationSource  # the simulated sources
SOURCES: tuple[LocalisationSource, ...] = tuple(LocalisationSource)

Vec3Tuple = tuple[float, float, float]


class SensingConfig(BaseModel):
    """Every parameter of one source's sensing model (defaults: see :func:`default_config`)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    source: str = Field(min_length=1, description="source name carried by each measurement")
    rate_hz: float = Field(gt=0.0, le=10_000.0, description="sample rate of the sensor (Hz)")
    sample_jitter_std_s: float = Field(
        default=0.0, ge=0.0, description="std of each sample time about its grid point (s)"
    )

    latency_mean_s: float = Field(ge=0.0, description="mean delay from truth to delivery (s)")
    latency_min_s: float = Field(default=0.0, ge=0.0, description="latency floor (s)")
    latency_std_s: float = Field(default=0.0, ge=0.0, description="latency jitter, std (s)")
    allow_reordering: bool = Field(
        default=False,
        description="if false the link is FIFO (delivery times monotonic); if true a later "
        "sample can be delivered before an earlier one",
    )

    noise_std_ned_m: Vec3Tuple = Field(description="white noise std per NED axis (m)")
    bias_std_ned_m: Vec3Tuple = Field(
        default=(0.0, 0.0, 0.0), description="stationary std of the Gauss–Markov bias (m)"
    )
    bias_tau_s: float = Field(default=60.0, gt=0.0, description="bias correlation time (s)")

    loss_good: float = Field(
        default=0.0, ge=0.0, le=1.0, description="loss probability per sample, good state"
    )
    loss_bad: float = Field(
        default=0.0, ge=0.0, le=1.0, description="loss probability per sample, bad state"
    )
    burst_mean_good_s: float = Field(
        default=10.0, gt=0.0, description="mean time the link stays in the good state (s)"
    )
    burst_mean_bad_s: float = Field(
        default=0.1, gt=0.0, description="mean duration of a bad (burst) state (s)"
    )

    range_max_m: float | None = Field(
        default=None, gt=0.0, description="no measurement beyond this distance (m); None: any"
    )
    range_anchor_ned_m: Vec3Tuple = Field(
        default=(0.0, 0.0, 0.0), description="point the range is measured from, NED (m)"
    )

    outage_mean_interval_s: float | None = Field(
        default=None,
        gt=0.0,
        description="mean time between the starts of random fix-loss periods (s); None: none",
    )
    outage_mean_duration_s: float = Field(
        default=5.0, gt=0.0, description="mean duration of a random fix-loss period (s)"
    )
    outage_min_duration_s: float = Field(
        default=1.0, ge=0.0, description="shortest random fix-loss period (s)"
    )
    outage_windows_s: tuple[tuple[float, float], ...] = Field(
        default=(),
        description="scripted fix-loss windows (start, end), seconds after the model's t0_s",
    )
    bias_reset_on_reacquire: bool = Field(
        default=False, description="draw a fresh bias when the fix comes back (new satellites)"
    )

    @field_validator("noise_std_ned_m", "bias_std_ned_m")
    @classmethod
    def _non_negative_std(cls, v: Vec3Tuple) -> Vec3Tuple:
        if not all(math.isfinite(x) and x >= 0.0 for x in v):
            raise ValueError(f"standard deviations must be finite and >= 0, got {v}")
        return v

    @field_validator("range_anchor_ned_m")
    @classmethod
    def _finite_anchor(cls, v: Vec3Tuple) -> Vec3Tuple:
        if not all(math.isfinite(x) for x in v):
            raise ValueError(f"range anchor must be finite, got {v}")
        return v

    @field_validator("outage_windows_s")
    @classmethod
    def _ordered_windows(
        cls, v: tuple[tuple[float, float], ...]
    ) -> tuple[tuple[float, float], ...]:
        for start, end in v:
            if not (math.isfinite(start) and math.isfinite(end) and 0.0 <= start < end):
                raise ValueError(f"outage window must satisfy 0 <= start < end, got {(start, end)}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> SensingConfig:
        if self.latency_min_s > self.latency_mean_s:
            raise ValueError(
                f"latency_min_s ({self.latency_min_s}) exceeds latency_mean_s "
                f"({self.latency_mean_s})"
            )
        if self.latency_std_s > 0.0 and self.latency_mean_s == self.latency_min_s:
            raise ValueError(
                f"latency_std_s ({self.latency_std_s}) > 0 needs latency_mean_s "
                f"({self.latency_mean_s}) > latency_min_s ({self.latency_min_s})"
            )
        period_s = 1.0 / self.rate_hz
        if self.sample_jitter_std_s > 0.25 * period_s:
            raise ValueError(
                f"sample_jitter_std_s ({self.sample_jitter_std_s}) must be <= a quarter of the "
                f"sample period ({period_s})"
            )
        return self

    @property
    def period_s(self) -> float:
        """Nominal sample period (s)."""
        return 1.0 / self.rate_hz

    def stated_covariance_ned_m2(self) -> np.ndarray:
        """The accuracy the source states: white noise plus bias variance, diagonal (m²)."""
        var = np.square(self.noise_std_ned_m) + np.square(self.bias_std_ned_m)
        return np.diag(var)

    def bias_covariance_ned_m2(self) -> np.ndarray:
        """The bias part of the stated accuracy, diagonal (m²): it does not average out."""
        return np.diag(np.square(self.bias_std_ned_m))

    def link_transition_probabilities(self) -> tuple[float, float]:
        """Per-sample (good→bad, bad→good) probabilities at the nominal rate."""
        p_gb = -math.expm1(-self.period_s / self.burst_mean_good_s)
        p_bg = -math.expm1(-self.period_s / self.burst_mean_bad_s)
        return p_gb, p_bg

    def expected_link_loss_fraction(self) -> float:
        """Long-run fraction of samples lost on the link (excludes range and fix loss)."""
        p_gb, p_bg = self.link_transition_probabilities()
        pi_bad = p_gb / (p_gb + p_bg)
        return (1.0 - pi_bad) * self.loss_good + pi_bad * self.loss_bad


def default_config(source: SourceName) -> SensingConfig:
    """Defaults per the paper's Table II (docs/paper.md), the rest typical."""
    if source == "mocap":
        # OptiTrack-like: 120 Hz, 5 ms, ~1 mm; occlusions give short bursts of loss.
        return SensingConfig(
            source="mocap",
            rate_hz=120.0,
            latency_mean_s=0.005,
            latency_min_s=0.003,
            latency_std_s=0.001,
            noise_std_ned_m=(0.001, 0.001, 0.001),
            bias_std_ned_m=(0.0005, 0.0005, 0.0005),
            bias_tau_s=300.0,
            loss_good=0.001,
            loss_bad=0.95,
            burst_mean_good_s=5.0,
            burst_mean_bad_s=0.15,
        )
    if source == "gps":
        # Holybro M8N-like: 10 Hz, 100 ms, metre-level noise, ~1 m slowly varying bias.
        return SensingConfig(
            source="gps",
            rate_hz=10.0,
            latency_mean_s=0.100,
            latency_min_s=0.070,
            latency_std_s=0.010,
            noise_std_ned_m=(0.5, 0.5, 1.0),
            bias_std_ned_m=(0.7, 0.7, 1.0),
            bias_tau_s=60.0,
            loss_good=0.01,
            loss_bad=0.8,
            burst_mean_good_s=20.0,
            burst_mean_bad_s=0.5,
            outage_mean_interval_s=300.0,
            outage_mean_duration_s=5.0,
            outage_min_duration_s=1.0,
        )
    if source == "uips":
        # Ultrasound indoor positioning: ~16 Hz, 15 ms, ~2 cm, limited range from its beacons.
        return SensingConfig(
            source="uips",
            rate_hz=16.0,
            sample_jitter_std_s=0.003,
            latency_mean_s=0.015,
            latency_min_s=0.008,
            latency_std_s=0.003,
            noise_std_ned_m=(0.02, 0.02, 0.02),
            bias_std_ned_m=(0.01, 0.01, 0.01),
            bias_tau_s=30.0,
            loss_good=0.02,
            loss_bad=0.7,
            burst_mean_good_s=3.0,
            burst_mean_bad_s=0.3,
            range_max_m=80.0,  # a beacon grid covering the flight area
        )
    raise ValueError(f"unknown source {source!r}; expected one of {', '.join(SOURCES)}")
