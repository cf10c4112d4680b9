"""The PX4 tier's spare: the next test's PX4, started while the test before it runs.

PX4 refuses to arm for 12-50 s while its estimator converges (36-38 s in CI). A never-flown
instance started ahead (own namespace, own run directory) is just as fresh and saves that
wait. The tier's tests run one after another, so the order is known at collection: each test
declares the PX4 it needs with ``@pytest.mark.px4_settings(speed_factor=..., params=...)``
(none: the defaults), and the spare is started with the settings of the test that comes next.
The first PX4 test's spare is started ``AHEAD_ITEMS`` tests before it (whatever those are).
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.px4.sitl import Px4Sitl

MARKER = "px4_settings"
# The first PX4 test's spare starts this many tests ahead of it: in CI the three-host flight
# (~60 s) and the five zenoh-config checks (~1 s each) come before the tier,
# and a spare needs ~40 s to be ready to arm (it waits if it is early).
AHEAD_ITEMS = 6
TAKE_TIMEOUT_S = 90.0  # a spare's start (heartbeat) is bounded by Px4Sitl itself


@dataclass(frozen=True)
class Px4Settings:
    """What makes two PX4 instances interchangeable for a test."""

    params: tuple[tuple[str, str | int | float], ...] = ()
    speed_factor: float | None = None

    @classmethod
    def of(cls, item: pytest.Item) -> Px4Settings:
        marker = item.get_closest_marker(MARKER)
        if marker is None:
            return cls()
        unknown = set(marker.kwargs) - {"params", "speed_factor"}
        if marker.args or unknown:
            raise pytest.UsageError(
                f"{item.nodeid}: {MARKER} takes params= and speed_factor= only, "
                f"got args {marker.args} and {sorted(unknown)}"
            )
        params: Mapping[str, str | int | float] = marker.kwargs.get("params") or {}
        speed = marker.kwargs.get("speed_factor")
        return cls(tuple(sorted(params.items())), None if speed is None else float(speed))

    def make(self, work_dir: Path) -> Px4Sitl:
        return Px4Sitl(work_dir, params=dict(self.params), speed_factor=self.speed_factor,
                       ns=f"sfpx4-{uuid.uuid4().hex[:8]}")


class SparePx4:
    """At most one PX4 started ahead, for the next PX4 test in run order."""

    def __init__(self) -> None:
        self.plan: list[tuple[str, Px4Settings]] = []  # (nodeid, settings), run order
        self.first_index = -1  # the first PX4 test's index among all selected items
        self._index_of: dict[str, int] = {}  # every selected item's index in run order
        self._px4: Px4Sitl | None = None
        self._for: str | None = None  # the nodeid the running spare was started for
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def set_plan(self, items: list[pytest.Item]) -> None:
        """Called at collection with every selected item, in run order."""
        self.plan = [(i.nodeid, Px4Settings.of(i)) for i in items
                     if i.get_closest_marker("px4") is not None]
        self._index_of = {item.nodeid: k for k, item in enumerate(items)}
        self.first_index = self._index_of[self.plan[0][0]] if self.plan else -1

    def before(self, item: pytest.Item, work_dir_factory: pytest.TempPathFactory) -> None:
        """Every test's setup: start the first PX4 test's spare ``AHEAD_ITEMS`` tests early."""
        if self.first_index < 0 or self._thread is not None:
            return
        index = self._index_of.get(item.nodeid, -1)
        if index >= 0 and self.first_index - AHEAD_ITEMS <= index < self.first_index:
            self._start(0, work_dir_factory)

    def take(self, nodeid: str, settings: Px4Settings) -> Px4Sitl | None:
        """The spare if it was started for this test and started fine (the caller's now)."""
        if self._thread is None:
            return None
        self._thread.join(TAKE_TIMEOUT_S)
        px4, error, alive, meant_for = self._px4, self._error, self._thread.is_alive(), self._for
        self._px4 = self._thread = self._for = None
        usable = (px4 is not None and error is None and not alive and px4.alive()
                  and meant_for == nodeid and Px4Settings(
                      tuple(sorted(px4.params.items())), px4.speed_factor) == settings)
        if not usable:
            if px4 is not None:
                px4.stop()
            return None
        return px4

    def after_take(self, nodeid: str, work_dir_factory: pytest.TempPathFactory) -> None:
        """Start the spare for the PX4 test after ``nodeid``."""
        ids = [n for n, _ in self.plan]
        if nodeid in ids:
            self._start(ids.index(nodeid) + 1, work_dir_factory)

    def _start(self, plan_index: int, work_dir_factory: pytest.TempPathFactory) -> None:
        if self._thread is not None or plan_index >= len(self.plan):
            return
        nodeid, settings = self.plan[plan_index]
        px4 = settings.make(work_dir_factory.mktemp("spare-px4"))
        self._px4, self._for, self._error = px4, nodeid, None

        def run() -> None:
            try:
                px4.start()
            except BaseException as exc:  # the test that takes it starts its own
                self._error = exc

        self._thread = threading.Thread(target=run, name="spare-px4", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._thread.join(TAKE_TIMEOUT_S)
        if self._px4 is not None:
            self._px4.stop()
        self._px4 = self._thread = self._for = None


SPARE = SparePx4()
