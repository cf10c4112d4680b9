"""Shared service runtime: config, zenoh session, liveliness, status, logging, shutdown."""

from services.runtime.channels import Inbox, Mailbox, TypedPublisher
from services.runtime.config import (
    DEFAULT_ZENOH_PORT,
    ConfigError,
    RuntimeSettings,
    ZenohSettings,
    load_config,
)
from services.runtime.service import ServiceRuntime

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
