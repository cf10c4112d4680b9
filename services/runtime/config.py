"""Typed, validated service configuration: TOML file plus environment overrides.

Precedence (last wins): model defaults < TOML file < environment < explicit overrides (CLI).
Environment variables are ``SAFEFOLLOW__<FIELD>__<SUBFIELD>=value``; the value is parsed as
JSON when it parses (numbers, lists, booleans), else taken as a string. For example
``SAFEFOLLOW__RUNTIME__ZENOH__CONNECT='["tcp/10.0.0.1:7461"]'``.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from schemas.keys import DEFAULT_PREFIX, Keys, check_chunk

# zenoh's own default 7447 was found taken on these machines (docs/architecture.md, "Zenoh
# in practice").
DEFAULT_ZENOH_PORT = 7461
ENV_PREFIX = "SAFEFOLLOW__"

C = TypeVar("C", bound=BaseModel)


class ConfigError(ValueError):
    """A config file, environment override or CLI value that cannot be used; quotes the value."""


class FrozenModel(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ZenohSettings(FrozenModel):
    """How a service joins the zenoh network (see docs/deploy.md for topologies)."""

    # Client of the router by default. Peers meet by gossip and talk over direct links, and
    # zenoh (1.10) never rebuilds a direct link that closed (a 1 s lease expiring on a loaded
    # machine, a blocked put timing out) while both keep their router links, nor relays between
    # them: two services stayed cut apart for good (CI's fuzz gate; real PX4 at load 10, the
    # filter starved of telemetry). A client redials its router and is routed through it.
    mode: Literal["peer", "client", "router"] = "client"
    listen: tuple[str, ...] = Field(
        default=(),
        description="endpoints to listen on (clients listen on none; a peer: loopback, port 0)",
    )
    connect: tuple[str, ...] = Field(
        default=(f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}",),
        description="the router (a client's only link); a peer meets the others there",
    )
    multicast_scouting: bool = Field(
        default=False, description="off: it floods every interface and is blocked on many hosts"
    )
    lease_ms: int = Field(
        default=1000,
        ge=200,
        le=60000,
        description="transport lease: a frozen peer's links and tokens drop after this (ms)",
    )
    keep_alive: int = Field(default=4, ge=1, le=20, description="keep-alives per lease")
    extra: dict[str, Any] = Field(
        default_factory=dict,
        description="raw zenoh config paths -> JSON values, for TLS, auth, ACL (docs/deploy.md)",
    )

    @field_validator("listen", "connect")
    @classmethod
    def _endpoints_look_like_locators(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for ep in value:
            proto, sep, rest = ep.partition("/")
            if (
                not sep
                or not rest
                or proto not in {"tcp", "udp", "tls", "quic", "ws", "unixsock-stream"}
            ):
                raise ValueError(
                    f"endpoint {ep!r} is not '<proto>/<address>' (e.g. tcp/127.0.0.1:7461)"
                )
        return value


class RuntimeSettings(FrozenModel):
    """Settings every service takes (zenoh, prefix, identity, status, logging)."""

    prefix: str = DEFAULT_PREFIX
    instance: str = Field(default="", description="instance name; default <service>-<pid>")
    status_period_s: float = Field(default=1.0, gt=0.0, le=60.0)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    log_format: Literal["json", "text"] = "text"
    zenoh: ZenohSettings = ZenohSettings()
    command_key_file: Path | None = Field(
        default=None,
        description="HMAC key for the command path (safefollow keys init); the filter signs "
        "cmd/safe with it and the bridge refuses anything unsigned",
    )

    @field_validator("prefix")
    @classmethod
    def _prefix_valid(cls, value: str) -> str:
        Keys(value)  # raises with the bad value quoted
        return value

    @field_validator("instance")
    @classmethod
    def _instance_valid(cls, value: str) -> str:
        if value:
            check_chunk(value, "instance")
        return value

    def keys(self) -> Keys:
        return Keys(self.prefix)


def _parse_env_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except ValueError:
        return raw


def _set_path(tree: dict[str, Any], path: list[str], value: Any) -> None:
    node = tree
    for part in path[:-1]:
        child = node.get(part)
        if not isinstance(child, dict):
            child = {}
            node[part] = child
        node = child
    node[path[-1]] = value


def env_overrides(env: Mapping[str, str]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for name, raw in env.items():
        # Empty means unset (what compose's ``${VAR:-}`` gives for a variable nobody set).
        if name.startswith(ENV_PREFIX) and len(name) > len(ENV_PREFIX) and raw != "":
            path = [p.lower() for p in name[len(ENV_PREFIX) :].split("__")]
            if any(not p for p in path):
                raise ConfigError(f"environment variable {name!r}: empty path element")
            _set_path(tree, path, _parse_env_value(raw))
    return tree


def deep_merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read: {exc}") from None


def format_validation_error(exc: ValidationError, origin: str) -> str:
    parts = []
    for err in exc.errors(include_url=False)[:5]:
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        value = err.get("input")
        shown = repr(value) if not isinstance(value, dict) else "{...}"
        parts.append(f"{loc} = {shown[:80]}: {err['msg']}")
    return f"invalid configuration ({origin}): " + "; ".join(parts)


def load_config(
    model: type[C],
    path: Path | str | None = None,
    *,
    section: str | None = None,
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Any] | None = None,
    defaults: Mapping[str, Any] | None = None,
) -> C:
    """Build ``model`` from defaults, a TOML file (optionally one ``[section]``), env, overrides.

    ``defaults`` (a nested dict) sits under the file: a service whose defaults differ from the
    shared models' (the router listens, in router mode) passes them here, not as overrides.
    """
    data: dict[str, Any] = {}
    origin = "defaults"
    if path is not None and str(path) != "":  # "" (compose ``${CONFIG:-}``): no file
        data = read_toml(Path(path))
        origin = str(path)
        if section is not None:
            sect = data.get(section, {})
            if not isinstance(sect, dict):
                raise ConfigError(f"config file {origin!r}: [{section}] is not a table")
            # Shared [runtime] table applies to every service; the section can refine it.
            shared = data.get("runtime")
            data = dict(sect)
            if isinstance(shared, dict):
                data["runtime"] = deep_merge(shared, data.get("runtime", {}))
    if defaults:
        data = deep_merge(dict(defaults), data)
    data = deep_merge(data, env_overrides(os.environ if env is None else env))
    if overrides:
        data = deep_merge(data, overrides)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, origin)) from None
