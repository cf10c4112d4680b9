"""The PX4 tier's spare: the next test's PX4, started while the test before it runs.

PX4 refuses to arm for 12-50 s while its estimator converges (36-38 s in CI). A never-flown
instance started ahead (own namespace, own run directory) is just as fresh and saves that
wait. The tier's tests run one after another, so their order is known once collection is
done: each test declares the PX4 it needs with
``@pytest.mark.px4_settings(speed_factor=..., params=...)`` (none: the defaults), and when a
test takes its PX4 the spare is started with the settings of the PX4 test that comes next.
The tier's first test starts its own (a spare then would run beside another tier's test).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.px4.sitl import Px4Sitl

MARKER = "px4_settings"
# Px4Sitl.start is bounded by its own timeouts (the heartbeat's 60 s and the commands around
# it); a spare still starting after this is given up.
TAKE_TIMEOUT_S = 150.0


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
        return Px4Sitl(work_dir, params=dict(self.params), speed_factor=self.speed_factor)


@dataclass
class _Starting:
    """One spare, started on construction, and what its start thread found (each spare its
    own: a start that outlives its wait cannot mark the next spare as failed)."""

    settings: Px4Settings
    px4: Px4Sitl
    error: BaseException | None = None
    thread: threading.Thread = field(init=False)

    def __post_init__(self) -> None:
        self.thread = threading.Thread(target=self._run, name="spare-px4", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.px4.start()
        except BaseException as exc:  # the test that wanted it starts its own
            self.error = exc


class SparePx4:
    """At most one PX4 started ahead, for the next PX4 test in run order."""

    def __init__(self) -> None:
        self.plan: list[tuple[str, Px4Settings]] = []  # (nodeid, settings), run order
        self._spare: _Starting | None = None

    def set_plan(self, session: pytest.Session) -> None:
        """Called once collection is final (after -m, -k, --lf and every other reordering).
        No plan in a pytest-xdist worker: it runs only some of the tests, in no known order."""
        if hasattr(session.config, "workerinput"):
            self.plan = []
            return
        self.plan = [(i.nodeid, Px4Settings.of(i)) for i in session.items
                     if i.get_closest_marker("px4") is not None]

    def take(self, settings: Px4Settings) -> Px4Sitl | None:
        """The spare if it has these settings and started fine (the caller's now); a spare
        with other settings stays for the test it was started for."""
        spare = self._spare
        if spare is None or spare.settings != settings:
            return None
        self._spare = None
        spare.thread.join(TAKE_TIMEOUT_S)
        if spare.error is None and not spare.thread.is_alive() and spare.px4.alive():
            return spare.px4
        spare.px4.stop()
        return None

    def after_take(self, nodeid: str, work_dir_factory: pytest.TempPathFactory) -> None:
        """Start the spare for the PX4 test after ``nodeid`` (if none is running)."""
        ids = [n for n, _ in self.plan]
        if self._spare is not None or nodeid not in ids:
            return
        following = ids.index(nodeid) + 1
        if following >= len(self.plan):
            return
        settings = self.plan[following][1]
        self._spare = _Starting(settings, settings.make(work_dir_factory.mktemp("spare-px4")))

    def stop(self) -> None:
        spare, self._spare = self._spare, None
        if spare is None:
            return
        spare.thread.join(TAKE_TIMEOUT_S)
        spare.px4.stop()


SPARE = SparePx4()
