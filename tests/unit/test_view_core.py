"""The live view's pure core: what a Foxglove user sees, decoded back from the protobuf bytes
it produces (with the schema it advertises), not read from the objects it built."""

from __future__ import annotations

import math

import numpy as np
import pytest
from foxglove.messages import FrameTransforms, SceneUpdate

from schemas.models import (
    FilterStatus,
    SafeCommand,
    SolverOutcome,
    SourceSelection,
    TrackState,
    VehicleState,
    VelocityCommand,
)
from services.view.core import ViewConfig, ViewCore
from services.view.geometry import ellipsoid_enu, quaternion_x_to
from services.view.messages import STATUS_CODE, ViewTopic, encode_output
from tests.support.foxglove_ws import protobuf_decoder

pytestmark = pytest.mark.fast

T0 = 1_800_000_000.0
SCENE = protobuf_decoder(SceneUpdate.get_schema().name, bytes(SceneUpdate.get_schema().data))
TF = protobuf_decoder(FrameTransforms.get_schema().name, bytes(FrameTransforms.get_schema().data))


def state(vehicle: str, t: float, p: tuple[float, float, float],
          v: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> VehicleState:
    return VehicleState(stamp=t, vehicle=vehicle, source="sim", position_ned_m=p,
                        velocity_ned_mps=v)


def track(t: float, p: tuple[float, float, float], var_ned: tuple[float, float, float],
          source: str = "gps") -> TrackState:
    cov = np.diag([*var_ned, 0.1, 0.1, 0.1])
    return TrackState(stamp=t, follower="follower", target="target", source=source,
                      position_ned_m=p, velocity_ned_mps=(0.0, 0.0, 0.0),
                      covariance=tuple(cov.ravel()), newest_measurement_stamp=t,
                      measurement_age_s=0.0, oldest_input_stamp=t)


def safe(t: float, u: tuple[float, float, float], u_des: tuple[float, float, float],
         status: FilterStatus = FilterStatus.FILTERED, h_m: float = 1.5) -> SafeCommand:
    return SafeCommand(stamp=t, follower="follower", velocity_ned_mps=u,
                       desired_velocity_ned_mps=u_des, filter_mode="robust", status=status,
                       h_m=h_m, solver_status=SolverOutcome.OK, solve_time_us=120.0, input_stamp=t)


def entities(update: dict) -> dict[str, dict]:
    return {e["id"]: e for e in update["entities"]}


def xyz(d: dict) -> np.ndarray:
    return np.array([d.get("x", 0.0), d.get("y", 0.0), d.get("z", 0.0)])


def rotate(q: dict, v: np.ndarray) -> np.ndarray:
    x, y, z, w = (q.get(k, 0.0) for k in ("x", "y", "z", "w"))
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return r @ v


def flying_core(config: ViewConfig | None = None) -> tuple[ViewCore, list]:
    core = ViewCore(config or ViewConfig(d_min_m=3.0))
    out = []
    out += core.on_message("safefollow/target/truth", state("target", T0, (10.0, 2.0, -12.0)))
    out += core.on_message("safefollow/follower/track/target",
                           track(T0, (10.2, 2.0, -12.0), (4.0, 1.0, 0.25)))
    out += core.on_message("safefollow/follower/cmd/desired", VelocityCommand(
        stamp=T0, follower="follower", velocity_ned_mps=(2.0, 0.0, 0.0), law="follow",
        input_stamp=T0))
    out += core.on_message("safefollow/follower/cmd/safe",
                           safe(T0, (0.5, 0.5, 0.0), (2.0, 0.0, 0.0)))
    out += core.on_message("safefollow/follower/truth", state("follower", T0 + 0.1,
                                                              (4.0, 2.0, -12.0), (1.0, 0, 0)))
    return core, out


def test_that_the_scene_shows_both_vehicles_and_the_d_min_sphere_around_the_target() -> None:
    _, out = flying_core()
    # The track drew a first scene (no follower state yet); the follower's state the second.
    scenes = [o for o in out if o.topic is ViewTopic.SCENE]
    assert len(scenes) == 2
    ents = entities(SCENE(encode_output(scenes[-1])))
    # NED (n, e, d) is drawn as ENU (e, n, -d).
    assert np.allclose(xyz(ents["target"]["cubes"][0]["pose"]["position"]), (2.0, 10.0, 12.0))
    assert np.allclose(xyz(ents["follower"]["cubes"][0]["pose"]["position"]), (2.0, 4.0, 12.0))
    sphere = ents["d_min"]["spheres"][0]
    assert np.allclose(xyz(sphere["size"]), (6.0, 6.0, 6.0))
    assert np.allclose(xyz(sphere["pose"]["position"]), (2.0, 10.0, 12.0))
    assert all(e["frame_id"] == "world" for e in ents.values())
    assert "source gps" in ents["follower"]["texts"][0]["text"]


def test_that_the_nominal_and_safe_velocities_are_arrows_along_the_commands() -> None:
    _, out = flying_core()
    ents = entities(SCENE(encode_output([o for o in out if o.topic is ViewTopic.SCENE][-1])))
    for name, v_ned in (("nominal_velocity", (2.0, 0.0, 0.0)), ("safe_velocity", (0.5, 0.5, 0.0))):
        arrow = ents[name]["arrows"][0]
        v_enu = np.array([v_ned[1], v_ned[0], -v_ned[2]])
        direction = rotate(arrow["pose"]["orientation"], np.array([1.0, 0.0, 0.0]))
        assert np.allclose(direction, v_enu / np.linalg.norm(v_enu), atol=1e-9), name
        length = arrow.get("shaft_length", 0.0) + arrow["head_length"]
        assert length == pytest.approx(np.linalg.norm(v_enu) * 1.0), name
        assert np.allclose(xyz(arrow["pose"]["position"]), (2.0, 4.0, 12.0))


def test_that_the_track_uncertainty_ellipsoid_has_k_sigma_half_axes() -> None:
    _, out = flying_core(ViewConfig(sigma_k=2.0))
    ents = entities(SCENE(encode_output([o for o in out if o.topic is ViewTopic.SCENE][-1])))
    e = ents["track_uncertainty"]["spheres"][0]
    # σ north 2 m, east 1 m, down 0.5 m: diameters 2·2σ along the rotated axes.
    size = xyz(e["size"])
    axes = [rotate(e["pose"]["orientation"], np.eye(3)[k]) for k in range(3)]
    half = {("north", 2.0): np.array([0, 1, 0]), ("east", 1.0): np.array([1, 0, 0]),
            ("down", 0.5): np.array([0, 0, 1])}
    for (_, sigma), axis in half.items():
        k = int(np.argmax([abs(a @ axis) for a in axes]))
        assert abs(axes[k] @ axis) == pytest.approx(1.0)
        assert size[k] == pytest.approx(2 * 2.0 * sigma)


def test_that_each_safe_command_gives_a_series_row_with_lambda_h_and_status() -> None:
    core, _ = flying_core()
    out = core.on_message("safefollow/follower/cmd/safe",
                          safe(T0 + 0.02, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0),
                               FilterStatus.BRAKE_STALE_INPUT, h_m=-0.25))
    (row,) = [o.message for o in out if o.topic is ViewTopic.FILTER]
    assert row["distance_m"] == pytest.approx(6.0)
    assert row["h_m"] == -0.25 and row["status"] == "brake_stale_input"
    assert row["status_code"] == STATUS_CODE[FilterStatus.BRAKE_STALE_INPUT] >= 2
    assert row["filter_active"] == 1 and row["source"] == "gps"
    assert row["correction_mps"] == pytest.approx(math.sqrt(2.0))
    unchanged = core.on_message("safefollow/follower/cmd/safe", safe(
        T0 + 0.04, (1.0, 0, 0), (1.0, 0, 0), FilterStatus.UNCHANGED))[0].message
    assert unchanged["filter_active"] == 0 and unchanged["status_code"] == 0


