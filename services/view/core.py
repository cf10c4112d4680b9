"""Pure core of the live view (no I/O): decoded zenoh messages in, Foxglove messages out.

The same core feeds ``safefollow view`` (Foxglove WebSocket) and the run's MCAP recorder, so a
recording opened in Foxglove shows what the live view showed.

Topics it produces (``ViewTopic``):

- ``/view/scene`` (foxglove.SceneUpdate): both vehicles, the d_min sphere around the target,
  the nominal and the safe velocity as arrows from the follower, the track's position
  uncertainty as an ellipsoid (``sigma_k`` standard deviations), trails, labels;
- ``/view/tf`` (foxglove.FrameTransforms): ``world`` → ``follower`` / ``target`` (a camera can
  follow a vehicle);
- ``/view/filter`` (JSON, ``FILTER_SCHEMA``): one row per safe command — λ (true distance),
  the barrier value h, the filter status (name and code), solve time, speeds;
- ``/view/source`` (JSON, ``SOURCE_SCHEMA``): the localisation source in use, on change and
  every ``source_period_s``.

Frames: the stack is NED (x north, y east, z down); Foxglove's 3-D panel is z-up, so the scene
is drawn in ``world`` = ENU (x east, y north, z up): ``(n, e, d) → (e, n, −d)`` (``geometry.py``).
The topics, the series' JSON schemas and the encoding of each output are in ``messages.py``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from schemas.keys import DEFAULT_PREFIX, Keys
from schemas.models import (
    FilterStatus,
    Message,
    SafeCommand,
    ServiceStatus,
    SourceSelection,
    TrackState,
    VehicleState,
    VelocityCommand,
)
from services.view.geometry import ellipsoid_enu, ned_to_enu, quaternion_x_to, yaw_quaternion_enu
from services.view.messages import STATUS_CODE, ViewOutput, ViewTopic

# ``X as X``: re-exported, as the run's recorder writes the view's outputs through this module.
from services.view.messages import encode_output as encode_output
from services.view.messages import foxglove_schema_name as foxglove_schema_name
from services.view.messages import json_schema as json_schema

_FOLLOWER_RGBA = (0.12, 0.47, 0.71, 1.0)
_TARGET_RGBA = (0.84, 0.15, 0.16, 1.0)
_NOMINAL_RGBA = (0.55, 0.55, 0.55, 0.9)
_SAFE_RGBA = (0.17, 0.63, 0.17, 1.0)
_ELLIPSOID_RGBA = (1.0, 0.75, 0.0, 0.35)


@dataclass(frozen=True)
class ViewConfig:
    """What the view draws. ``d_min_m`` is only drawn until the filter reports the d_min it
    uses (in its ServiceStatus); from then on the filter's value is drawn."""

    prefix: str = DEFAULT_PREFIX
    follower: str = "follower"
    target: str = "target"
    d_min_m: float = 3.0
    sigma_k: float = 2.0  # ellipsoid half-axes in standard deviations
    scene_rate_hz: float = 20.0
    source_period_s: float = 1.0
    arrow_time_s: float = 1.0  # an arrow is as long as the path flown in this time at v
    trail_points: int = 300
    trail_period_s: float = 0.1  # one trail point per this
    # Trails are most of a scene's bytes: resent this often only (an entity left out of an
    # update stays as it was), which keeps a recording's scene a fraction of its messages.
    trail_update_period_s: float = 0.5
    frame_id: str = "world"

    def __post_init__(self) -> None:
        Keys(self.prefix)  # raises on a bad prefix
        for name in ("d_min_m", "sigma_k", "scene_rate_hz", "source_period_s", "arrow_time_s",
                     "trail_period_s", "trail_update_period_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"ViewConfig.{name} must be a finite number > 0, not {value!r}")
        if self.trail_points < 2:
            raise ValueError("ViewConfig.trail_points must be >= 2")


def _timestamp(stamp_s: float) -> Timestamp:
    sec = math.floor(stamp_s)
    return Timestamp(sec, min(round((stamp_s - sec) * 1e9), 999_999_999))


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _vec(v: np.ndarray) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(q: tuple[float, float, float, float]) -> Quaternion:
    return Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])


