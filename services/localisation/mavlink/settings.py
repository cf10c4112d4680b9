"""The converter's frozen, validated settings (the only copy of their defaults) and the checks
on vehicle names and ICAO addresses that the converter and the service config share."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas.keys import InvalidKeyError, Keys, check_chunk

SOURCE_NAME = "mavlink"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class LocalFrame(_Frozen):
    """Where a sender's ODOMETRY local frame sits in our NED frame."""

    offset_ned_m: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="the local frame's origin in our NED frame (m)"
    )
    yaw_deg: float = Field(
        default=0.0,
        ge=-360.0,
        le=360.0,
        description="heading of the LOCAL_FRD x axis from north (deg); LOCAL_NED ignores it",
    )

    @field_validator("offset_ned_m")
    @classmethod
    def _finite(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError(f"offset_ned_m {value!r} must be finite")
        return value


class ConverterSettings(_Frozen):
    """Covariances, gates and timing of :class:`MavlinkPoseConverter` (every value tunable)."""

    source: str = Field(default=SOURCE_NAME, description="source name in the key and message")
    gps_sigma_h_m: float = Field(
        default=1.5, gt=0.0, description="GLOBAL_POSITION_INT 1σ north/east"
    )
    gps_sigma_v_m: float = Field(default=3.0, gt=0.0, description="GLOBAL_POSITION_INT 1σ down")
    odometry_sigma_h_m: float = Field(
        default=0.1, gt=0.0, description="ODOMETRY 1σ north/east when it carries no covariance"
    )
    odometry_sigma_v_m: float = Field(
        default=0.1, gt=0.0, description="ODOMETRY 1σ down when it carries no covariance"
    )
    # Off by default: the tracker takes a sample's bias as the error of its whole source, and
    # PX4 streams ODOMETRY (no bias, ~30 Hz) and GLOBAL_POSITION_INT (~2 Hz) under this one
    # source, so a share here would make the published covariance jump at every GNSS fix.
    # Set it for a target that sends GNSS fixes alone (the simulated GPS's share is 0.66
    # north/east, 0.5 down): an autonomous fix's error lasts minutes, and a tracker that
    # averages it as noise is over-confident (docs/robust-cbf.md, "The bias kept out of the
    # update"). At most 0.9: the white rest must stay wide enough for the innovation gate.
    gnss_bias_share: float = Field(
        default=0.0, ge=0.0, le=0.9,
        description="share of the GLOBAL_POSITION_INT and ADSB_VEHICLE variance that is a "
        "slowly varying bias, not averaged out by the tracker (0: all of it white)",
    )
    adsb_sigma_h_m: float = Field(default=5.0, gt=0.0, description="ADSB_VEHICLE 1σ north/east")
    adsb_sigma_v_m: float = Field(default=8.0, gt=0.0, description="ADSB_VEHICLE 1σ down")
    min_variance_m2: float = Field(
        default=1e-6, ge=0.0, description="floor on a sender's variances (an exact 0 misleads a KF)"
    )
    adsb_latency_s: float = Field(
        default=0.1, ge=0.0, le=10.0, description="ADSB_VEHICLE: assumed age at reception (s)"
    )
    untimed_latency_s: float = Field(
        default=0.1, ge=0.0, le=10.0, description="assumed age of a message whose time is 0 (s)"
    )
    max_speed_mps: float = Field(
        default=60.0, gt=0.0, description="fastest plausible motion between consecutive fixes"
    )
    jump_margin_m: float = Field(
        default=5.0, ge=0.0, description="noise allowance added to max_speed_mps * dt (m)"
    )
    jump_confirm_count: int = Field(
        default=3, ge=1, description="consistent rejected fixes in a row that re-anchor the gate"
    )
    max_distance_from_origin_m: float = Field(default=100_000.0, gt=0.0)
    clock_drift_ppm: float = Field(
        default=100.0, ge=0.0, le=10_000.0, description="sender clock drift the offset follows"
    )
    clock_reset_s: float = Field(
        default=2.0, gt=0.0, description="offset jump beyond this re-estimates the sender clock"
    )
    trust_unix_time: bool = Field(
        default=True, description="use ODOMETRY time_usec that is Unix time as the stamp"
    )
    unix_time_max_age_s: float = Field(default=2.0, gt=0.0)
    unix_time_future_tolerance_s: float = Field(default=0.05, ge=0.0)

    @field_validator("source")
    @classmethod
    def _source(cls, value: str) -> str:
        return check_chunk(value, "source")


def vehicle_name(value: str) -> str:
    Keys().pose(value, SOURCE_NAME)  # raises InvalidKeyError with the value quoted
    if value == "*":
        raise InvalidKeyError("vehicle name '*' is a wildcard")
    return value


def parse_icao(value: str | int) -> int:
    """ICAO 24-bit address from hex text (``ABCDEF``, ``0xabcdef``) or an int."""
    if isinstance(value, int):
        icao = value
    else:
        text = value.strip().lower().removeprefix("0x")
        try:
            icao = int(text, 16)
        except ValueError:
            raise ValueError(f"ICAO address {value!r} is not hexadecimal") from None
    if not 0 <= icao <= 0xFFFFFF:
        raise ValueError(f"ICAO address {value!r} is not 24-bit")
    return icao
