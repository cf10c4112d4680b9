"""The report of one run, for a person: a verdict in the first line, the figures grouped and
rounded with their units (the paper's beside ours where it has one), the plots (the paper's
figures plus the filter's status over time, with faults and source switches marked), the
configuration, and how to open the recording in Foxglove. No raw JSON: ``metrics.json`` is
there for programs.

Everything here is pure except ``make_plots`` / ``write_html`` writing their files.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

# The paper: Panja, Hoagg, Baidya, "Control Barrier Function Based UAV Safety Controller in
# Autonomous Airborne Tracking and Following Systems", Section VI (d = 3 m).
# Table I: mean inter-vehicle distance (m) per α, straight-line forward.
PAPER_TABLE_I_MEAN_DISTANCE_M: dict[float, float] = {
    0.5: 2.52, 0.8: 2.71, 1.0: 3.01, 1.3: 2.83, 1.5: 3.30, 1.8: 3.12, 2.0: 3.15,
}
# Table II, per localisation source: (average latency ms, average response time s,
# mean inter-vehicle distance m).
PAPER_TABLE_II: dict[str, tuple[float, float, float]] = {
    "mocap": (5.0, 0.0156, 2.84),
    "gps": (100.0, 0.109, 2.97),
    "uips": (15.0, 0.031, 2.79),
}
SOURCE_NAMES = {"mocap": "motion capture", "gps": "GPS", "uips": "ultrasound (UIPS)"}
# Resample the follower's velocity at this rate before differencing: the truth stream's jitter
# would otherwise dominate the acceleration.
ACCEL_RATE_HZ = 10.0
FOXGLOVE_LAYOUT = "deploy/foxglove/safefollow-layout.json"
# This run's metrics, kept by the report for the next run in the same folder to compare with.
LAST_METRICS = "report-last-metrics.json"


class EventKind(StrEnum):
    FAULT = "fault"
    SOURCE = "source"


@dataclass(frozen=True)
class Event:
    """A moment marked on the plots; times in seconds from the start of scoring."""

    kind: EventKind
    t_s: float
    label: str
    t_end_s: float | None = None


@dataclass
class RunSeries:
    """Time series of one run, NED frame; plots show north/east and altitude (= −down)."""

    t_follower_s: np.ndarray
    p_follower_ned_m: np.ndarray
    v_follower_ned_mps: np.ndarray
    t_target_s: np.ndarray
    p_target_ned_m: np.ndarray
    v_target_ned_mps: np.ndarray
    t_distance_s: np.ndarray
    distance_m: np.ndarray
    t_cmd_s: np.ndarray | None = None
    cmd_active: np.ndarray | None = None  # 1 where the filter changed the command
    cmd_status: Sequence[str] | None = None  # FilterStatus value per command
    cmd_h_m: np.ndarray | None = None  # the barrier value the filter reported
    events: list[Event] = field(default_factory=list)
    t0_unix: float | None = None  # Unix time of t = 0 (start of scoring)


# --- events ----------------------------------------------------------------------------------


def fault_events(faults: Iterable[Mapping[str, Any]] | None, t0_unix: float) -> list[Event]:
    out = []
    for f in faults or []:
        start = f.get("started_unix")
        if start is None:
            continue
        end = f.get("ended_unix")
        out.append(Event(EventKind.FAULT, start - t0_unix, str(f.get("spec", "fault")),
                         None if end is None or end <= start else end - t0_unix))
    return out


def source_switch_events(samples: Iterable[tuple[float, str]], t0_unix: float) -> list[Event]:
    """One event where the source in ``(stamp, source)`` (in stamp order) changes."""
    out: list[Event] = []
    last: str | None = None
    for stamp, source in sorted(samples):
        if last is not None and source != last:
            out.append(Event(EventKind.SOURCE, stamp - t0_unix, f"{last} → {source}"))
        last = source
    return out


# --- numbers ---------------------------------------------------------------------------------


def fmt(value: Any, digits: int = 2) -> str:
    """A cell: floats rounded, None/NaN as an en dash, booleans as yes/no."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}".replace(",", "\u2009")
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        return f"{value:.{digits}f}"
    return str(value)


