"""Schemas: every model round-trips, bad payloads raise only the typed error, keys are built
from the prefix, and the exported JSON Schema is current."""

from __future__ import annotations

import contextlib
import math
import random

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import (
    ALL_MESSAGES,
    FaultCommand,
    FilterMode,
    FilterParameters,
    FilterStatus,
    Keys,
    OperatorRequest,
    PayloadError,
    PayloadErrorKind,
    PoseEstimate,
    SafeCommand,
    ServiceState,
    ServiceStatus,
    SolverOutcome,
    SourceSelection,
    StateSource,
    TrackState,
    VehicleState,
    VelocityCommand,
    decode,
    decode_any,
    encode,
    encoding_for,
)
from schemas.export import JSON_DIR, expected_files
from schemas.keys import InvalidKeyError
from schemas.models import AutopilotParams, GeoOrigin, NominalLaw, OriginSource, ParamPolicy

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
nonneg = st.floats(min_value=0.0, max_value=1e6, allow_nan=False, allow_infinity=False)
stamps = st.floats(min_value=0.0, max_value=4e9, allow_nan=False)
seqs = st.integers(min_value=0, max_value=2**63 - 1)
names = st.from_regex(r"\A[A-Za-z0-9_\-]{1,64}\Z")
vec3 = st.tuples(finite, finite, finite)


def covariance(n: int) -> st.SearchStrategy[tuple[float, ...]]:
    @st.composite
    def build(draw: st.DrawFn) -> tuple[float, ...]:
        m = [[0.0] * n for _ in range(n)]
        for i in range(n):
            m[i][i] = draw(nonneg)
            for j in range(i + 1, n):
                m[i][j] = m[j][i] = draw(finite)
        return tuple(v for row in m for v in row)

    return build()


STRATEGIES = {
    VehicleState: st.builds(
        VehicleState,
        stamp=stamps, seq=seqs, vehicle=names, source=st.sampled_from(StateSource),
        position_ned_m=vec3, velocity_ned_mps=vec3, acceleration_ned_mps2=vec3,
        attitude_rpy_rad=vec3, armed=st.none() | st.booleans(),
        mode=st.none() | st.text(max_size=32),
        landed_state=st.sampled_from(["unknown", "on_ground", "in_air", "takeoff", "landing"]),
    ),
    PoseEstimate: st.builds(
        PoseEstimate,
        stamp=stamps, seq=seqs, vehicle=names, source=names, position_ned_m=vec3,
        covariance_ned_m2=covariance(3), velocity_ned_mps=st.none() | vec3,
        sent_at=st.none() | stamps,
    ),
    TrackState: st.builds(
        TrackState,
        stamp=stamps, seq=seqs, follower=names, target=names, source=names,
        position_ned_m=vec3, velocity_ned_mps=vec3, covariance=covariance(6),
        newest_measurement_stamp=stamps, measurement_age_s=nonneg, oldest_input_stamp=stamps,
    ),
    VelocityCommand: st.builds(
        VelocityCommand,
        stamp=stamps, seq=seqs, follower=names, velocity_ned_mps=vec3,
        law=st.sampled_from(NominalLaw),
        input_stamp=stamps,
    ),
    SafeCommand: st.builds(
        SafeCommand,
        stamp=stamps, seq=seqs, follower=names, velocity_ned_mps=vec3,
        desired_velocity_ned_mps=vec3, filter_mode=st.sampled_from(FilterMode), status=st.sampled_from(FilterStatus),
        target_out_of_bounds=st.booleans(),
        h_m=finite, active_constraints=st.lists(st.text(max_size=64), max_size=8).map(tuple),
        solver_status=st.sampled_from(SolverOutcome), solve_time_us=nonneg,
        input_ages_s=st.dictionaries(names, nonneg, max_size=4), input_stamp=stamps,
        valid_for_s=nonneg,
    ),
    ServiceStatus: st.builds(
        ServiceStatus,
        stamp=stamps, seq=seqs, service=names, instance=names,
        state=st.sampled_from(ServiceState), detail=st.text(max_size=100), uptime_s=nonneg,
        counters=st.dictionaries(st.text(max_size=20), st.integers(-(2**40), 2**40), max_size=5),
        filter_parameters=st.none() | st.builds(
            FilterParameters, mode=st.sampled_from(FilterMode),
            d_min_m=st.floats(0.1, 100.0), alpha_per_s=st.floats(0.1, 10.0),
            robust_alpha_per_s=st.floats(0.1, 10.0), k_sigma_pos=nonneg, k_sigma_vel=nonneg,
            v_target_max_mps=st.floats(0.1, 50.0), a_target_max_mps2=st.floats(0.1, 50.0),
            j_target_max_mps3=st.floats(0.1, 50.0), a_target_used_mps2=st.floats(0.1, 50.0),
            v_target_used_mps=st.floats(0.1, 50.0),
            target_out_of_bounds=st.booleans(), out_of_bounds_ticks=st.integers(0, 2**31),
            v_target_seen_mps=nonneg, a_target_seen_mps2=nonneg,
            rate_hz=st.none() | st.floats(1.0, 1000.0), dead_time_s=st.none() | st.floats(0.01, 2.0),
        ),
    ),
    FaultCommand: st.builds(
        FaultCommand, stamp=stamps, seq=seqs, service=names,
        kind=st.sampled_from(["drop", "delay", "duplicate"]), key_expr=st.text(max_size=256),
        duration_s=st.floats(0, 3600), delay_s=st.floats(0, 60), jitter_s=st.floats(0, 60),
    ),
    OperatorRequest: st.builds(
        OperatorRequest, stamp=stamps, seq=seqs, follower=names,
        action=st.sampled_from(["land", "follow", "hold"]), requested_by=st.text(max_size=128),
    ),
    SourceSelection: st.builds(
        SourceSelection, stamp=stamps, seq=seqs, follower=names, source=names,
        requested_by=st.text(max_size=128),
    ),
    GeoOrigin: st.builds(
        GeoOrigin, stamp=stamps, seq=seqs, vehicle=names,
        latitude_deg=st.floats(-90, 90), longitude_deg=st.floats(-180, 180),
        altitude_amsl_m=st.floats(-1000, 20000), source=st.sampled_from(OriginSource),
        home_ned_m=st.none() | vec3,
    ),
    AutopilotParams: st.builds(
        AutopilotParams, stamp=stamps, seq=seqs, vehicle=names,
        values=st.dictionaries(names, finite, max_size=12), policy=st.sampled_from(ParamPolicy),
        complete=st.booleans(), verified=st.booleans(),
        problems=st.lists(st.text(max_size=128), max_size=4).map(tuple),
    ),
}


