"""The bridge service's one frozen config: the autopilot's connection and ids, the state
machine's (``bridge``), the loop's trigger and the parameter check."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas.keys import check_chunk
from services.mavlink_bridge.core import BridgeConfig, BridgeTrigger
from services.mavlink_bridge.params import ParamCheckConfig
from services.runtime import RuntimeSettings


class BridgeServiceConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    follower: str = "follower"
    autopilot: str = Field(
        "udpin:0.0.0.0:14540",
        description="pymavlink connection: udpin:HOST:PORT (PX4 SITL onboard link sends to "
        "14540), udpout:HOST:PORT, or a serial device path with ',BAUD'",
    )
    autopilot_system_id: int = Field(0, ge=0, le=255, description="0: the first PX4 heard")
    system_id: int = Field(1, ge=1, le=255, description="ours; PX4 companions share the sysid")
    component_id: int = Field(191, ge=1, le=255, description="MAV_COMP_ID_ONBOARD_COMPUTER")
    bridge: BridgeConfig = BridgeConfig()
    trigger: BridgeTrigger = BridgeTrigger.COMMAND
    params: ParamCheckConfig = ParamCheckConfig()
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("follower")
    @classmethod
    def _name(cls, value: str) -> str:
        return check_chunk(value, "follower")