@dataclass(frozen=True)
class Verdict:
    kept: bool | None  # None: nothing was scored
    headline: str
    closest_m: float | None = None
    closest_t_s: float | None = None


@dataclass(frozen=True)
class Closest:
    """The closest approach over the whole recording (take-off and landing too), time from
    the start of scoring; from the view's ``/view/filter`` rows (λ from the truth)."""

    distance_m: float
    t_s: float
    scored_end_s: float | None = None

    @property
    def outside_scoring(self) -> bool:
        return self.t_s < 0.0 or (self.scored_end_s is not None and self.t_s > self.scored_end_s)


def whole_run_closest(recording: Path, series: RunSeries | None) -> Closest | None:
    if series is None or series.t0_unix is None or not recording.is_file():
        return None
    from mcap.reader import make_reader

    best: tuple[float, float] | None = None
    with recording.open("rb") as fh:
        for _schema, _channel, msg in make_reader(fh).iter_messages(topics=["/view/filter"]):
            row = json.loads(msg.data)
            d = row.get("distance_m")
            if d is not None and (best is None or d < best[0]):
                best = (float(d), float(row["stamp"]))
    if best is None:
        return None
    end = float(series.t_distance_s[-1]) if series.t_distance_s.size else None
    return Closest(best[0], best[1] - series.t0_unix, end)


def worst_moment(series: RunSeries | None) -> tuple[float | None, float | None]:
    """(closest distance m, its time s) from the distance series."""
    if series is None or series.distance_m.size == 0:
        return None, None
    k = int(np.nanargmin(series.distance_m))
    return float(series.distance_m[k]), float(series.t_distance_s[k])


def verdict(metrics: Mapping[str, Any], series: RunSeries | None,
            whole: Closest | None = None) -> Verdict:
    d_min = metrics.get("config", {}).get("d_min_m")
    closest, t_closest = worst_moment(series)
    if closest is None:
        closest = metrics.get("min_distance")
    inside_s = metrics.get("violation_time_s")
    if d_min is None or closest is None or inside_s is None:
        error = (metrics.get("run") or {}).get("error")
        return Verdict(None, "NO VERDICT: nothing was scored" + (f" ({error})" if error else ""))
    at = f" at t = {t_closest:.1f} s" if t_closest is not None else ""
    kept = inside_s <= 0.0 and closest >= d_min
    if kept and whole is not None and whole.outside_scoring and whole.distance_m < d_min:
        # Scoring covers the follow; a person asks about the whole flight.
        when = "before scoring began" if whole.t_s < 0 else (
            f"after scoring ended at {whole.scored_end_s:.1f} s")
        return Verdict(False, (
            f"BROKE d_min = {d_min:g} m outside the scored window: {whole.distance_m:.2f} m at "
            f"t = {whole.t_s:.1f} s ({when}); while following never inside, closest "
            f"{closest:.2f} m{at}"), whole.distance_m, whole.t_s)
    if kept:
        headline = (f"KEPT d_min = {d_min:g} m: never inside; closest {closest:.2f} m{at} "
                    f"({closest - d_min:.2f} m to spare)")
    else:
        headline = (f"BROKE d_min = {d_min:g} m: inside for {inside_s:.2f} s; closest "
                    f"{closest:.2f} m{at} ({d_min - closest:.2f} m inside)")
    return Verdict(kept, headline, closest, t_closest)


def follower_acceleration(series: RunSeries | None) -> tuple[float | None, float | None]:
    """(peak, RMS) of the follower's true acceleration (m/s²), at ACCEL_RATE_HZ."""
    if series is None or series.t_follower_s.size < 4:
        return None, None
    t = series.t_follower_s
    grid = np.arange(t[0], t[-1], 1.0 / ACCEL_RATE_HZ)
    if grid.size < 3:
        return None, None
    v = np.stack([np.interp(grid, t, series.v_follower_ned_mps[:, k]) for k in range(3)], axis=1)
    a = np.linalg.norm(np.diff(v, axis=0), axis=1) * ACCEL_RATE_HZ
    return float(a.max()), float(np.sqrt(np.mean(a**2)))
