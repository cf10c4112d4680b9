"""Shared fixtures: a zenoh rendezvous router on a free loopback port, and a test session."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import zenoh

from tests.support import free_port, zenoh_config


@pytest.fixture
def zenoh_endpoint() -> Iterator[str]:
    """A zenoh router in this process on a fresh loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(listen=[endpoint], mode="router"))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def zsession(zenoh_endpoint: str) -> Iterator[zenoh.Session]:
    """A peer session of the test itself, connected to the rendezvous router."""
    session = zenoh.open(zenoh_config(connect=[zenoh_endpoint]))
    try:
        yield session
    finally:
        session.close()
