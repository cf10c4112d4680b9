"""MessagePack codec that validates on decode.

Wire form: a msgpack map ``{"schema": "safefollow.<Name>/v<N>", "data": {...fields...}}``.
The same schema id travels in the zenoh encoding (``application/msgpack;<schema id>``) so a
consumer can reject a sample before unpacking it, and the payload stays self-describing when
it is recorded (MCAP) or moved over another transport.

Every way a payload can be bad raises exactly one type, :class:`PayloadError`, with a
machine-readable :class:`PayloadErrorKind`; nothing else escapes :func:`decode`.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from schemas.models import ALL_MESSAGES, Message

M = TypeVar("M", bound=Message)

ENCODING_PREFIX = "application/msgpack"
# A message of ours is a few hundred bytes; anything far larger is garbage or an attack.
MAX_PAYLOAD_BYTES = 64 * 1024

_BY_SCHEMA_ID: dict[str, type[Message]] = {m.schema_id(): m for m in ALL_MESSAGES}
_BY_NAME: dict[str, type[Message]] = {m.SCHEMA_NAME: m for m in ALL_MESSAGES}


class PayloadErrorKind(StrEnum):
    TOO_LARGE = "too_large"
    NOT_MSGPACK = "not_msgpack"
    NOT_ENVELOPE = "not_envelope"  # msgpack, but not {"schema": str, "data": map}
    WRONG_SCHEMA = "wrong_schema"
    WRONG_VERSION = "wrong_version"
    INVALID = "invalid"  # missing field, NaN/inf, wrong shape, out of range, unknown field


class PayloadError(ValueError):
    """The one error a bad payload raises."""

    def __init__(self, kind: PayloadErrorKind, detail: str) -> None:
        super().__init__(f"{kind.value}: {detail}")
        self.kind = kind
        self.detail = detail


def encoding_for(model: type[Message]) -> str:
    """Zenoh encoding carrying the schema id: ``application/msgpack;safefollow.X/v1``."""
    return f"{ENCODING_PREFIX};{model.schema_id()}"


def encode(message: Message) -> bytes:
    data = message.model_dump(mode="json")
    return msgpack.packb({"schema": message.schema_id(), "data": data}, use_bin_type=True)


def _unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise PayloadError(PayloadErrorKind.NOT_MSGPACK, f"payload is {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise PayloadError(
            PayloadErrorKind.TOO_LARGE, f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}"
        )
    try:
        obj = msgpack.unpackb(
            bytes(payload),
            raw=False,
            strict_map_key=True,
            # Bound nested containers so a tiny hostile payload cannot allocate much.
            max_str_len=MAX_PAYLOAD_BYTES,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_array_len=4096,
            max_map_len=4096,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises many types (ExtraData, ValueError, ...)
        raise PayloadError(PayloadErrorKind.NOT_MSGPACK, f"{type(exc).__name__}: {exc}") from None
    if (
        not isinstance(obj, dict)
        or not isinstance(obj.get("schema"), str)
        or not isinstance(obj.get("data"), dict)
        or len(obj) != 2
    ):
        raise PayloadError(
            PayloadErrorKind.NOT_ENVELOPE, "expected a map {'schema': str, 'data': map}"
        )
    return obj


def _schema_error(expected: type[Message], got: str) -> PayloadError:
    if got.partition("/v")[0] == expected.schema_id().partition("/v")[0]:
        return PayloadError(
            PayloadErrorKind.WRONG_VERSION,
            f"got {got!r}, this build reads {expected.schema_id()!r}",
        )
    return PayloadError(
        PayloadErrorKind.WRONG_SCHEMA, f"got {got[:80]!r}, expected {expected.schema_id()!r}"
    )


def _validate(model: type[M], data: dict[str, Any]) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors(include_url=False)[:3]
        summary = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in first
        )
        raise PayloadError(
            PayloadErrorKind.INVALID,
            f"{model.SCHEMA_NAME}: {exc.error_count()} error(s): {summary}",
        ) from None
    except Exception as exc:  # a validator bug must still surface as the typed error
        raise PayloadError(PayloadErrorKind.INVALID, f"{type(exc).__name__}: {exc}") from None


def decode(
    payload: bytes | bytearray | memoryview, expected: type[M], *, encoding: str | None = None
) -> M:
    """Decode and validate one payload as ``expected``; raise :class:`PayloadError` otherwise.

    ``encoding`` is the zenoh sample's encoding string, checked first when given.
    """
    if encoding is not None:
        mime, _, schema = str(encoding).partition(";")
        if mime != ENCODING_PREFIX:
            raise PayloadError(PayloadErrorKind.WRONG_SCHEMA, f"encoding {str(encoding)[:80]!r}")
        if schema and schema != expected.schema_id():
            raise _schema_error(expected, schema)
    obj = _unpack(payload)
    if obj["schema"] != expected.schema_id():
        raise _schema_error(expected, obj["schema"])
    return _validate(expected, obj["data"])


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known schema (recorders, tools)."""
    obj = _unpack(payload)
    model = _BY_SCHEMA_ID.get(obj["schema"])
    if model is None:
        name = obj["schema"].removeprefix("safefollow.").partition("/v")[0]
        if name in _BY_NAME:
            raise _schema_error(_BY_NAME[name], obj["schema"])
        raise PayloadError(PayloadErrorKind.WRONG_SCHEMA, f"unknown schema {obj['schema'][:80]!r}")
    return _validate(model, obj["data"])