def test_that_a_source_switch_is_shown_at_once_and_then_once_a_period() -> None:
    core, out = flying_core(ViewConfig(source_period_s=1.0))
    assert [o.message["source"] for o in out if o.topic is ViewTopic.SOURCE] == ["gps"]
    same = core.on_message("safefollow/follower/track/target",
                           track(T0 + 0.1, (10, 2, -12), (1, 1, 1), "gps"))
    assert not [o for o in same if o.topic is ViewTopic.SOURCE]
    core.on_message("safefollow/config/follower/localisation", SourceSelection(
        stamp=T0 + 0.15, follower="follower", source="mocap", requested_by="operator"))
    switched = core.on_message("safefollow/follower/track/target",
                               track(T0 + 0.2, (10, 2, -12), (1, 1, 1), "mocap"))
    (msg,) = [o.message for o in switched if o.topic is ViewTopic.SOURCE]
    assert msg["source"] == "mocap" and msg["requested"] == "mocap"
    assert msg["requested_by"] == "operator"


def test_that_the_scene_is_rate_limited_in_message_time() -> None:
    core = ViewCore(ViewConfig(scene_rate_hz=10.0))
    scenes = 0
    for k in range(100):  # 100 Hz for 1 s
        out = core.on_message("safefollow/follower/truth",
                              state("follower", T0 + k * 0.01, (0, 0, -5)))
        scenes += sum(o.topic is ViewTopic.SCENE for o in out)
        tfs = [o for o in out if o.topic is ViewTopic.TF]
        if tfs:
            (tf,) = TF(encode_output(tfs[0]))["transforms"]
            assert tf["child_frame_id"] == "follower" and tf["parent_frame_id"] == "world"
    assert scenes == 10


