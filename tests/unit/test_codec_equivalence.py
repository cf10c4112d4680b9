"""The fast codec (schemas/codec.py) accepts and rejects exactly what the plain one did.

The reference below is the codec as it was before it was made fast: ``model_dump(mode="json")``
+ ``msgpack.packb`` of the envelope to encode, ``msgpack.unpackb`` (lists) + envelope checks +
``model_validate`` to decode; and the covariance check as the plain loop. Over more than
10 000 random and mutated payloads (seeded: the same cases every run) the fast decode must give
the same verdict (accept, or the same ``PayloadErrorKind``) and an equal message, and the fast
encode the same bytes.
"""

from __future__ import annotations

import math
import random
from typing import Any

import msgpack
import pytest
from pydantic import ValidationError

from schemas import ALL_MESSAGES, Message, PayloadError, PayloadErrorKind, decode, encode
from schemas.models import _symmetric_psd_diag
from services.bench.codec import examples_for_all

MAX_PAYLOAD_BYTES = 64 * 1024
_BY_SCHEMA_ID = {m.schema_id(): m for m in ALL_MESSAGES}


# ----------------------------------------------------------------------- the reference


def reference_encode(message: Message) -> bytes:
    data = message.model_dump(mode="json")
    return msgpack.packb({"schema": message.schema_id(), "data": data}, use_bin_type=True)


