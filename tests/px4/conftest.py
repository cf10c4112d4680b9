"""The PX4 tier: real PX4 v1.15.4 SITL (SIH) from ``$SAFEFOLLOW_PX4_SITL``.

Never a silent skip: if any selected test is marked ``px4`` and the variable is unset (or
PX4 cannot run here), the whole test command fails with the reason. Deselect the tier
explicitly with ``-m "not px4"`` to run without PX4. ``.ci/run`` sets the variable.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.px4.sitl import ENV_VAR, Px4Sitl, Px4UnavailableError, sitl_dir
from tests.px4.spare import SPARE, Px4Settings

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


def pytest_collection_finish(session: pytest.Session) -> None:
    SPARE.set_plan(session)  # the final selection and order, --lf/--ff/--nf included


def pytest_sessionfinish(session: pytest.Session) -> None:
    SPARE.stop()


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not PX4_ROWS:
        return
    tr = terminalreporter
    tr.section("PX4 tier figures (real PX4 v1.15.4 SITL)")
    cols = ("case", "hb_s", "arm_s", "age_s", "flying_s", "min_m", "mean_m", "e2e_p50_ms",
            "vz_std", "jump_p99", "skew_ppm", "stale", "landed", "wall_s", "extra")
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
def px4_factory(
    request: pytest.FixtureRequest, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Callable[[], Px4Sitl]]:
    """``make()``: a fresh, never-flown PX4 in its own namespace, with the settings of the
    test's ``px4_settings`` marker: the spare started during the previous test when it has
    them (waiting for it to finish starting), else one started now.

    Each PX4 is torn down at the end of the test, whatever happened.
    """
    started: list[Px4Sitl] = []
    settings = Px4Settings.of(request.node)

    def make() -> Px4Sitl:
        px4 = SPARE.take(settings)
        if px4 is None:
            px4 = settings.make(tmp_path / f"px4-{len(started)}")
            started.append(px4)
            px4.start()
        else:
            started.append(px4)
        SPARE.after_take(request.node.nodeid, tmp_path_factory)
        px4.taken_unix = time.time()
        return px4

    try:
        yield make
    finally:
        for px4 in started:
            px4.stop()