class _Every:
    """Due once per period on a grid of message time, so a stream whose rate is the period's
    (with jitter) keeps every frame instead of every other; resyncs after a gap."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._next = -math.inf

    def due(self, stamp: float) -> bool:
        if stamp < self._next - 1e-3 * self.period_s:
            return False
        behind = stamp - self._next >= self.period_s
        self._next = stamp + self.period_s if behind else self._next + self.period_s
        return True


@dataclass
class _VehicleView:
    position_enu: np.ndarray
    velocity_enu: np.ndarray
    yaw_ned_rad: float
    stamp: float
    from_truth: bool
    trail: deque[np.ndarray] = field(default_factory=deque)
    trail_stamp: float = -math.inf


class ViewCore:
    """Feed it every decoded message (``on_message``); it returns what to log, in order."""

    def __init__(self, config: ViewConfig | None = None) -> None:
        self.config = config or ViewConfig()
        c = self.config
        keys = Keys(c.prefix)
        self._routes: dict[str, str] = {
            keys.truth(c.follower): "follower_truth",
            keys.telemetry(c.follower): "follower_telemetry",
            keys.truth(c.target): "target_truth",
            keys.track(c.follower, c.target): "track",
            keys.cmd_desired(c.follower): "desired",
            keys.cmd_safe(c.follower): "safe",
            keys.config_localisation(c.follower): "selection",
            keys.status(c.follower, "safety-filter"): "filter_status",
        }
        self._d_min_reported_m: float | None = None
        self._vehicles: dict[str, _VehicleView] = {}
        self._track: TrackState | None = None
        self._desired: VelocityCommand | None = None
        self._safe: SafeCommand | None = None
        self._selection: SourceSelection | None = None
        self._source: str | None = None
        self._scene_clock = _Every(1.0 / self.config.scene_rate_hz)
        self._trail_clock = _Every(self.config.trail_update_period_s)
        self._last_source = -math.inf
        self.counts: dict[ViewTopic, int] = dict.fromkeys(ViewTopic, 0)

    # --- input ------------------------------------------------------------------------------

    def on_message(self, key: str, message: Message) -> list[ViewOutput]:
        route = self._routes.get(str(key))
        out: list[ViewOutput] = []
        if route is None:
            return out
        if route in ("follower_truth", "follower_telemetry", "target_truth"):
            if not isinstance(message, VehicleState):
                return out
            name = self.config.target if route == "target_truth" else self.config.follower
            self._vehicle(name, message, from_truth=route != "follower_telemetry")
            if name == self.config.follower:
                out += self._maybe_scene(message.stamp)
        elif route == "track" and isinstance(message, TrackState):
            self._track = message
            if self._source != message.source:
                self._source = message.source
                self._last_source = -math.inf  # a switch is shown at once
            out += self._maybe_source(message.stamp)
            if self.config.follower not in self._vehicles:  # no state yet: the track drives
                out += self._maybe_scene(message.stamp)
        elif route == "desired" and isinstance(message, VelocityCommand):
            self._desired = message
        elif route == "safe" and isinstance(message, SafeCommand):
            self._safe = message
            out.append(self._filter_row(message))
        elif route == "filter_status" and isinstance(message, ServiceStatus):
            params = getattr(message, "filter_parameters", None)
            if params is not None:
                self._d_min_reported_m = float(params.d_min_m)
        elif route == "selection" and isinstance(message, SourceSelection):
            self._selection = message
            self._last_source = -math.inf
            out += self._maybe_source(message.stamp)
        for o in out:
            self.counts[o.topic] += 1
        return out

    def _vehicle(self, name: str, m: VehicleState, *, from_truth: bool) -> None:
        prev = self._vehicles.get(name)
        if prev is not None and prev.from_truth and not from_truth:
            return  # truth wins over the autopilot's estimate when both come
        if prev is not None and m.stamp < prev.stamp:
            return  # out of order: keep the newest
        view = _VehicleView(
            ned_to_enu(m.position_ned_m),
            ned_to_enu(m.velocity_ned_mps),
            float(m.attitude_rpy_rad[2]),
            m.stamp,
            from_truth,
            prev.trail if prev is not None else deque(maxlen=self.config.trail_points),
            prev.trail_stamp if prev is not None else -math.inf,
        )
        if m.stamp - view.trail_stamp >= self.config.trail_period_s:
            view.trail.append(view.position_enu)
            view.trail_stamp = m.stamp
        self._vehicles[name] = view

    # --- series -----------------------------------------------------------------------------

    @property
    def d_min_m(self) -> float:
        """The filter's reported d_min once known, else the configured guess."""
        return self._d_min_reported_m if self._d_min_reported_m is not None else (
            self.config.d_min_m)

    def distance_m(self) -> float | None:
        f = self._vehicles.get(self.config.follower)
        t = self._vehicles.get(self.config.target)
        if f is None or t is None:
            return None
        return float(np.linalg.norm(t.position_enu - f.position_enu))

    def _filter_row(self, c: SafeCommand) -> ViewOutput:
        u = np.asarray(c.velocity_ned_mps)
        u_des = np.asarray(c.desired_velocity_ned_mps)
        row: dict[str, Any] = {
            "stamp": c.stamp,
            "h_m": c.h_m,
            "d_min_m": self.d_min_m,
            "d_min_reported": int(self._d_min_reported_m is not None),
            "status": c.status.value,
            "status_code": STATUS_CODE[c.status],
            "filter_active": int(c.status is not FilterStatus.UNCHANGED),
            "filter_mode": c.filter_mode,
            "solve_time_us": c.solve_time_us,
            "desired_speed_mps": float(np.linalg.norm(u_des)),
            "safe_speed_mps": float(np.linalg.norm(u)),
            "correction_mps": float(np.linalg.norm(u - u_des)),
        }
        d = self.distance_m()
        if d is not None:
            row["distance_m"] = d
        if self._source is not None:
            row["source"] = self._source
        return ViewOutput(ViewTopic.FILTER, row, c.stamp)

    def _maybe_source(self, stamp: float) -> list[ViewOutput]:
        if self._source is None or stamp - self._last_source < self.config.source_period_s:
            return []
        self._last_source = stamp
        row: dict[str, Any] = {"stamp": stamp, "source": self._source}
        if self._selection is not None:
            row["requested"] = self._selection.source
            row["requested_by"] = self._selection.requested_by
        return [ViewOutput(ViewTopic.SOURCE, row, stamp)]

    # --- scene ------------------------------------------------------------------------------

    def _maybe_scene(self, stamp: float) -> list[ViewOutput]:
        if not self._scene_clock.due(stamp):
            return []
        return [
            ViewOutput(ViewTopic.SCENE, self.scene(stamp), stamp),
            ViewOutput(ViewTopic.TF, self.transforms(stamp), stamp),
        ]

    def _entity(self, stamp: float, entity_id: str, **primitives: Any) -> SceneEntity:
        return SceneEntity(
            timestamp=_timestamp(stamp), frame_id=self.config.frame_id, id=entity_id, **primitives
        )

    def _target_position(self) -> tuple[np.ndarray | None, float]:
        """Truth if there is one (simulation), else the track (a real flight)."""
        t = self._vehicles.get(self.config.target)
        if t is not None:
            return t.position_enu, t.yaw_ned_rad
        if self._track is not None:
            return ned_to_enu(self._track.position_ned_m), 0.0
        return None, 0.0

    def scene(self, stamp: float) -> SceneUpdate:
        c = self.config
        entities: list[SceneEntity] = []
        f = self._vehicles.get(c.follower)
        target_pos, target_yaw = self._target_position()
        d_min = self.d_min_m
        inside = (d := self.distance_m()) is not None and d < d_min
        trails = self._trail_clock.due(stamp)
        if f is not None:
            entities.append(self._body(stamp, "follower", f.position_enu, f.yaw_ned_rad,
                                       _FOLLOWER_RGBA, self._follower_label()))
            if trails:
                entities.append(self._trail(stamp, "follower_trail", f.trail, _FOLLOWER_RGBA))
        if target_pos is not None:
            entities.append(self._body(stamp, "target", target_pos, target_yaw, _TARGET_RGBA,
                                       "target"))
            entities.append(self._entity(stamp, "d_min", spheres=[SpherePrimitive(
                pose=Pose(position=_vec(target_pos), orientation=_quat((0, 0, 0, 1))),
                size=_vec(np.full(3, 2.0 * d_min)),
                # More opaque while the follower is inside: it must show at a glance.
                color=_color((0.84, 0.15, 0.16, 0.40 if inside else 0.12)),
            )]))
            t = self._vehicles.get(c.target)
            if t is not None and trails:
                entities.append(self._trail(stamp, "target_trail", t.trail, _TARGET_RGBA))
        if self._track is not None:
            cov = np.asarray(self._track.covariance, dtype=float).reshape(6, 6)[:3, :3]
            diameters, q = ellipsoid_enu(cov, c.sigma_k)
            entities.append(self._entity(stamp, "track_uncertainty", spheres=[SpherePrimitive(
                pose=Pose(position=_vec(ned_to_enu(self._track.position_ned_m)),
                          orientation=_quat(q)),
                size=_vec(diameters),
                color=_color(_ELLIPSOID_RGBA),
            )]))
        if f is not None:
            desired = self._desired.velocity_ned_mps if self._desired is not None else (
                self._safe.desired_velocity_ned_mps if self._safe is not None else None)
            safe = self._safe.velocity_ned_mps if self._safe is not None else None
            entities.append(self._arrow(stamp, "nominal_velocity", f.position_enu, desired,
                                        _NOMINAL_RGBA, 0.08))
            entities.append(self._arrow(stamp, "safe_velocity", f.position_enu, safe,
                                        _SAFE_RGBA, 0.12))
        return SceneUpdate(entities=entities)

    def _follower_label(self) -> str:
        parts = ["follower"]
        if self._source is not None:
            parts.append(f"source {self._source}")
        if self._safe is not None:
            parts.append(self._safe.status.value)
        return " · ".join(parts)

    def _body(self, stamp: float, entity_id: str, pos: np.ndarray, yaw_ned: float,
              rgba: tuple[float, float, float, float], label: str) -> SceneEntity:
        pose = Pose(position=_vec(pos), orientation=_quat(yaw_quaternion_enu(yaw_ned)))
        above = Pose(position=_vec(pos + np.array([0.0, 0.0, 0.8])),
                     orientation=_quat((0, 0, 0, 1)))
        return self._entity(
            stamp, entity_id,
            cubes=[CubePrimitive(pose=pose, size=Vector3(x=0.6, y=0.6, z=0.2),
                                 color=_color(rgba))],
            texts=[TextPrimitive(pose=above, billboard=True, font_size=14.0,
                                 scale_invariant=True, color=_color(rgba), text=label)],
        )

    def _trail(self, stamp: float, entity_id: str, trail: deque[np.ndarray],
               rgba: tuple[float, float, float, float]) -> SceneEntity:
        if len(trail) < 2:
            return self._entity(stamp, entity_id)
        return self._entity(stamp, entity_id, lines=[LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            pose=Pose(position=Vector3(x=0, y=0, z=0), orientation=_quat((0, 0, 0, 1))),
            thickness=2.0, scale_invariant=True,
            points=[Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in trail],
            color=_color((rgba[0], rgba[1], rgba[2], 0.6)),
        )])

    def _arrow(self, stamp: float, entity_id: str, origin: np.ndarray,
               velocity_ned: tuple[float, float, float] | None,
               rgba: tuple[float, float, float, float], diameter_m: float) -> SceneEntity:
        """An empty entity when there is no velocity: it replaces the last arrow."""
        if velocity_ned is None:
            return self._entity(stamp, entity_id)
        v = ned_to_enu(velocity_ned)
        length = float(np.linalg.norm(v)) * self.config.arrow_time_s
        if length < 1e-3:
            return self._entity(stamp, entity_id)
        head = min(0.3, 0.4 * length)
        return self._entity(stamp, entity_id, arrows=[ArrowPrimitive(
            pose=Pose(position=_vec(origin), orientation=_quat(quaternion_x_to(v))),
            shaft_length=length - head, shaft_diameter=diameter_m,
            head_length=head, head_diameter=2.5 * diameter_m, color=_color(rgba),
        )])

    def transforms(self, stamp: float) -> FrameTransforms:
        out = []
        for name in (self.config.follower, self.config.target):
            v = self._vehicles.get(name)
            if v is None:
                continue
            out.append(FrameTransform(
                timestamp=_timestamp(stamp), parent_frame_id=self.config.frame_id,
                child_frame_id=name, translation=_vec(v.position_enu),
                rotation=_quat(yaw_quaternion_enu(v.yaw_ned_rad)),
            ))
        return FrameTransforms(transforms=out)
