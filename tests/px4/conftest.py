"""The PX4 tier: real PX4 v1.15.4 SITL (SIH) from ``$SAFEFOLLOW_PX4_SITL``.

Never a silent skip: if any selected test is marked ``px4`` and the variable is unset (or
PX4 cannot run here), the whole test command fails with the reason. Deselect the tier
explicitly with ``-m "not px4"`` to run without PX4. ``.ci/run`` sets the variable.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.px4.sitl import ENV_VAR, Px4Sitl, Px4UnavailableError, sitl_dir

PX4_ROWS: list[dict[str, Any]] = []


@pytest.hookimpl(trylast=True)  # after -m/-k deselection: only what will really run
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    selected = [i for i in items if i.get_closest_marker("px4") is not None]
    if not selected:
        return
    try:
        sitl_dir()
    except Px4UnavailableError as exc:
        raise pytest.UsageError(
            "\n" + "!" * 78 + f"\n!!! THE PX4 TIER DID NOT RUN: {exc}.\n"
            f"!!! {len(selected)} tests in tests/px4 need real PX4 SITL: set {ENV_VAR} to the "
            "px4-sitl folder\n!!! (start.sh, bin/px4), or deselect them explicitly with "
            "-m \"not px4\".\n" + "!" * 78
        ) from None


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not PX4_ROWS:
        return
    tr = terminalreporter
    tr.section("PX4 tier figures (real PX4 v1.15.4 SITL)")
    cols = ("case", "hb_s", "arm_s", "flying_s", "min_m", "mean_m", "e2e_p50_ms", "stale",
            "landed", "wall_s", "extra")
    tr.write_line(" ".join(f"{c:>10}" if i else f"{c:<24}" for i, c in enumerate(cols)))
    for r in PX4_ROWS:
        cells = []
        for i, c in enumerate(cols):
            v = r.get(c)
            text = f"{v:.2f}" if isinstance(v, float) else str(v)
            cells.append(f"{text:>10}" if i else f"{text:<24}")
        tr.write_line(" ".join(cells))


@pytest.fixture
def px4_rows() -> list[dict[str, Any]]:
    return PX4_ROWS


@pytest.fixture
def px4_factory(tmp_path: Path) -> Iterator[Any]:
    """``make(params=..., speed_factor=...)`` starts a fresh PX4 in its own namespace.

    Each started PX4 is torn down at the end of the test, whatever happened.
    """
    started: list[Px4Sitl] = []

    def make(params: dict[str, Any] | None = None, speed_factor: float | None = None) -> Px4Sitl:
        px4 = Px4Sitl(tmp_path / f"px4-{len(started)}", params=params or {},
                      speed_factor=speed_factor, ns=f"sfpx4-{uuid.uuid4().hex[:8]}")
        started.append(px4)
        px4.start()
        return px4

    try:
        yield make
    finally:
        for px4 in started:
            px4.stop()
