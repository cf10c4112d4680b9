"""Shared service runtime: config, zenoh session, liveliness, status, logging, shutdown."""

from services.runtime.config import (
    DEFAULT_ZENOH_PORT,
    ConfigError,
    RuntimeSettings,
    ZenohSettings,
    load_config,
)
from services.runtime.service import Inbox, Mailbox, ServiceRuntime, TypedPublisher

__all__ = [
    "DEFAULT_ZENOH_PORT",
    "ConfigError",
    "Inbox",
    "Mailbox",
    "RuntimeSettings",
    "ServiceRuntime",
    "TypedPublisher",
    "ZenohSettings",
    "load_config",
]