def test_that_every_message_has_a_strategy() -> None:
    assert set(STRATEGIES) == set(ALL_MESSAGES)


@pytest.mark.parametrize("model", ALL_MESSAGES, ids=lambda m: m.SCHEMA_NAME)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_that_every_model_round_trips_through_the_codec(model, data) -> None:
    message = data.draw(STRATEGIES[model])
    payload = encode(message)
    assert decode(payload, model, encoding=encoding_for(model)) == message
    assert decode_any(payload) == message


@settings(max_examples=2000, deadline=None)
@given(payload=st.binary(max_size=512))
def test_that_random_bytes_raise_only_the_typed_error(payload: bytes) -> None:
    for model in ALL_MESSAGES:
        with contextlib.suppress(PayloadError):
            decode(payload, model)
    with contextlib.suppress(PayloadError):
        decode_any(payload)


def test_that_ten_thousand_random_and_mutated_payloads_raise_only_the_typed_error() -> None:
    rng = random.Random(20261213)
    good = encode(
        PoseEstimate(stamp=1.0, vehicle="target", source="gps", position_ned_m=(1.0, 2.0, -3.0),
                     covariance_ned_m2=(1, 0, 0, 0, 1, 0, 0, 0, 1))
    )
    accepted = 0
    for i in range(10_000):
        if i % 2:
            payload = rng.randbytes(rng.randint(0, 300))
        else:
            buf = bytearray(good)
            for _ in range(rng.randint(1, 4)):
                buf[rng.randrange(len(buf))] = rng.randrange(256)
            payload = bytes(buf)
        try:
            decode(payload, PoseEstimate)
            accepted += 1
        except PayloadError:
            pass
    # Mutations that keep a valid message exist (e.g. a changed digit), but they are rare.
    assert accepted < 2_000


def _envelope(data: dict, schema: str = PoseEstimate.schema_id()) -> bytes:
    return msgpack.packb({"schema": schema, "data": data})


