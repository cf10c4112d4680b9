"""Typed topics: every key expression bound to the one model that travels on it.

This module is the only place that says which message goes on which key. A :class:`Topic`
carries its key *and* its model, so a publisher or subscriber built from one cannot be given
another type: ``rt.publish(topics.safe_command("follower"), msg)`` type-checks only with a
:class:`~schemas.models.SafeCommand`, and raises :class:`TypeError` at run time otherwise.

- :class:`TopicSpec` is a *family* of keys (``<p>/<follower>/cmd/safe`` for any follower): its
  name, model, the :class:`~schemas.keys.Keys` method that builds its keys, and its pattern.
  Dataflow declarations (:mod:`schemas.dataflow`) list specs.
- :class:`Topic` is one concrete key of a family (``safefollow/follower/cmd/safe``), built by
  :class:`Topics` for a deployment prefix: ``Topics(keys).safe_command("follower")``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from schemas.codec import decode, encode, encoding_for
from schemas.keys import WILDCARD, Keys
from schemas.models import (
    AutopilotParams,
    FaultCommand,
    GeoOrigin,
    Message,
    OperatorRequest,
    PoseEstimate,
    SafeCommand,
    ServiceStatus,
    SourceSelection,
    TrackState,
    VehicleState,
    VelocityCommand,
)

M = TypeVar("M", bound=Message)

_TEMPLATE_PREFIX = "__prefix__"


@dataclass(frozen=True)
class TopicSpec(Generic[M]):
    """A family of keys and the model on all of them.

    ``name`` is the short name used in dataflow declarations and the compose file's
    ``x-inputs``/``x-outputs``; ``params`` are the key's variable chunks, in the order the
    :class:`Keys` method ``build`` takes them.
    """

    name: str
    model: type[M]
    build: Callable[..., str] = field(repr=False)
    params: tuple[str, ...]
    doc: str

    def at(self, keys: Keys, *args: str) -> Topic[M]:
        """The concrete topic for these parameter values (``*`` allowed: a subscription)."""
        if len(args) != len(self.params):
            raise TypeError(f"topic {self.name!r} takes ({', '.join(self.params)}), got {args!r}")
        return Topic(self.build(keys, *args), self.model, self)

    def pattern(self, keys: Keys | None = None) -> str:
        """Every key of the family as one zenoh key expression (each parameter ``*``)."""
        return self.build(keys or Keys(), *(WILDCARD,) * len(self.params))

    def template(self) -> str:
        """The key with its parameters named, for documents: ``<p>/<follower>/cmd/safe``."""
        marks = [f"__{i}__" for i in range(len(self.params))]
        key = self.build(Keys(_TEMPLATE_PREFIX), *marks)
        key = "<p>" + key.removeprefix(_TEMPLATE_PREFIX)
        for mark, name in zip(marks, self.params, strict=True):
            key = key.replace(mark, f"<{name}>")
        return key


@dataclass(frozen=True)
class Topic(Generic[M]):
    """One key and its model: encode, decode and publish through it, never through a bare key."""

    key: str
    model: type[M]
    spec: TopicSpec[M] = field(repr=False, compare=False)

    @property
    def encoding(self) -> str:
        return encoding_for(self.model)

    def check(self, message: object) -> M:
        """``message`` if it is this topic's model; :class:`TypeError` naming both otherwise."""
        if not isinstance(message, self.model):
            raise TypeError(f"{self.key} takes {self.model.__name__}, got {type(message).__name__}")
        return message

    def encode(self, message: M) -> bytes:
        return encode(self.check(message))

    def decode(self, payload: bytes | bytearray | memoryview, *, encoding: str | None = None) -> M:
        """Decode as this topic's model (raises :class:`~schemas.codec.PayloadError`)."""
        return decode(payload, self.model, encoding=encoding)


def _spec(
    name: str, model: type[M], build: Callable[..., str], params: tuple[str, ...], doc: str
) -> TopicSpec[M]:
    return TopicSpec(name=name, model=model, build=build, params=params, doc=doc)


# ---- the key space: one line per family --------------------------------------------------

