"""The view's outputs as messages: its topics, the JSON schemas of the two series, and the
bytes and schema names each topic is written with (MCAP and the Foxglove WebSocket alike)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from schemas.models import FilterStatus


class ViewTopic(StrEnum):
    SCENE = "/view/scene"
    TF = "/view/tf"
    FILTER = "/view/filter"
    SOURCE = "/view/source"


# Severity order: 0 passes u_des through, 1 changed it, >= 2 a safe fallback.
STATUS_CODE: dict[FilterStatus, int] = {s: i for i, s in enumerate(FilterStatus)}

FILTER_SCHEMA: dict[str, Any] = {
    "title": "safefollow.view.FilterSeries",
    "type": "object",
    "properties": {
        "stamp": {"type": "number", "description": "Unix time (s) of the safe command"},
        "distance_m": {"type": "number", "description": "λ: true distance (m), if known"},
        "h_m": {"type": "number", "description": "barrier value the filter used (m)"},
        "d_min_m": {"type": "number", "description": "the filter's reported d_min (m)"},
        "d_min_reported": {"type": "integer",
                           "description": "1 once the filter reported it, 0: the view's guess"},
        "status": {"type": "string", "enum": [s.value for s in FilterStatus]},
        "status_code": {"type": "integer", "description": "index in FilterStatus (0 unchanged)"},
        "filter_active": {"type": "integer", "description": "1 if the filter changed u_des"},
        "filter_mode": {"type": "string"},
        "source": {"type": "string", "description": "localisation source of the track"},
        "solve_time_us": {"type": "number"},
        "desired_speed_mps": {"type": "number"},
        "safe_speed_mps": {"type": "number"},
        "correction_mps": {"type": "number", "description": "|u_safe − u_des| (m/s)"},
    },
    "required": ["stamp", "h_m", "status", "status_code", "filter_active"],
}

SOURCE_SCHEMA: dict[str, Any] = {
    "title": "safefollow.view.Source",
    "type": "object",
    "properties": {
        "stamp": {"type": "number"},
        "source": {"type": "string", "description": "source the tracker's estimate rests on"},
        "requested": {"type": "string", "description": "last source selection put, if any"},
        "requested_by": {"type": "string"},
    },
    "required": ["stamp", "source"],
}


@dataclass(frozen=True)
class ViewOutput:
    topic: ViewTopic
    message: Any  # a foxglove message (protobuf) or, for the JSON topics, a dict
    stamp_s: float


def encode_output(output: ViewOutput) -> bytes:
    """Bytes as written to MCAP / sent on the WebSocket: protobuf, or JSON for the series."""
    if isinstance(output.message, dict):
        return json.dumps(output.message, allow_nan=False).encode()
    return output.message.encode()


def json_schema(topic: ViewTopic) -> dict[str, Any] | None:
    return {ViewTopic.FILTER: FILTER_SCHEMA, ViewTopic.SOURCE: SOURCE_SCHEMA}.get(topic)


def foxglove_schema_name(topic: ViewTopic) -> str:
    return {
        ViewTopic.SCENE: "foxglove.SceneUpdate",
        ViewTopic.TF: "foxglove.FrameTransforms",
        ViewTopic.FILTER: FILTER_SCHEMA["title"],
        ViewTopic.SOURCE: SOURCE_SCHEMA["title"],
    }[topic]
