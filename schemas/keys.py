"""Every zenoh key expression, built from one configurable prefix.

No other file spells a key by hand: services, tools and tests call :class:`Keys`, or better
:class:`schemas.topics.Topics`, which binds each key to the one model that travels on it
(the key/model table is there, and in docs/architecture.md). Liveliness tokens
(``<p>/alive/<service>/<instance>``) carry no payload, so they have no topic.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "safefollow"
WILDCARD = "*"

_CHUNK = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_PREFIX = re.compile(r"^[A-Za-z0-9_\-]{1,64}(/[A-Za-z0-9_\-]{1,64}){0,7}$")
# Names that would collide with the fixed second-level chunks of the key space.
RESERVED_VEHICLE_NAMES = frozenset({"config", "alive", "fault"})


class InvalidKeyError(ValueError):
    """A name that cannot be one chunk of a key expression."""


def check_chunk(value: str, what: str, *, allow_wildcard: bool = False) -> str:
    if allow_wildcard and value == WILDCARD:
        return value
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise InvalidKeyError(
            f"{what} {value!r} is not a valid key chunk (1-64 of letters, digits, '_' or '-')"
        )
    return value


def _vehicle(value: str, *, allow_wildcard: bool = False) -> str:
    check_chunk(value, "vehicle", allow_wildcard=allow_wildcard)
    if value in RESERVED_VEHICLE_NAMES:
        raise InvalidKeyError(f"vehicle name {value!r} is reserved")
    return value


@dataclass(frozen=True)
class Keys:
    """Key-expression builder for one deployment prefix (default ``safefollow``)."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if not isinstance(self.prefix, str) or not _PREFIX.match(self.prefix):
            raise InvalidKeyError(
                f"prefix {self.prefix!r} must be 1-8 '/'-separated chunks of letters, digits, _ -"
            )

    def truth(self, vehicle: str) -> str:
        return f"{self.prefix}/{_vehicle(vehicle, allow_wildcard=True)}/truth"

    def pose(self, vehicle: str, source: str) -> str:
        v = _vehicle(vehicle, allow_wildcard=True)
        return f"{self.prefix}/{v}/pose/{check_chunk(source, 'source', allow_wildcard=True)}"

    def track(self, follower: str, target: str) -> str:
        f = _vehicle(follower, allow_wildcard=True)
        return f"{self.prefix}/{f}/track/{_vehicle(target, allow_wildcard=True)}"

    def cmd_desired(self, follower: str) -> str:
        return f"{self.prefix}/{_vehicle(follower, allow_wildcard=True)}/cmd/desired"

    def cmd_takeoff(self, follower: str) -> str:
        return f"{self.prefix}/{_vehicle(follower, allow_wildcard=True)}/cmd/takeoff"

    def cmd_safe(self, follower: str) -> str:
        return f"{self.prefix}/{_vehicle(follower, allow_wildcard=True)}/cmd/safe"

    def telemetry(self, follower: str) -> str:
        return f"{self.prefix}/{_vehicle(follower, allow_wildcard=True)}/telemetry"

    def origin(self, follower: str) -> str:
        return f"{self.prefix}/{_vehicle(follower, allow_wildcard=True)}/origin"

    def autopilot_params(self, follower: str) -> str:
        return f"{self.prefix}/{_vehicle(follower, allow_wildcard=True)}/autopilot/params"

    def status(self, follower: str, service: str) -> str:
        f = _vehicle(follower, allow_wildcard=True)
        return f"{self.prefix}/{f}/status/{check_chunk(service, 'service', allow_wildcard=True)}"

    def operator(self, follower: str) -> str:
        return f"{self.prefix}/{_vehicle(follower, allow_wildcard=True)}/operator"

    def config_localisation(self, follower: str) -> str:
        return f"{self.prefix}/config/{_vehicle(follower, allow_wildcard=True)}/localisation"

    def alive(self, service: str, instance: str) -> str:
        s = check_chunk(service, "service", allow_wildcard=True)
        return f"{self.prefix}/alive/{s}/{check_chunk(instance, 'instance', allow_wildcard=True)}"

    def fault(self, service: str) -> str:
        return f"{self.prefix}/fault/{check_chunk(service, 'service', allow_wildcard=True)}"

    def everything(self) -> str:
        """All keys under the prefix (recorders)."""
        return f"{self.prefix}/**"

    def parse_alive(self, key: str) -> tuple[str, str]:
        """(service, instance) of a liveliness key built by :meth:`alive`."""
        parts = str(key).split("/")
        head = self.prefix.split("/")
        if parts[: len(head)] != head or len(parts) != len(head) + 3 or parts[len(head)] != "alive":
            raise InvalidKeyError(f"{key!r} is not a liveliness key under {self.prefix!r}")
        return parts[-2], parts[-1]