def reference_decode(payload: Any, expected: type[Message]) -> Message | PayloadErrorKind:
    """The old decode's verdict: the message, or the kind of error it raised."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        return PayloadErrorKind.NOT_MSGPACK
    if len(payload) > MAX_PAYLOAD_BYTES:
        return PayloadErrorKind.TOO_LARGE
    try:
        obj = msgpack.unpackb(
            bytes(payload), raw=False, strict_map_key=True, max_str_len=MAX_PAYLOAD_BYTES,
            max_bin_len=MAX_PAYLOAD_BYTES, max_array_len=4096, max_map_len=4096, max_ext_len=0,
        )
    except Exception:
        return PayloadErrorKind.NOT_MSGPACK
    if (
        not isinstance(obj, dict)
        or not isinstance(obj.get("schema"), str)
        or not isinstance(obj.get("data"), dict)
        or len(obj) != 2
    ):
        return PayloadErrorKind.NOT_ENVELOPE
    if obj["schema"] != expected.schema_id():
        same_name = obj["schema"].partition("/v")[0] == expected.schema_id().partition("/v")[0]
        return PayloadErrorKind.WRONG_VERSION if same_name else PayloadErrorKind.WRONG_SCHEMA
    try:
        return expected.model_validate(obj["data"])
    except ValidationError:
        return PayloadErrorKind.INVALID
    except Exception:
        return PayloadErrorKind.INVALID


def reference_symmetric_psd_diag(values: tuple[float, ...]) -> tuple[float, ...]:
    """The covariance check as the plain loop it was."""
    n = math.isqrt(len(values))
    for i in range(n):
        if values[i * n + i] < 0.0:
            raise ValueError(f"covariance diagonal element {i} is negative: {values[i * n + i]}")
        for j in range(i + 1, n):
            a, b = values[i * n + j], values[j * n + i]
            if abs(a - b) > 1e-9 * max(1.0, abs(a), abs(b)):
                raise ValueError(f"covariance not symmetric at ({i},{j}): {a} != {b}")
    return values


def fast_decode(payload: Any, expected: type[Message]) -> Message | PayloadErrorKind:
    try:
        return decode(payload, expected)
    except PayloadError as exc:
        return exc.kind


# ----------------------------------------------------------------------- payload generation

_FLOATS = (0.0, -0.0, 1.0, -1.0, 1e-300, 1e7, -1e7, 1e7 + 1.0, -1e7 - 1.0, 1e10, 1e10 + 1.0,
           1e12, 1e12 * 1.0000001, -1e12 * 1.0000001, 1e300, math.nan, math.inf, -math.inf,
           2.0**63, 4.5e9, 1_760_000_000.25)
_ODD = (None, True, False, 0, 1, -1, 2**63, 2**63 - 1, -(2**63), "1.5", "nan", "x", "",
        "a" * 65, "follower", "bad name!", b"\x00\x01", [], {}, [1.0], {"a": 1}, [[1.0]],
        "mocap", "land", "paper", "filtered", "ok", "in_air", 1.5, "OFFBOARD")


def _random_float(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.3:
        return rng.choice(_FLOATS)
    if r < 0.6:
        return rng.uniform(-10.0, 10.0)
    return rng.choice((-1.0, 1.0)) * 10.0 ** rng.uniform(-12, 14)


def _mutate_value(value: Any, rng: random.Random, depth: int = 0) -> Any:
    """A value near ``value``: same shape with one element changed, another type, or odd."""
    r = rng.random()
    if isinstance(value, bool) or value is None or r < 0.15:
        return rng.choice(_ODD) if rng.random() < 0.7 else _random_float(rng)
    if isinstance(value, float | int):
        if r < 0.7:
            return _random_float(rng)
        return rng.choice((int(value) if math.isfinite(value) else 0, str(value), [value]))
    if isinstance(value, str):
        return rng.choice((value + "x", value[:-1], value.upper(), value + " ", "", "x" * 70,
                           value + "/v2", rng.choice(_ODD)))
    if isinstance(value, list | tuple):
        seq = list(value)
        if not seq or r < 0.2:
            return rng.choice(([*seq, 1.0], seq[:-1], [], tuple(seq), "x"))
        i = rng.randrange(len(seq))
        if depth < 3:
            seq[i] = _mutate_value(seq[i], rng, depth + 1)
        if rng.random() < 0.3 and len(seq) > 1:  # break symmetry or the diagonal
            j = rng.randrange(len(seq))
            seq[j] = seq[i]
        return seq
    if isinstance(value, dict):
        return _mutate_data(value, rng, depth + 1)
    return rng.choice(_ODD)


def _mutate_data(data: dict[str, Any], rng: random.Random, depth: int = 0) -> dict[str, Any]:
    out = dict(data)
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        r = rng.random()
        if r < 0.1 and out:
            del out[rng.choice(list(out))]
        elif r < 0.2:
            out[rng.choice(("extra", "stamp", "seq", "unknown_field"))] = rng.choice(_ODD)
        elif out and depth < 4:
            k = rng.choice(list(out))
            out[k] = _mutate_value(out[k], rng, depth)
    return out


def _symmetric(n: int, rng: random.Random) -> list[float]:
    m = [[0.0] * n for _ in range(n)]
    for i in range(n):
        m[i][i] = abs(_random_float(rng)) if rng.random() < 0.9 else -rng.random()
        for j in range(i + 1, n):
            m[i][j] = m[j][i] = _random_float(rng) if rng.random() < 0.5 else 0.0
    return [v for row in m for v in row]


def _valid_variant(data: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    """The example's data with its numbers redrawn (mostly still valid)."""
    out = dict(data)
    for k, v in out.items():
        if isinstance(v, float) and rng.random() < 0.7:
            out[k] = abs(_random_float(rng)) if k.endswith(("stamp", "_s")) else rng.uniform(-50, 50)
        elif isinstance(v, list) and v and all(isinstance(x, float) for x in v):
            n = math.isqrt(len(v))
            if n * n == len(v) and n > 1:
                out[k] = _symmetric(n, rng)
                if rng.random() < 0.2:  # a rounding-level asymmetry the loop tolerates
                    i, j = rng.randrange(n), rng.randrange(n)
                    out[k][i * n + j] *= 1.0 + rng.choice((1e-12, 1e-10, 1e-8, 1e-6))
            else:
                out[k] = [rng.uniform(-50, 50) for _ in v]
    return out


def _mangle_bytes(payload: bytes, rng: random.Random) -> bytes:
    r = rng.random()
    b = bytearray(payload)
    if r < 0.3 and b:
        b[rng.randrange(len(b))] = rng.randrange(256)
    elif r < 0.5:
        b = b[: rng.randrange(len(b) + 1)]
    elif r < 0.65:
        b += rng.choice((b"\x00", b"\xc0", bytes(payload[:5])))
    elif r < 0.8 and len(b) > 2:
        i = rng.randrange(len(b) - 1)
        del b[i]
    else:
        b = bytearray(rng.randbytes(rng.randrange(1, 64)))
    return bytes(b)


