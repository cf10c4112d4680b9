"""Shared fixtures (a zenoh rendezvous router on a free loopback port, and a test session) and
the test tiers: every test gets exactly one tier marker, by its folder unless it names one."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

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


TIER_BY_FOLDER = {
    "unit": "fast",
    "integration": "integration",
    "e2e": "e2e",
    "faults": "faults",
    "px4": "px4",
    "multihost": "multihost",
    "containers": "containers",
}
TIERS = frozenset(TIER_BY_FOLDER.values()) | {"montecarlo"}
TESTS_DIR = Path(__file__).resolve().parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        named = {m.name for m in item.iter_markers()} & TIERS
        if len(named) > 1:
            raise pytest.UsageError(f"{item.nodeid}: in more than one tier: {sorted(named)}")
        if named:
            continue
        folder = Path(item.fspath).resolve().relative_to(TESTS_DIR).parts[0]
        tier = TIER_BY_FOLDER.get(folder)
        if tier is None:
            raise pytest.UsageError(f"{item.nodeid}: no tier for folder tests/{folder}/")
        item.add_marker(getattr(pytest.mark, tier))