def test_that_other_keys_other_prefixes_and_wrong_types_are_ignored() -> None:
    core = ViewCore()
    assert core.on_message("other/follower/truth", state("follower", T0, (0, 0, -5))) == []
    assert core.on_message("safefollow/follower/pose/gps", state("follower", T0, (0, 0, -5))) == []
    assert core.on_message("safefollow/follower/cmd/safe", state("follower", T0, (0, 0, -5))) == []


def test_that_without_truth_the_target_is_drawn_at_its_track() -> None:
    core = ViewCore()
    core.on_message("safefollow/follower/track/target", track(T0, (7.0, 1.0, -9.0), (1, 1, 1)))
    out = core.on_message("safefollow/follower/telemetry", state("follower", T0 + 0.1, (0, 0, -9)))
    ents = entities(SCENE(encode_output([o for o in out if o.topic is ViewTopic.SCENE][-1])))
    assert np.allclose(xyz(ents["target"]["cubes"][0]["pose"]["position"]), (1.0, 7.0, 9.0))


@pytest.mark.parametrize("d", [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, 0, -1), (0.3, -0.4, 0.87)])
def test_that_an_arrow_orientation_turns_x_onto_its_direction(d: tuple[float, ...]) -> None:
    x, y, z, w = quaternion_x_to(np.array(d, dtype=float))
    got = rotate({"x": x, "y": y, "z": z, "w": w}, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(got, np.array(d) / np.linalg.norm(d), atol=1e-9)


def test_that_a_degenerate_covariance_still_gives_a_visible_proper_ellipsoid() -> None:
    diameters, q = ellipsoid_enu(np.zeros((3, 3)), 2.0)
    assert np.all(diameters > 0) and math.isclose(sum(c * c for c in q), 1.0)


def test_that_a_bad_view_config_is_refused() -> None:
    with pytest.raises(ValueError):
        ViewConfig(d_min_m=0.0)
    with pytest.raises(ValueError):
        ViewConfig(scene_rate_hz=math.nan)


def test_that_the_d_min_drawn_is_the_one_the_filter_reports_once_it_has() -> None:
    from schemas.models import ServiceState, ServiceStatus
    from services.safety_filter.config import FilterConfig
    from services.safety_filter.node import FilterNode

    core, _ = flying_core(ViewConfig(d_min_m=3.0))
    # What a filter configured for 4.5 m reports (built by the filter itself, so the message
    # cannot drift from the schema).
    params = FilterNode(FilterConfig(d_min_m=4.5)).parameters()
    before = core.on_message("safefollow/follower/cmd/safe", safe(T0 + 0.11, (1, 0, 0),
                                                                  (1, 0, 0)))[0].message
    assert before["d_min_m"] == 3.0 and before["d_min_reported"] == 0
    core.on_message("safefollow/follower/status/safety-filter", ServiceStatus(
        stamp=T0 + 0.12, service="safety-filter", instance="sf-1", state=ServiceState.OK,
        filter_parameters=params))
    row = core.on_message("safefollow/follower/cmd/safe", safe(T0 + 0.13, (1, 0, 0),
                                                               (1, 0, 0)))[0].message
    assert row["d_min_m"] == 4.5 and row["d_min_reported"] == 1
    out = core.on_message("safefollow/follower/truth", state("follower", T0 + 0.3, (4, 2, -12)))
    ents = entities(SCENE(encode_output([o for o in out if o.topic is ViewTopic.SCENE][-1])))
    assert np.allclose(xyz(ents["d_min"]["spheres"][0]["size"]), (9.0, 9.0, 9.0))
    # 6 m apart, outside 4.5 m: the sphere stays faint.
    assert ents["d_min"]["spheres"][0]["color"]["a"] == pytest.approx(0.12)


def test_that_trails_are_resent_only_every_trail_update_period() -> None:
    core = ViewCore(ViewConfig(scene_rate_hz=20.0, trail_update_period_s=0.5))
    with_trail = scenes = 0
    for k in range(200):  # 100 Hz for 2 s
        t = T0 + k * 0.01
        core.on_message("safefollow/target/truth", state("target", t, (8.0 + k * 0.02, 0, -5)))
        out = core.on_message("safefollow/follower/truth", state("follower", t, (k * 0.02, 0, -5)))
        for o in out:
            if o.topic is ViewTopic.SCENE:
                scenes += 1
                ids = set(entities(SCENE(encode_output(o))))
                assert {"follower", "target", "d_min"} <= ids  # every scene
                with_trail += "follower_trail" in ids and "target_trail" in ids
    assert scenes == 40 and with_trail == 4