TRUTH = _spec("truth", VehicleState, Keys.truth, ("vehicle",), "simulator ground truth")
POSE = _spec("pose", PoseEstimate, Keys.pose, ("vehicle", "source"), "one localisation measurement")
TRACK = _spec("track", TrackState, Keys.track, ("follower", "target"), "tracker's estimate")
DESIRED_COMMAND = _spec(
    "cmd/desired", VelocityCommand, Keys.cmd_desired, ("follower",), "nominal (unfiltered) law"
)
TAKEOFF_REQUEST = _spec(
    "cmd/takeoff",
    VelocityCommand,
    Keys.cmd_takeoff,
    ("follower",),
    "the bridge's take-off climb, a nominal for the filter",
)
SAFE_COMMAND = _spec(
    "cmd/safe", SafeCommand, Keys.cmd_safe, ("follower",), "the safety filter's output"
)
TELEMETRY = _spec(
    "telemetry", VehicleState, Keys.telemetry, ("follower",), "the autopilot's own estimate"
)
ORIGIN = _spec("origin", GeoOrigin, Keys.origin, ("follower",), "autopilot local-frame origin")
AUTOPILOT_PARAMS = _spec(
    "autopilot/params",
    AutopilotParams,
    Keys.autopilot_params,
    ("follower",),
    "autopilot parameters read back",
)
STATUS = _spec(
    "status", ServiceStatus, Keys.status, ("follower", "service"), "periodic service health"
)
OPERATOR = _spec(
    "operator", OperatorRequest, Keys.operator, ("follower",), "land / follow / hold request"
)
SOURCE_SELECTION = _spec(
    "config/localisation",
    SourceSelection,
    Keys.config_localisation,
    ("follower",),
    "tracker's localisation source (put / query)",
)
FAULT = _spec("fault", FaultCommand, Keys.fault, ("service",), "fault injection")

ALL_SPECS: tuple[TopicSpec[Any], ...] = (
    TRUTH,
    POSE,
    TRACK,
    DESIRED_COMMAND,
    TAKEOFF_REQUEST,
    SAFE_COMMAND,
    TELEMETRY,
    ORIGIN,
    AUTOPILOT_PARAMS,
    STATUS,
    OPERATOR,
    SOURCE_SELECTION,
    FAULT,
)
SPECS_BY_NAME: dict[str, TopicSpec[Any]] = {s.name: s for s in ALL_SPECS}
# Which spec a Keys method builds (the dataflow contract test reads shells by these names).
SPECS_BY_KEYS_METHOD: dict[str, TopicSpec[Any]] = {s.build.__name__: s for s in ALL_SPECS}


@dataclass(frozen=True)
class Topics:
    """Concrete typed topics under one deployment prefix (``ServiceRuntime.topics``)."""

    keys: Keys = field(default_factory=Keys)

    def truth(self, vehicle: str) -> Topic[VehicleState]:
        return TRUTH.at(self.keys, vehicle)

    def pose(self, vehicle: str, source: str) -> Topic[PoseEstimate]:
        return POSE.at(self.keys, vehicle, source)

    def track(self, follower: str, target: str) -> Topic[TrackState]:
        return TRACK.at(self.keys, follower, target)

    def desired_command(self, follower: str) -> Topic[VelocityCommand]:
        return DESIRED_COMMAND.at(self.keys, follower)

    def takeoff_request(self, follower: str) -> Topic[VelocityCommand]:
        return TAKEOFF_REQUEST.at(self.keys, follower)

    def safe_command(self, follower: str) -> Topic[SafeCommand]:
        return SAFE_COMMAND.at(self.keys, follower)

    def telemetry(self, follower: str) -> Topic[VehicleState]:
        return TELEMETRY.at(self.keys, follower)

    def origin(self, follower: str) -> Topic[GeoOrigin]:
        return ORIGIN.at(self.keys, follower)

    def autopilot_params(self, follower: str) -> Topic[AutopilotParams]:
        return AUTOPILOT_PARAMS.at(self.keys, follower)

    def status(self, follower: str, service: str) -> Topic[ServiceStatus]:
        return STATUS.at(self.keys, follower, service)

    def operator(self, follower: str) -> Topic[OperatorRequest]:
        return OPERATOR.at(self.keys, follower)

    def source_selection(self, follower: str) -> Topic[SourceSelection]:
        return SOURCE_SELECTION.at(self.keys, follower)

    def fault(self, service: str) -> Topic[FaultCommand]:
        return FAULT.at(self.keys, service)


# Which spec a Topics method builds (the contract test reads shells that use topics).
SPECS_BY_TOPICS_METHOD: dict[str, TopicSpec[Any]] = {
    "truth": TRUTH,
    "pose": POSE,
    "track": TRACK,
    "desired_command": DESIRED_COMMAND,
    "takeoff_request": TAKEOFF_REQUEST,
    "safe_command": SAFE_COMMAND,
    "telemetry": TELEMETRY,
    "origin": ORIGIN,
    "autopilot_params": AUTOPILOT_PARAMS,
    "status": STATUS,
    "operator": OPERATOR,
    "source_selection": SOURCE_SELECTION,
    "fault": FAULT,
}

TOPICS = Topics()
