"""The PX4 tier: real PX4 v1.15.4 SITL (SIH) from ``$SAFEFOLLOW_PX4_SITL``.

Never a silent skip: if any selected test is marked ``px4`` and the variable is unset (or
PX4 cannot run here), the whole test command fails with the reason. Deselect the tier
explicitly with ``-m "not px4"`` to run without PX4. ``.ci/run`` sets the variable.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.px4.sitl import ENV_VAR, Px4Sitl, Px4UnavailableError, sitl_dir

PX4_ROWS: list[dict[str, Any]] = []


class SparePx4:
    """One PX4 with default parameters started ahead for the next test.

    PX4 refuses to arm for 12-50 s while its estimator converges; a never-flown instance
    started while the previous test flies is just as fresh (own namespace, own run
    directory) and saves that wait. Each started spare is used once or stopped.
    """

    def __init__(self) -> None:
        self.remaining = 0  # px4 tests not started yet (set at collection)
        self._px4: Px4Sitl | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def start(self, work_dir: Any) -> None:
        if self._thread is not None or self.remaining <= 0:
            return
        px4 = Px4Sitl(work_dir, ns=f"sfpx4-{uuid.uuid4().hex[:8]}")
        self._px4, self._error = px4, None

        def run() -> None:
            try:
                px4.start()
            except BaseException as exc:  # reported to the test that takes it
                self._error = exc

        self._thread = threading.Thread(target=run, name="spare-px4", daemon=True)
        self._thread.start()

    def take(self) -> Px4Sitl | None:
        """The spare if it started fine (it is the caller's now); None otherwise."""
        if self._thread is None:
            return None
        self._thread.join(90.0)
        px4, error, alive = self._px4, self._error, self._thread.is_alive()
        self._px4 = self._thread = None
        if px4 is None or error is not None or alive or not px4.alive():
            if px4 is not None:
                px4.stop()
            return None
        return px4

    def stop(self) -> None:
        if self._thread is not None:
            self._thread.join(90.0)
        if self._px4 is not None:
            self._px4.stop()
        self._px4 = self._thread = None


SPARE = SparePx4()


@pytest.hookimpl(trylast=True)  # after -m/-k deselection: only what will really run
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    selected = [i for i in items if i.get_closest_marker("px4") is not None]
    SPARE.remaining = len(selected)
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
def px4_factory(tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """``make(params=..., speed_factor=...)``: a fresh, never-flown PX4 in its own namespace
    (the spare started during the previous test when it has default settings).

    Each PX4 is torn down at the end of the test, whatever happened.
    """
    started: list[Px4Sitl] = []

    def make(params: dict[str, Any] | None = None, speed_factor: float | None = None) -> Px4Sitl:
        SPARE.remaining -= 1
        px4 = SPARE.take() if not params and speed_factor is None else None
        if px4 is None:
            px4 = Px4Sitl(tmp_path / f"px4-{len(started)}", params=params or {},
                          speed_factor=speed_factor, ns=f"sfpx4-{uuid.uuid4().hex[:8]}")
            started.append(px4)
            px4.start()
        else:
            started.append(px4)
        SPARE.start(tmp_path_factory.mktemp("spare-px4"))
        px4.taken_unix = time.time()
        return px4

    try:
        yield make
    finally:
        for px4 in started:
            px4.stop()