GOOD_POSE = {
    "stamp": 1.0, "seq": 1, "vehicle": "target", "source": "gps",
    "position_ned_m": [1.0, 2.0, 3.0], "covariance_ned_m2": [1, 0, 0, 0, 1, 0, 0, 0, 1],
}


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b"\xc1", PayloadErrorKind.NOT_MSGPACK),
        (msgpack.packb([1, 2, 3]), PayloadErrorKind.NOT_ENVELOPE),
        (_envelope(GOOD_POSE, "safefollow.TrackState/v1"), PayloadErrorKind.WRONG_SCHEMA),
        (_envelope(GOOD_POSE, "safefollow.PoseEstimate/v2"), PayloadErrorKind.WRONG_VERSION),
        (_envelope({**GOOD_POSE, "position_ned_m": [1.0, math.nan, 3.0]}), PayloadErrorKind.INVALID),
        (_envelope({**GOOD_POSE, "position_ned_m": [1.0, math.inf, 3.0]}), PayloadErrorKind.INVALID),
        (_envelope({**GOOD_POSE, "position_ned_m": [1.0, 2.0]}), PayloadErrorKind.INVALID),
        (_envelope({k: v for k, v in GOOD_POSE.items() if k != "vehicle"}), PayloadErrorKind.INVALID),
        (_envelope({**GOOD_POSE, "extra": 1}), PayloadErrorKind.INVALID),
        (_envelope({**GOOD_POSE, "vehicle": "a/b"}), PayloadErrorKind.INVALID),
        (_envelope({**GOOD_POSE, "covariance_ned_m2": [1, 2, 0, 0, 1, 0, 0, 0, 1]}),
         PayloadErrorKind.INVALID),
        (_envelope({**GOOD_POSE, "covariance_ned_m2": [-1, 0, 0, 0, 1, 0, 0, 0, 1]}),
         PayloadErrorKind.INVALID),
        (_envelope({**GOOD_POSE, "stamp": -5.0}), PayloadErrorKind.INVALID),
        (b"\x00" * 70_000, PayloadErrorKind.TOO_LARGE),
    ],
)
def test_that_each_kind_of_bad_payload_is_named(payload: bytes, kind: PayloadErrorKind) -> None:
    with pytest.raises(PayloadError) as info:
        decode(payload, PoseEstimate)
    assert info.value.kind is kind


def test_that_the_good_reference_payload_decodes() -> None:
    assert decode(_envelope(GOOD_POSE), PoseEstimate).vehicle == "target"


def test_that_a_wrong_encoding_is_rejected_before_unpacking() -> None:
    with pytest.raises(PayloadError) as info:
        decode(_envelope(GOOD_POSE), PoseEstimate, encoding=encoding_for(TrackState))
    assert info.value.kind is PayloadErrorKind.WRONG_SCHEMA
    with pytest.raises(PayloadError):
        decode(_envelope(GOOD_POSE), PoseEstimate, encoding="text/plain")


def test_that_every_key_is_built_under_the_prefix() -> None:
    keys = Keys("lab/site-2")
    built = [
        keys.truth("target"), keys.pose("target", "gps"), keys.track("f1", "target"),
        keys.cmd_desired("f1"), keys.cmd_safe("f1"), keys.telemetry("f1"),
        keys.status("f1", "tracker"), keys.config_localisation("f1"), keys.operator("f1"), keys.fault("tracker"), keys.alive("sim", "sim-1"),
    ]
    assert all(k.startswith("lab/site-2/") for k in built)
    assert len(set(built)) == len(built)
    assert keys.pose("*", "*") == "lab/site-2/*/pose/*"
    assert keys.parse_alive(keys.alive("tracker", "t-9")) == ("tracker", "t-9")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x" * 65, "sp ace", "$dollar"])
def test_that_bad_key_chunks_are_refused(bad: str) -> None:
    with pytest.raises(InvalidKeyError, match="not a valid key chunk"):
        Keys().pose(bad, "gps")


def test_that_reserved_vehicle_names_and_bad_prefixes_are_refused() -> None:
    with pytest.raises(InvalidKeyError, match="reserved"):
        Keys().truth("config")
    with pytest.raises(InvalidKeyError):
        Keys("bad prefix")
    with pytest.raises(InvalidKeyError):
        Keys("a//b")


def test_that_the_exported_json_schemas_are_current() -> None:
    wanted = expected_files()
    on_disk = {p.name: p.read_text() for p in JSON_DIR.glob("*.json")}
    stale = sorted(n for n in wanted.keys() | on_disk.keys() if wanted.get(n) != on_disk.get(n))
    assert not stale, f"stale JSON Schema exports {stale}: run 'python -m schemas.export'"
