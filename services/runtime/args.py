"""One shared helper for the flags every service takes (config file, zenoh, identity)."""

from __future__ import annotations

import argparse
from typing import Any


class _Parser(argparse.ArgumentParser):
    """argparse that ends a bad command line with one clear line (exit 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def service_parser(prog: str, description: str) -> argparse.ArgumentParser:
    parser = _Parser(prog=prog, description=description)
    add_runtime_arguments(parser)
    return parser


def add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("runtime")
    g.add_argument("--config", metavar="TOML", help="config file (TOML)")
    g.add_argument("--prefix", help="key-expression prefix (default safefollow)")
    g.add_argument("--instance", help="instance name (default <service>-<pid>)")
    g.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint to connect to"
    )
    g.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="zenoh endpoint to listen on"
    )
    g.add_argument("--zenoh-mode", choices=["peer", "client", "router"])
    g.add_argument("--lease-ms", type=int, help="zenoh transport lease (ms)")
    g.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    g.add_argument("--log-format", choices=["json", "text"])


def runtime_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ``runtime`` sub-tree of a service config set by the command line."""
    runtime: dict[str, Any] = {}
    zenoh: dict[str, Any] = {}
    for attr, key in (
        ("prefix", "prefix"),
        ("instance", "instance"),
        ("log_level", "log_level"),
        ("log_format", "log_format"),
    ):
        if getattr(args, attr, None) is not None:
            runtime[key] = getattr(args, attr)
    if getattr(args, "connect", None):
        zenoh["connect"] = list(args.connect)
    if getattr(args, "listen", None):
        zenoh["listen"] = list(args.listen)
    if getattr(args, "zenoh_mode", None):
        zenoh["mode"] = args.zenoh_mode
    if getattr(args, "lease_ms", None) is not None:
        zenoh["lease_ms"] = args.lease_ms
    if zenoh:
        runtime["zenoh"] = zenoh
    return {"runtime": runtime} if runtime else {}
