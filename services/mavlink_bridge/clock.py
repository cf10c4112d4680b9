"""Pure model of the autopilot's clock: ``time_boot_ms`` to Unix time, offset *and* rate.

PX4's boot clock is not wall time: SIH's lock-step loop ran 1.3-1.9 % slow on a loaded machine,
so a model with a fixed offset let telemetry stamps age by 12-19 ms every second until the
safety filter judged the follower's state stale and braked. Here each sample gives one
``offset = received_unix - boot`` (true offset + link latency, latency >= 0). The model keeps,
per ``bucket_s`` of boot time, the sample with the smallest offset (the one that waited least),
over the last ``window_s``; the rate is the Theil-Sen slope of those minima (the median of
pairwise slopes: one delayed bucket cannot tilt it) and the offset is the lower envelope of the
minima at that slope. A stamp is never later than its arrival.

Reported, never silent: the fitted skew, samples that arrive later than ``late_after_s`` after
their mapped stamp, a rate outside ``max_skew`` (then clamped), PX4 reboots (``time_boot_ms``
going back) and jumps (the offset leaving the model by more than ``jump_s``), which restart it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field


class ClockConfig(BaseModel):
    """How the boot clock is mapped; each bound with the reason it exists."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    window_s: float = Field(
        30.0, ge=2.0, le=600.0, description="fit over this much of the autopilot's recent clock"
    )
    bucket_s: float = Field(
        0.5, gt=0.0, le=10.0, description="one lower-envelope point per this much boot time"
    )
    min_span_s: float = Field(
        3.0, gt=0.0, le=600.0, description="fit a rate only over at least this much boot time"
    )
    max_skew: float = Field(
        0.1, gt=0.0, le=0.5, description="|rate - 1| beyond this is a broken clock (clamped)"
    )
    late_after_s: float = Field(
        0.25, gt=0.0, le=10.0, description="a sample this much older than its arrival is late"
    )
    reboot_back_s: float = Field(
        1.0, gt=0.0, le=60.0, description="time_boot going back this much is a reboot"
    )
    jump_s: float = Field(
        2.0, gt=0.0, le=3600.0, description="an offset this far off the model restarts it"
    )


@dataclass
class _Point:
    boot_s: float
    offset_s: float  # relative to the model's reference offset


class BootClock:
    """``to_unix(time_boot_ms, received_unix_s)`` with offset and rate tracked; see module doc."""

    def __init__(self, config: ClockConfig | None = None) -> None:
        self.config = config or ClockConfig()
        self.counters: dict[str, int] = {
            "clock.reboots": 0,
            "clock.jumps": 0,
            "clock.late_samples": 0,
            "clock.rate_out_of_bounds": 0,
            "clock.samples": 0,
        }
        self._reset()

    def _reset(self) -> None:
        self._ref_s: float | None = None  # reference offset, for numerical conditioning
        self._buckets: dict[int, _Point] = {}
        self._last_boot_s = -math.inf
        self._skew = 0.0
        self._floor_s = 0.0  # offset (relative to _ref_s) of the envelope at boot 0
        self._fitted_key: int | None = None

    # ---- reporting ----------------------------------------------------------------------------

    @property
    def skew(self) -> float:
        """d(offset)/d(boot): +0.019 when the autopilot's clock runs 1.9 % slow."""
        return self._skew

    @property
    def rate(self) -> float:
        """Wall seconds per autopilot second."""
        return 1.0 + self._skew

    def status(self) -> dict[str, int]:
        return {**self.counters, "clock.skew_ppm": round(self._skew * 1e6)}

    # ---- the model ------------------------------------------------------------------------------

    def to_unix(self, time_boot_ms: int, received_unix_s: float) -> float:
        c = self.config
        boot_s = time_boot_ms / 1000.0
        if boot_s + c.reboot_back_s < self._last_boot_s:  # the autopilot rebooted
            self.counters["clock.reboots"] += 1
            self._reset()
        self._last_boot_s = max(self._last_boot_s, boot_s)
        self.counters["clock.samples"] += 1
        if self._ref_s is None:
            self._ref_s = received_unix_s - boot_s
        offset = received_unix_s - boot_s - self._ref_s
        if self._buckets and abs(offset - self._model(boot_s)) > c.jump_s:
            # The boot clock jumped forward, or the wall clock was stepped: a new clock.
            self.counters["clock.jumps"] += 1
            self._reset()
            self._last_boot_s = boot_s
            self._ref_s = received_unix_s - boot_s
            offset = 0.0
        key = math.floor(boot_s / c.bucket_s)
        point = self._buckets.get(key)
        if point is None or offset < point.offset_s:
            self._buckets[key] = _Point(boot_s, offset)
            if point is None:
                oldest = key - math.ceil(c.window_s / c.bucket_s)
                for k in [k for k in self._buckets if k < oldest]:
                    del self._buckets[k]
            self._fit(key)
        stamp = boot_s + self._ref_s + self._model(boot_s)
        if received_unix_s - stamp > c.late_after_s:
            self.counters["clock.late_samples"] += 1
        return min(stamp, received_unix_s)

    def _model(self, boot_s: float) -> float:
        return self._floor_s + self._skew * boot_s

    def _fit(self, key: int) -> None:
        c = self.config
        points = sorted(self._buckets.values(), key=lambda p: p.boot_s)
        # Refit the slope once per bucket (the newest bucket's minimum still moves).
        if self._fitted_key != key:
            self._fitted_key = key
            skew = 0.0
            if points[-1].boot_s - points[0].boot_s >= c.min_span_s:
                slopes = [
                    (b.offset_s - a.offset_s) / (b.boot_s - a.boot_s)
                    for i, a in enumerate(points)
                    for b in points[i + 1 :]
                    if b.boot_s - a.boot_s >= c.min_span_s / 2
                ]
                if slopes:
                    slopes.sort()
                    skew = slopes[len(slopes) // 2]
            if abs(skew) > c.max_skew:
                self.counters["clock.rate_out_of_bounds"] += 1
                skew = math.copysign(c.max_skew, skew)
            self._skew = skew
        self._floor_s = min(p.offset_s - self._skew * p.boot_s for p in points)
