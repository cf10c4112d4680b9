"""Message schemas, codec and key expressions shared by every safefollow service."""

from schemas.codec import PayloadError, PayloadErrorKind, decode, decode_any, encode, encoding_for
from schemas.keys import Keys
from schemas.models import (
    ALL_MESSAGES,
    FaultCommand,
    FilterMode,
    FilterParameters,
    FilterStatus,
    Message,
    OperatorRequest,
    PoseEstimate,
    SafeCommand,
    ServiceState,
    ServiceStatus,
    SourceSelection,
    StateSource,
    TrackState,
    VehicleState,
    VelocityCommand,
)

__all__ = [
    "ALL_MESSAGES",
    "FaultCommand",
    "FilterMode",
    "FilterParameters",
    "FilterStatus",
    "Keys",
    "Message",
    "OperatorRequest",
    "PayloadError",
    "PayloadErrorKind",
    "PoseEstimate",
    "SafeCommand",
    "ServiceState",
    "ServiceStatus",
    "SourceSelection",
    "StateSource",
    "TrackState",
    "VehicleState",
    "VelocityCommand",
    "decode",
    "decode_any",
    "encode",
    "encoding_for",
]
