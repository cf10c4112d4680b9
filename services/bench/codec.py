"""Bench ``codec``: encode + validate + decode of each message type vs raw msgpack.

``codec``: ``schemas.decode(schemas.encode(msg), type(msg))`` (model_dump, envelope, packb,
unpackb with limits, envelope check, pydantic validation). Floor: ``msgpack.unpackb(
msgpack.packb(d))`` of ``d = msg.model_dump(mode="json")`` computed once. Each sample is the
mean over a batch of calls (a single raw call is ~1 µs, near the timer's resolution).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from enum import Enum
from types import UnionType
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import msgpack

from schemas import (
    ALL_MESSAGES,
    FilterStatus,
    Message,
    OperatorRequest,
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
    encode,
)

_T = 1_760_000_000.25


def _cov(n: int, var: float) -> tuple[float, ...]:
    return tuple(var if i == j else 0.0 for i in range(n) for j in range(n))


def example_messages() -> dict[type[Message], Message]:
    """A realistic, fully populated instance of each message type."""
    return {
        VehicleState: VehicleState(
            stamp=_T, seq=1234, vehicle="follower", source=StateSource.AUTOPILOT,
            position_ned_m=(1.25, -3.5, -10.0), velocity_ned_mps=(2.0, 0.1, -0.05),
            acceleration_ned_mps2=(0.1, 0.0, 0.02), attitude_rpy_rad=(0.01, -0.05, 1.2),
            armed=True, mode="OFFBOARD", landed_state="in_air",
        ),
        PoseEstimate: PoseEstimate(
            stamp=_T, seq=99, vehicle="target", source="mocap",
            position_ned_m=(7.1, -3.4, -10.2), covariance_ned_m2=_cov(3, 1e-6),
            velocity_ned_mps=None, sent_at=_T + 0.005,
        ),
        TrackState: TrackState(
            stamp=_T, seq=4321, follower="follower", target="target", source="mocap",
            position_ned_m=(7.1, -3.4, -10.2), velocity_ned_mps=(2.5, 0.0, 0.0),
            covariance=_cov(6, 1e-4), newest_measurement_stamp=_T - 0.004,
            measurement_age_s=0.004, oldest_input_stamp=_T - 0.01,
        ),
        VelocityCommand: VelocityCommand(
            stamp=_T, seq=4321, follower="follower", velocity_ned_mps=(3.0, 0.2, 0.0),
            law="follow", input_stamp=_T - 0.01,
        ),
        SafeCommand: SafeCommand(
            stamp=_T, seq=4321, follower="follower", velocity_ned_mps=(2.1, 0.2, 0.0),
            desired_velocity_ned_mps=(3.0, 0.2, 0.0), filter_mode="aware",
            status=FilterStatus.FILTERED, h_m=0.4, active_constraints=("cbf:target",),
            solver_status=SolverOutcome.OK, solve_time_us=85.0,
            input_ages_s={"track": 0.004, "telemetry": 0.02, "desired": 0.001},
            input_stamp=_T - 0.01, valid_for_s=0.5, track_seq=4321, state_seq=1234,
        ),
        ServiceStatus: ServiceStatus(
            stamp=_T, seq=17, service="safety-filter", instance="safety-filter-1234",
            state=ServiceState.OK, detail="mode=aware rate=50Hz", uptime_s=17.0,
            counters={"ticks": 850, "ticks.missed": 0, "filtered": 120, "unchanged": 730,
                      "rejected": 0, "stale": 0},
        ),
        SourceSelection: SourceSelection(
            stamp=_T, seq=2, follower="follower", source="gps", requested_by="operator"
        ),
        OperatorRequest: OperatorRequest(
            stamp=_T, seq=3, follower="follower", action="land", requested_by="operator"
        ),
    }


def _value(annotation: Any) -> Any:
    """A plausible value of a (simple) field type, for messages without a hand-made example."""
    origin, args = get_origin(annotation), get_args(annotation)
    if origin is Annotated:
        return _value(args[0])
    if origin is Literal:
        return args[0]
    if origin in (Union, UnionType):
        return _value(next(a for a in args if a is not type(None)))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return ()
        return tuple(_value(a) for a in args)
    if origin is dict:
        return {}
    if isinstance(annotation, type):
        if issubclass(annotation, Enum):
            return next(iter(annotation))
        if annotation is bool:
            return True
        if annotation is int:
            return 1
        if annotation is float:
            return 1.0
        if annotation is str:
            return "x1"
    raise TypeError(f"no example value for {annotation!r}")


def synthesise(model: type[Message]) -> Message:
    """An instance with every required field filled by :func:`_value` (TypeError if it cannot)."""
    data: dict[str, Any] = {}
    for name, info in model.model_fields.items():
        if info.is_required():
            data[name] = _T if name == "stamp" else _value(info.annotation)
    try:
        return model(**data)
    except ValueError as exc:
        raise TypeError(f"cannot synthesise {model.__name__}: {exc}") from None


def examples_for_all() -> tuple[dict[type[Message], Message], list[str]]:
    """Hand-made examples, synthesised ones for new types; names of types with neither."""
    examples = example_messages()
    missing = []
    for model in ALL_MESSAGES:
        if model not in examples:
            try:
                examples[model] = synthesise(model)
            except TypeError:
                missing.append(model.SCHEMA_NAME)
    return examples, missing


def _batch_mean_us(fn: Callable[[], Any], batch: int) -> float:
    perf = time.perf_counter_ns
    t0 = perf()
    for _ in range(batch):
        fn()
    return (perf() - t0) / 1e3 / batch


def run(*, n: int, repeat: int, warmup: int, batch: int = 20) -> dict[str, Any]:
    from services.bench.common import ratio_summary, stats

    examples, missing = examples_for_all()
    cases: list[dict[str, Any]] = []
    for model in ALL_MESSAGES:
        if model not in examples:
            continue
        msg = examples[model]
        payload = encode(msg)
        assert decode(payload, model) == msg
        data = msg.model_dump(mode="json")
        raw = msgpack.packb(data, use_bin_type=True)

        def codec(msg: Message = msg, model: type[Message] = model) -> Any:
            return decode(encode(msg), model)

        def floor(data: dict[str, Any] = data) -> Any:
            return msgpack.unpackb(msgpack.packb(data, use_bin_type=True), raw=False)

        def enc(msg: Message = msg) -> Any:
            return encode(msg)

        def dec(payload: bytes = payload, model: type[Message] = model) -> Any:
            return decode(payload, model)

        fns = {"codec": codec, "raw": floor, "encode": enc, "decode": dec}
        for fn in fns.values():
            for _ in range(warmup):
                fn()
        reps: dict[str, list[list[float]]] = {k: [] for k in fns}
        for _ in range(repeat):
            gc.collect()
            s: dict[str, list[float]] = {k: [] for k in fns}
            for _ in range(n):
                for k, fn in fns.items():  # interleaved
                    s[k].append(_batch_mean_us(fn, batch))
            for k in fns:
                reps[k].append(s[k])
        pooled = {k: [x for r in reps[k] for x in r] for k in fns}
        st = {k: stats(v) for k, v in pooled.items()}
        case = {
            "name": model.SCHEMA_NAME,
            "bytes": len(payload),
            "raw_bytes": len(raw),
            "unit": "us",
            **st["codec"],
            "msgs_per_s": 1e6 / st["codec"]["p50"],
            "raw": {**st["raw"], "msgs_per_s": 1e6 / st["raw"]["p50"]},
            "encode": st["encode"],
            "decode": st["decode"],
            **ratio_summary(reps["codec"], reps["raw"]),
        }
        cases.append(case)
    return {
        "baseline": "raw msgpack packb+unpackb of model_dump(mode='json')",
        "params": {"n": n, "repeat": repeat, "warmup": warmup, "batch": batch},
        "missing_examples": missing,
        "cases": cases,
    }


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["message", "bytes", "codec p50 µs", "p99", "max", "codec msg/s",
               "encode p50", "decode p50", "raw p50 µs", "raw msg/s", "×raw [range]"]
    rows = []
    for c in doc["cases"]:
        lo, hi = c["ratio_p50_range"]
        rows.append([
            c["name"], str(c["bytes"]), c["p50"], c["p99"], c["max"], f"{c['msgs_per_s']:.0f}",
            c["encode"]["p50"], c["decode"]["p50"], c["raw"]["p50"],
            f"{c['raw']['msgs_per_s']:.0f}", f"{c['ratio_p50']:.1f} [{lo:.1f}–{hi:.1f}]",
        ])
    return headers, rows