def _envelope(schema: Any, data: Any, rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.05:
        env: Any = {"data": data, "schema": schema}  # keys in the other order
    elif r < 0.1:
        env = {"schema": schema, "data": data, "x": 1}
    elif r < 0.13:
        env = [schema, data]
    elif r < 0.16:
        env = {"schema": schema}
    else:
        env = {"schema": schema, "data": data}
    try:
        return msgpack.packb(env, use_bin_type=True)
    except (TypeError, ValueError, OverflowError):
        return msgpack.packb({"schema": schema, "data": {}}, use_bin_type=True)


def payloads(n: int, seed: int) -> list[tuple[bytes | Any, type[Message]]]:
    rng = random.Random(seed)
    examples, missing = examples_for_all()
    assert not missing, missing
    bases = [(m, reference_encode(msg), msgpack.unpackb(reference_encode(msg))["data"])
             for m, msg in examples.items()]
    out: list[tuple[bytes | Any, type[Message]]] = []
    while len(out) < n:
        model, payload, data = rng.choice(bases)
        expected = model if rng.random() < 0.9 else rng.choice(ALL_MESSAGES)
        schema: Any = model.schema_id()
        r = rng.random()
        if r < 0.02:
            schema = rng.choice((schema.replace("/v1", "/v2"), "safefollow.Nope/v1", 3, None))
        kind = rng.random()
        if kind < 0.1:
            out.append((payload, expected))  # the example itself
        elif kind < 0.35:
            out.append((_envelope(schema, _valid_variant(data, rng), rng), expected))
        elif kind < 0.8:
            base = _valid_variant(data, rng) if rng.random() < 0.5 else data
            out.append((_envelope(schema, _mutate_data(base, rng), rng), expected))
        elif kind < 0.95:
            out.append((_mangle_bytes(payload, rng), expected))
        else:
            out.append((rng.choice((bytearray(payload), memoryview(payload), "str", 5, None,
                                    b"", b"\x80", b"\x00" * (MAX_PAYLOAD_BYTES + 1))), expected))
    return out


# ----------------------------------------------------------------------- the tests


@pytest.mark.parametrize("seed", [0, 1])
def test_that_the_fast_decode_gives_the_same_verdict_as_the_reference(seed: int) -> None:
    cases = payloads(6000, seed)
    verdicts = {"accepted": 0, "rejected": 0}
    for payload, expected in cases:
        want = reference_decode(payload, expected)
        got = fast_decode(payload, expected)
        if isinstance(want, PayloadErrorKind):
            assert got == want, (payload, expected, want, got)
            verdicts["rejected"] += 1
        else:
            assert isinstance(got, expected), (payload, expected, want, got)
            assert got == want and got.model_dump() == want.model_dump()
            # and the fast encode writes what the reference wrote
            assert encode(got) == reference_encode(want)
            verdicts["accepted"] += 1
    # both verdicts must be well represented, or the test proves little
    assert verdicts["accepted"] > 600 and verdicts["rejected"] > 2000, verdicts


def test_that_the_fast_encode_writes_the_reference_bytes_for_every_example() -> None:
    examples, _ = examples_for_all()
    for model, msg in examples.items():
        assert encode(msg) == reference_encode(msg), model.__name__
        assert decode(encode(msg), model) == msg


def test_that_the_fast_covariance_check_agrees_with_the_loop() -> None:
    rng = random.Random(7)
    outcomes = {"ok": 0, "bad": 0}
    for k in range(12000):
        n = 3 if k % 2 else 6
        values = _symmetric(n, rng)
        r = rng.random()
        if r < 0.3:  # an asymmetry from rounding level to gross
            i, j = rng.randrange(n), rng.randrange(n)
            values[i * n + j] = values[i * n + j] * (1.0 + rng.choice((1e-12, 1e-9, 1e-6, 1.0)))
        elif r < 0.4:
            values[rng.randrange(n * n)] = _random_float(rng)
        vals = tuple(values)
        try:
            want: tuple[float, ...] | str = reference_symmetric_psd_diag(vals)
        except ValueError as exc:
            want = str(exc)
        try:
            got: tuple[float, ...] | str = _symmetric_psd_diag(vals)
        except ValueError as exc:
            got = str(exc)
        assert got == want, (vals, want, got)
        outcomes["ok" if isinstance(want, tuple) else "bad"] += 1
    assert outcomes["ok"] > 2000 and outcomes["bad"] > 2000, outcomes
