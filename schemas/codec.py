"""MessagePack codec that validates on decode.

Wire form: a msgpack map ``{"schema": "safefollow.<Name>/v<N>", "data": {...fields...}}``.
The same schema id travels in the zenoh encoding (``application/msgpack;<schema id>``) so a
consumer can reject a sample before unpacking it, and the payload stays self-describing when
it is recorded (MCAP) or moved over another transport.

Every way a payload can be bad raises exactly one type, :class:`PayloadError`, with a
machine-readable :class:`PayloadErrorKind`; nothing else escapes :func:`decode`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from enum import Enum, StrEnum
from typing import Any, TypeVar

import msgpack
from pydantic import BaseModel, ValidationError

from schemas.models import ALL_MESSAGES, Message

M = TypeVar("M", bound=Message)

ENCODING_PREFIX = "application/msgpack"
# A message of ours is a few hundred bytes; anything far larger is garbage or an attack.
MAX_PAYLOAD_BYTES = 64 * 1024

_BY_SCHEMA_ID: dict[str, type[Message]] = {m.schema_id(): m for m in ALL_MESSAGES}
_BY_NAME: dict[str, type[Message]] = {m.SCHEMA_NAME: m for m in ALL_MESSAGES}
# Looked up once per type, not formatted per message.
_SCHEMA_ID_OF: dict[type[Message], str] = {m: m.schema_id() for m in ALL_MESSAGES}
_VALIDATE: dict[type[Message], Callable[[Any], Message]] = {
    m: m.__pydantic_validator__.validate_python for m in ALL_MESSAGES
}


def _envelope_prefix(schema_id: str) -> bytes:
    """The packed envelope up to its data map: a 2-entry map, "schema": id, "data" key.

    ``prefix + packb(data)`` is byte for byte ``packb({"schema": id, "data": data})``.
    """
    return b"\x82" + msgpack.packb("schema") + msgpack.packb(schema_id) + msgpack.packb("data")


_PACKERS = threading.local()
_ENVELOPE_PREFIX: dict[type[Message], bytes] = {
    m: _envelope_prefix(s) for m, s in _SCHEMA_ID_OF.items()
}
# decode's fast path: (envelope prefix, its length, validator) in one lookup.
_FAST: dict[type[Message], tuple[bytes, int, Callable[[Any], Message]]] = {
    m: (p, len(p), _VALIDATE[m]) for m, p in _ENVELOPE_PREFIX.items()
}
_unpackb = msgpack.unpackb  # a global, not a module attribute, on the hot path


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


def _pack_default(obj: Any) -> Any:
    """What msgpack cannot pack by itself: a nested model (as its fields), an enum's value."""
    if isinstance(obj, BaseModel):
        return obj.__dict__
    if isinstance(obj, Enum):
        return obj.value
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(message: Message) -> bytes:
    """Pack a (constructed, hence validated) message.

    The model's own ``__dict__`` is packed directly: msgpack writes tuples as arrays and StrEnum
    members as their strings, which is byte for byte what ``model_dump(mode="json")`` gave
    (tests/unit/test_codec_equivalence.py checks it) without pydantic's serializer pass.
    """
    prefix = _ENVELOPE_PREFIX.get(type(message))
    if prefix is None:  # a subclass or a model outside ALL_MESSAGES
        prefix = _envelope_prefix(message.schema_id())
    try:  # a plain attribute load: cheaper than getattr(..., None)
        pack = _PACKERS.pack
    except AttributeError:  # one Packer per thread: a Packer is not thread-safe
        pack = _PACKERS.pack = msgpack.Packer(use_bin_type=True, default=_pack_default).pack
    return prefix + pack(message.__dict__)  # type: ignore[no-any-return]


_MAX_ARRAY_LEN = 4096
_MAX_MAP_LEN = 4096


def _unpackb_limited(payload: bytes) -> Any:
    """msgpack.unpackb with the limits (the fast path in :func:`decode` inlines this call)."""
    return msgpack.unpackb(
        payload,
        raw=False,
        strict_map_key=True,
        use_list=False,  # arrays as tuples: every array field is a tuple (and is faster)
        # Bound nested containers so a tiny hostile payload cannot allocate much.
        max_str_len=MAX_PAYLOAD_BYTES,
        max_bin_len=MAX_PAYLOAD_BYTES,
        max_array_len=_MAX_ARRAY_LEN,
        max_map_len=_MAX_MAP_LEN,
        max_ext_len=0,
    )


def _not_msgpack(exc: Exception) -> PayloadError:
    # msgpack raises many types (ExtraData, ValueError, ...)
    return PayloadError(PayloadErrorKind.NOT_MSGPACK, f"{type(exc).__name__}: {exc}")


def _unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    if type(payload) is not bytes:  # bytes is the common case: no copy, no isinstance chain
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise PayloadError(PayloadErrorKind.NOT_MSGPACK, f"payload is {type(payload).__name__}")
        payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise PayloadError(
            PayloadErrorKind.TOO_LARGE, f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}"
        )
    try:
        obj = _unpackb_limited(payload)
    except Exception as exc:
        raise _not_msgpack(exc) from None
    if (
        type(obj) is not dict
        or len(obj) != 2
        or type(obj.get("schema")) is not str
        or type(obj.get("data")) is not dict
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


def _invalid(model: type[Message], exc: ValidationError) -> PayloadError:
    first = exc.errors(include_url=False)[:3]
    summary = "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in first
    )
    return PayloadError(
        PayloadErrorKind.INVALID, f"{model.SCHEMA_NAME}: {exc.error_count()} error(s): {summary}"
    )


def _validate(model: type[M], data: dict[str, Any]) -> M:
    try:
        # The model's compiled pydantic-core validator, called directly: model_validate is the
        # same call behind a Python wrapper that costs ~10 % of a small message's decode.
        validate = _VALIDATE.get(model)
        if validate is None:
            return model.model_validate(data)
        return validate(data)  # type: ignore[return-value]
    except ValidationError as exc:
        raise _invalid(model, exc) from None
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
        if schema and schema != (_SCHEMA_ID_OF.get(expected) or expected.schema_id()):
            raise _schema_error(expected, schema)
    fast = _FAST.get(expected)
    if fast is not None and type(payload) is bytes:
        prefix, n, validate = fast
        # The envelope is exactly {"schema": <expected id>, "data": ...}: unpack only the data
        # (same limits, same errors); any other envelope takes the general path below.
        size = len(payload)
        if size <= MAX_PAYLOAD_BYTES and payload[:n] == prefix:
            try:
                if size <= _MAX_ARRAY_LEN:
                    # msgpack's default limits are the buffer's length (maps: half), here
                    # tighter than ours and only cutting what could not fit anyway: the same
                    # verdicts as _unpackb_limited without its keyword-argument cost.
                    data = _unpackb(payload[n:], use_list=False, max_ext_len=0)
                else:
                    data = _unpackb_limited(payload[n:])
            except Exception as exc:
                raise _not_msgpack(exc) from None
            if type(data) is not dict:
                raise PayloadError(
                    PayloadErrorKind.NOT_ENVELOPE, "expected a map {'schema': str, 'data': map}"
                )
            try:
                return validate(data)  # type: ignore[return-value]
            except ValidationError as exc:
                raise _invalid(expected, exc) from None
            except Exception as exc:  # a validator bug must still surface as the typed error
                raise PayloadError(
                    PayloadErrorKind.INVALID, f"{type(exc).__name__}: {exc}"
                ) from None
    obj = _unpack(payload)
    schema_id = _SCHEMA_ID_OF.get(expected) or expected.schema_id()
    if obj["schema"] != schema_id:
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
