"""The service's ``[localisation_mavlink]`` config: where to read, which sender is which
vehicle, the converter's settings and the runtime's."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas.keys import check_chunk
from services.localisation.mavlink.converter import MavlinkPoseConverter
from services.localisation.mavlink.settings import (
    ConverterSettings,
    LocalFrame,
    parse_icao,
    vehicle_name,
)
from services.runtime.config import RuntimeSettings

SERVICE_NAME = "localisation-mavlink"
CONFIG_SECTION = "localisation_mavlink"


class MavlinkSourceConfig(BaseModel):
    """``[localisation_mavlink]`` config section (CLI flags override)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    listen_mavlink: str = Field(
        default="udpin:0.0.0.0:14550", description="pymavlink connection string"
    )
    origin: tuple[float, float, float] | None = Field(
        default=None, description="lat deg, lon deg, alt m AMSL of our NED frame's origin"
    )
    vehicles: dict[int, str] = Field(default_factory=dict, description="MAVLink sysid -> vehicle")
    icao_vehicles: dict[str, str] = Field(
        default_factory=dict, description="ICAO address (hex) -> vehicle"
    )
    local_frames: dict[str, LocalFrame] = Field(default_factory=dict)
    scope: str = Field(default="system", description="first key chunk of the status key")
    no_data_degraded_s: float = Field(
        default=2.0, gt=0.0, description="status DEGRADED when nothing was published this long"
    )
    converter: ConverterSettings = ConverterSettings()
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("vehicles")
    @classmethod
    def _vehicles(cls, value: dict[int, str]) -> dict[int, str]:
        for sysid, name in value.items():
            if not 1 <= sysid <= 255:
                raise ValueError(f"sysid {sysid} is not 1..255")
            vehicle_name(name)
        return value

    @field_validator("icao_vehicles")
    @classmethod
    def _icao(cls, value: dict[str, str]) -> dict[str, str]:
        for icao, name in value.items():
            parse_icao(icao)
            vehicle_name(name)
        return value

    @field_validator("scope")
    @classmethod
    def _scope(cls, value: str) -> str:
        return check_chunk(value, "scope")

    @field_validator("origin")
    @classmethod
    def _origin(cls, value: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if value is not None:
            lat, lon, alt = value
            if not (-90 < lat < 90 and -180 <= lon <= 180 and math.isfinite(alt)):
                raise ValueError(f"origin {value!r} is not lat,lon,alt")
        return value


def converter_from_config(cfg: MavlinkSourceConfig) -> MavlinkPoseConverter:
    """The converter the config describes (raises ValueError / InvalidKeyError on bad maps)."""
    if cfg.origin is None:
        raise ValueError("origin is required (--origin LAT,LON,ALT or origin = [...])")
    lat, lon, alt = cfg.origin
    return MavlinkPoseConverter(
        lat,
        lon,
        alt,
        cfg.vehicles,
        icao_vehicles={parse_icao(k): v for k, v in cfg.icao_vehicles.items()},
        local_frames=cfg.local_frames,
        settings=cfg.converter,
    )
