"""The report of one run, for a person: a verdict in the first line, the figures grouped and
rounded with their units (the paper's beside ours where it has one), the plots (the paper's
figures plus the filter's status over time, with faults and source switches marked), the
configuration, and how to open the recording in Foxglove. No raw JSON: ``metrics.json`` is
there for programs.

Everything here is pure except ``make_plots`` / ``write_html`` writing their files.
"""

from __future__ import annotations

import html
import json
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no screen on companion computers and CI

import matplotlib.pyplot as plt
import numpy as np

from schemas.models import FilterStatus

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


@dataclass(frozen=True)
class Row:
    quantity: str
    ours: str
    paper: str = ""
    unit: str = ""
    note: str = ""


def _pct(v: Any) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{100.0 * v:.1f}"


def _paper_mean_distance(cfg: Mapping[str, Any]) -> tuple[str, str]:
    source, alpha, scenario = cfg.get("source"), cfg.get("alpha_per_s"), cfg.get("scenario")
    cells, notes = [], []
    table_i = PAPER_TABLE_I_MEAN_DISTANCE_M
    if scenario == "forward" and alpha is not None and float(alpha) in table_i:
        cells.append(f"{PAPER_TABLE_I_MEAN_DISTANCE_M[float(alpha)]:.2f}")
        notes.append(f"Table I: forward, α = {alpha:g}")
    if source in PAPER_TABLE_II:
        cells.append(f"{PAPER_TABLE_II[source][2]:.2f}")
        notes.append(f"Table II: {SOURCE_NAMES.get(source, source)}")
    return " / ".join(cells), "; ".join(notes)


def figure_groups(metrics: Mapping[str, Any], series: RunSeries | None,
                  whole: Closest | None = None) -> dict[str, list[Row]]:
    """The report's table: group → rows, every value rounded and with its unit."""
    cfg = metrics.get("config", {})
    cmds = metrics.get("commands", {})
    lat = metrics.get("e2e_latency_ms", {}) or {}
    qp = metrics.get("qp_solve_us", {}) or {}
    run = metrics.get("run", {}) or {}
    source = cfg.get("source")
    paper2 = PAPER_TABLE_II.get(source or "")
    closest, t_closest = worst_moment(series)
    checked, broken = cmds.get("barrier_rows_checked"), cmds.get("barrier_row_violations")
    groups: dict[str, list[Row]] = {}
    groups["Safety"] = [
        Row("Closest distance λ_min", fmt(metrics.get("min_distance")), "", "m",
            f"at t = {t_closest:.1f} s" if t_closest is not None and closest is not None else ""),
        Row("Time inside d_min", fmt(metrics.get("violation_time_s")), "", "s",
            "the paper reports no collision in its scenarios"),
        Row("Deepest inside d_min", fmt(metrics.get("max_penetration_m")), "", "m"),
        Row("Closest over the whole recording", fmt(whole.distance_m if whole else None), "",
            "m", f"at t = {whole.t_s:.1f} s (take-off and landing included)" if whole else
            "from /view/filter in the recording"),
        Row("Barrier row broken (checked from the recording)",
            f"{fmt(broken)} of {fmt(checked)}", "", "commands",
            "n·u ≤ bound, recomputed from the recorded track and state"),
        Row("Worst row excess", fmt(cmds.get("worst_row_violation_mps"), 3), "", "m/s",
            "≤ 0: the row held"),
        *([b] if (b := target_bounds_row(metrics)) is not None else []),
        Row("Commands forwarded on stale inputs", fmt(cmds.get("forwarded_with_stale_inputs")),
            "", "commands"),
        Row("Stale commands blocked by the bridge", fmt(cmds.get("stale_blocked_at_bridge")),
            "", "commands"),
    ]
    paper_mean, paper_note = _paper_mean_distance(cfg)
    groups["Closeness"] = [
        Row("Mean distance λ_mean", fmt(metrics.get("mean_distance")), paper_mean, "m",
            paper_note),
        Row("Scored flight", fmt(metrics.get("scored_duration_s"), 1), "", "s",
            "while the target flies its trajectory, and a settling time after"),
    ]
    peak_a, rms_a = follower_acceleration(series)
    by_status = cmds.get("by_status") or {}
    groups["Smoothness"] = [
        Row("Filter active", _pct(metrics.get("filter_active_fraction")), "", "% of commands",
            "the filter changed u_des"),
        Row("Commands by filter status",
            ", ".join(f"{k.replace('_', ' ')} {fmt(v)}" for k, v in sorted(by_status.items()))
            or "–", "", ""),
        Row("Follower acceleration, peak / RMS", f"{fmt(peak_a)} / {fmt(rms_a)}", "", "m/s²",
            f"true velocity resampled at {ACCEL_RATE_HZ:g} Hz"),
        Row("Largest gap between safe commands", fmt(cmds.get("safe_command_max_gap_ms"), 0),
            "", "ms", "the bridge drops a command older than its validity"),
        Row("Largest gap between setpoints to the autopilot",
            fmt(cmds.get("setpoint_max_gap_ms"), 0), "", "ms", "PX4 needs > 2 Hz"),
    ]
    groups["Latency"] = [
        Row("Response time (position true → command sent), median",
            fmt(metrics.get("response_time_s"), 3),
            f"{paper2[1]:.3f}" if paper2 else "", "s",
            f"Table II: {SOURCE_NAMES.get(source, source)}" if paper2 else ""),
        Row("Same, p50 / p99 / max",
            f"{fmt(lat.get('p50'), 0)} / {fmt(lat.get('p99'), 0)} / {fmt(lat.get('max'), 0)}",
            "", "ms", "measured by the bridge"),
        Row("Localisation latency of the source (model)", "–",
            f"{paper2[0]:.0f}" if paper2 else "", "ms",
            "the paper's average for this source; ours is inside the response time"),
    ]
    groups["Solver"] = [
        Row("QP solve time p50 / p99", f"{fmt(qp.get('p50'), 0)} / {fmt(qp.get('p99'), 0)}",
            "", "µs", "piqp, ticks that ran the solver"),
        Row("Safe commands published", fmt(cmds.get("published")), "", "commands"),
    ]
    fault_rows = []
    for f in metrics.get("faults") or []:
        start = f.get("started_unix")
        fault_rows.append(Row(
            str(f.get("spec")),
            f"closest {fmt(f.get('min_distance_during'))} m; safe after "
            f"{fmt(f.get('time_to_safe_s'))} s; following again after "
            f"{fmt(f.get('time_to_resume_s'))} s", "", "",
            "not started" if start is None else str(f.get("detail") or "")))
    groups["Faults"] = fault_rows or [Row("Faults injected", "none")]
    codes = run.get("exit_codes") or {}
    bad = {k: v for k, v in codes.items() if v != 0}
    recorded = run.get("recorded") or {}
    groups["Run"] = [
        Row("Landed at the end", fmt(run.get("landed")), "", ""),
        Row("Error", fmt(run.get("error")), "", ""),
        Row("Services' exit codes", "all 0" if codes and not bad else
            (", ".join(f"{k} {v}" for k, v in bad.items()) or "–"), "", ""),
        Row("Messages recorded, the stack's / the view's",
            f"{fmt(sum(v for k, v in recorded.items() if not k.startswith('/view')))} / "
            f"{fmt(sum(v for k, v in recorded.items() if k.startswith('/view')))}",
            "", "messages", ", ".join(f"{k} {fmt(v)}" for k, v in sorted(recorded.items())
                                     if not k.startswith("/view"))),
        Row("Wall time", fmt(run.get("wall_s"), 1), "", "s"),
    ]
    return groups


CONFIG_LABELS: dict[str, tuple[str, str]] = {
    "scenario": ("Target trajectory", ""),
    "source": ("Localisation source", ""),
    "mode": ("Filter mode", ""),
    "alpha_per_s": ("α (barrier decay rate)", "1/s"),
    "d_min_m": ("d_min (safety distance)", "m"),
    "law": ("Nominal following law", ""),
    "seed": ("Random seed", ""),
    "filter_rate_hz": ("Filter rate", "Hz"),
    "prefix": ("zenoh key prefix", ""),
    "filter": ("Filter reports", ""),
    "requested_filter": ("Requested of the filter", ""),
    "track": ("Target track file", ""),
}


# Unit from a name's suffix (the project names quantities with their units).
_SUFFIX_UNITS = (("_mps3", "m/s³"), ("_mps2", "m/s²"), ("_mps", "m/s"), ("_per_s", "1/s"),
                 ("_hz", "Hz"), ("_ms", "ms"), ("_us", "µs"), ("_m", "m"), ("_s", "s"))


def _label_and_unit(key: str) -> tuple[str, str]:
    if key in CONFIG_LABELS:
        return CONFIG_LABELS[key]
    for suffix, unit in _SUFFIX_UNITS:
        if key.endswith(suffix):
            return key.removesuffix(suffix).replace("_", " "), unit
    return key.replace("_", " "), ""


def config_rows(config: Mapping[str, Any], parent: str = "") -> list[tuple[str, str, str]]:
    """One row per value; a nested table (the filter's reported parameters) is flattened."""
    rows = []
    for key, value in config.items():
        label, unit = _label_and_unit(key)
        label = f"{parent} · {label}" if parent else label
        if isinstance(value, Mapping):
            rows += config_rows(value, label)
            continue
        shown = SOURCE_NAMES.get(value, value) if key == "source" else value
        if isinstance(shown, list | tuple):
            shown = ", ".join(map(str, shown))
        rows.append((label, f"{shown:g}" if isinstance(shown, float) else fmt(shown), unit))
    return rows


def target_bounds_row(metrics: Mapping[str, Any]) -> Row | None:
    """Whether the target stayed inside the bounds the robust filter assumes (if measured)."""
    out = metrics.get("target_out_of_bounds")
    if out is None:
        return None
    bounds = metrics.get("target_bounds") or {}
    seen = metrics.get("target_observed") or {}
    parts = []
    for key in metrics.get("target_bounds_broken") or []:
        name = next((k for k in bounds if k.startswith(key)), None)
        if name is not None and name in seen:
            label, unit = _label_and_unit(name)
            parts.append(f"{label} {fmt(seen[name])} > {fmt(bounds[name])} {unit}")
    ticks = metrics.get("filter_target_out_of_bounds_ticks")
    note = "the robust filter's guarantee holds for targets inside these bounds"
    if ticks is not None:
        note += f"; filter ticks that saw it out of bounds: {fmt(ticks)}"
    return Row("Target inside the filter's assumed bounds",
               "yes" if not out else "no: " + "; ".join(parts or ["out of bounds"]), "", "",
               note)


# --- plots -----------------------------------------------------------------------------------


def _save(fig: plt.Figure, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _mark_events(ax: plt.Axes, events: Sequence[Event]) -> None:
    """Faults as red bands (or lines), source switches as purple lines, each labelled."""
    seen: set[EventKind] = set()
    for e in events:
        first = e.kind not in seen
        seen.add(e.kind)
        if e.kind is EventKind.FAULT:
            if e.t_end_s is not None:
                ax.axvspan(e.t_s, e.t_end_s, color="tab:red", alpha=0.12,
                           label="fault" if first else None)
            else:
                ax.axvline(e.t_s, color="tab:red", linestyle=":", label="fault" if first else None)
        else:
            ax.axvline(e.t_s, color="tab:purple", linestyle="--",
                       label="source switch" if first else None)
        ax.annotate(e.label, (e.t_s, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(2, -2), textcoords="offset points", rotation=90, va="top",
                    fontsize=7, color="tab:red" if e.kind is EventKind.FAULT else "tab:purple")


CAPTIONS = {
    "trajectory_top.png": "Trajectories seen from above (dots: start).",
    "trajectory_3d.png": "Trajectories in 3-D.",
    "velocities.png": "Velocities of both vehicles, north/east/down.",
    "distance.png": "Distance λ between the vehicles with d_min; shaded where the filter "
                    "changed the command; the closest moment marked.",
    "filter_status.png": "The filter over time: the barrier value h it used, and its status "
                         "per command; faults and source switches marked.",
}


def make_plots(series: RunSeries, d_min_m: float, out_dir: Path, title: str) -> list[str]:
    out_dir.mkdir(parents=True, exist_ok=True)
    files: list[str] = []
    pf, pt = series.p_follower_ned_m, series.p_target_ned_m

    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(pt[:, 1], pt[:, 0], label="target", color="tab:red")
    ax.plot(pf[:, 1], pf[:, 0], label="follower", color="tab:blue")
    ax.plot(pt[:1, 1], pt[:1, 0], "o", color="tab:red")
    ax.plot(pf[:1, 1], pf[:1, 0], "o", color="tab:blue")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(f"{title}: trajectories, top view")
    files.append(_save(fig, out_dir / "trajectory_top.png"))

    fig = plt.figure(figsize=(6, 5))
    ax3 = fig.add_subplot(projection="3d")
    ax3.plot(pt[:, 1], pt[:, 0], -pt[:, 2], label="target", color="tab:red")
    ax3.plot(pf[:, 1], pf[:, 0], -pf[:, 2], label="follower", color="tab:blue")
    ax3.set_xlabel("east (m)")
    ax3.set_ylabel("north (m)")
    ax3.set_zlabel("altitude (m)")
    ax3.legend()
    ax3.set_title(f"{title}: trajectories, 3-D")
    files.append(_save(fig, out_dir / "trajectory_3d.png"))

    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for k, name in enumerate(("north", "east", "down")):
        axes[k].plot(
            series.t_target_s, series.v_target_ned_mps[:, k], color="tab:red", label="target"
        )
        axes[k].plot(
            series.t_follower_s, series.v_follower_ned_mps[:, k], color="tab:blue", label="follower"
        )
        axes[k].set_ylabel(f"v_{name} (m/s)")
        axes[k].grid(True, alpha=0.3)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title(f"{title}: velocities")
    files.append(_save(fig, out_dir / "velocities.png"))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(series.t_distance_s, series.distance_m, color="tab:blue", label="distance λ")
    ax.axhline(d_min_m, color="tab:red", linestyle="--", label=f"d_min = {d_min_m:g} m")
    if series.t_cmd_s is not None and series.cmd_active is not None and series.cmd_active.size:
        top = float(np.nanmax(series.distance_m)) if series.distance_m.size else d_min_m
        ax.fill_between(series.t_cmd_s, 0, top, where=series.cmd_active > 0,
                        color="tab:orange", alpha=0.15, step="post", label="filter active")
    closest, t_closest = worst_moment(series)
    if closest is not None and t_closest is not None:
        ax.plot([t_closest], [closest], "v", color="black",
                label=f"closest {closest:.2f} m at {t_closest:.1f} s")
    _mark_events(ax, series.events)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{title}: inter-vehicle distance")
    files.append(_save(fig, out_dir / "distance.png"))

    if series.t_cmd_s is not None and series.cmd_status is not None and series.t_cmd_s.size:
        files.append(_status_plot(series, out_dir, title))
    return files


def _status_plot(series: RunSeries, out_dir: Path, title: str) -> str:
    assert series.t_cmd_s is not None and series.cmd_status is not None
    order = list(FilterStatus)
    code = {s.value: i for i, s in enumerate(order)}
    y = np.array([code.get(s, -1) for s in series.cmd_status], dtype=float)
    fig, (ax_h, ax_s) = plt.subplots(2, 1, figsize=(7, 4.6), sharex=True,
                                     gridspec_kw={"height_ratios": [1, 1.3]})
    if series.cmd_h_m is not None and series.cmd_h_m.size:
        ax_h.plot(series.t_cmd_s, series.cmd_h_m, color="tab:blue", lw=1.0, label="h (filter)")
    ax_h.axhline(0.0, color="tab:red", linestyle="--", lw=1.0, label="h = 0 (boundary)")
    ax_h.set_ylabel("h (m)")
    ax_h.grid(True, alpha=0.3)
    _mark_events(ax_h, series.events)
    ax_h.legend(loc="upper right", fontsize=8)
    ax_h.set_title(f"{title}: safety filter")
    colors = ["tab:green", "tab:orange"] + ["tab:red"] * (len(order) - 2)
    for i in range(len(order)):
        sel = y == i
        if sel.any():
            ax_s.scatter(series.t_cmd_s[sel], y[sel], s=4, color=colors[i], label=None)
    ax_s.step(series.t_cmd_s, y, where="post", color="grey", lw=0.5, alpha=0.6)
    ax_s.set_yticks(range(len(order)))
    ax_s.set_yticklabels([s.value.replace("_", " ") for s in order], fontsize=7)
    ax_s.set_ylim(-0.5, len(order) - 0.5)
    ax_s.set_xlabel("time (s)")
    ax_s.grid(True, alpha=0.3)
    for e in series.events:  # the lines, without repeating the labels
        if e.kind is EventKind.FAULT and e.t_end_s is not None:
            ax_s.axvspan(e.t_s, e.t_end_s, color="tab:red", alpha=0.12)
        else:
            ax_s.axvline(e.t_s, color="tab:red" if e.kind is EventKind.FAULT else "tab:purple",
                         linestyle=":" if e.kind is EventKind.FAULT else "--")
    return _save(fig, out_dir / "filter_status.png")


# --- page ------------------------------------------------------------------------------------

_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em 2em; max-width: 1150px; color: #222; }
.verdict { font-size: 1.5em; font-weight: 600; padding: 0.5em 0.7em; border-radius: 6px;
  margin: 0 0 0.4em 0; }
.kept { background: #e3f4e1; border-left: 8px solid #2a9d2a; }
.broke { background: #fbe3e1; border-left: 8px solid #c62828; }
.none { background: #f1f1f1; border-left: 8px solid #888; }
.sub { color: #555; margin: 0.2em 0 1em 0; }
table { border-collapse: collapse; margin-bottom: 1em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; vertical-align: top; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
#figures { width: 100%; table-layout: fixed; } #figures td { overflow-wrap: break-word; }
tr.group th { background: #f3f3f3; font-size: 1.05em; }
td.note, p.note { color: #666; font-size: 0.9em; }
td.prev { color: #666; }
figure { display: inline-block; margin: 0.4em; vertical-align: top; max-width: 540px; }
img { max-width: 530px; } figcaption { font-size: 0.9em; color: #555; }
code { background: #f3f3f3; padding: 0 3px; }
"""


def _e(text: Any) -> str:
    return html.escape(str(text))


def _previous_by_quantity(previous: Mapping[str, Any] | None) -> dict[tuple[str, str], str]:
    if not previous:
        return {}
    return {(g, r.quantity): r.ours for g, rows in figure_groups(previous, None).items()
            for r in rows}


def _previous_line(previous: Mapping[str, Any] | None, when: str | None) -> str:
    if not previous:
        return ""
    cfg = previous.get("config", {})
    what = " / ".join(str(cfg.get(k, "?")) for k in ("scenario", "source", "mode"))
    return (f"Previous run in this folder ({what}{', ' + when if when else ''}): "
            f"{verdict(previous, None).headline}")


def render_html(title: str, images: Sequence[str], metrics: Mapping[str, Any],
                series: RunSeries | None = None, whole: Closest | None = None,
                previous: Mapping[str, Any] | None = None, previous_when: str | None = None,
                ) -> str:
    """The page; ``previous``: the metrics of the run before in the same folder (a column)."""
    v = verdict(metrics, series, whole)
    before = _previous_by_quantity(previous)
    cls = "none" if v.kept is None else ("kept" if v.kept else "broke")
    cmds = metrics.get("commands", {})
    run = metrics.get("run", {}) or {}
    sub = []
    broken = cmds.get("barrier_row_violations")
    if broken is not None:
        sub.append("the filter's barrier row held on every checked command" if broken == 0
                   else f"the barrier row was broken by {broken} commands")
    if run.get("landed") is not None:
        sub.append("landed at the end" if run["landed"] else "did NOT report landed")
    if run.get("error"):
        sub.append(f"run error: {run['error']}")
    rows = []
    for group, items in figure_groups(metrics, series, whole).items():
        rows.append(f'<tr class="group"><th colspan="6">{_e(group)}</th></tr>')
        rows += [
            f"<tr><td>{_e(r.quantity)}</td><td class='num'>{_e(r.ours)}</td>"
            f"<td class='num prev'>{_e(before.get((group, r.quantity), ''))}</td>"
            f"<td class='num'>{_e(r.paper)}</td><td>{_e(r.unit)}</td>"
            f"<td class='note'>{_e(r.note)}</td></tr>"
            for r in items
        ]
    prev_line = _previous_line(previous, previous_when)
    figures = "\n".join(
        f'<figure><img src="{_e(name)}" alt="{_e(CAPTIONS.get(name, name))}">'
        f"<figcaption>{_e(CAPTIONS.get(name, name))}</figcaption></figure>"
        for name in images
    )
    config = "".join(f"<tr><td>{_e(a)}</td><td class='num'>{_e(b)}</td><td>{_e(c)}</td></tr>"
                     for a, b, c in config_rows(metrics.get("config", {})))
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{_e(v.headline)} · {_e(title)}</title>
<style>{_CSS}</style></head><body>
<p id="verdict" class="verdict {cls}">{_e(v.headline)}</p>
<p class="sub">{_e(title)}{" · " if sub else ""}{_e("; ".join(sub))}</p>
<h2>Figures</h2>
<table id="figures"><colgroup><col style="width:24%"><col style="width:17%">
<col style="width:15%"><col style="width:8%"><col style="width:11%"><col style="width:25%">
</colgroup><tr><th>quantity</th><th>ours</th><th>previous run</th><th>paper</th>
<th>unit</th><th>note</th></tr>{"".join(rows)}</table>
<p class="note" id="previous">{_e(prev_line or "No previous run in this folder.")}</p>
<p class="note">Paper: the CBF-QP following paper's Section VI (d = 3 m); Table I is the
straight-line forward scenario per α, Table II per localisation source. Distances are
between the vehicles' true positions (simulator truth), never a service's own claim.</p>
<h2>Plots</h2>
{figures}
<h2>Configuration</h2>
<table id="config"><tr><th>parameter</th><th>value</th><th>unit</th></tr>{config}</table>
<h2>Recording</h2>
<p><a id="recording" href="recording.mcap">recording.mcap</a>: every message of the run (JSON
with JSON Schema) and the live view's 3-D scene. To open it in
<a id="foxglove" href="https://app.foxglove.dev/">Foxglove</a>: drop the file onto the app
(or <em>Open local file</em>), then import the layout <code>{FOXGLOVE_LAYOUT}</code>
(<em>Layouts → Import from file</em>): the same panels as the live view
(<code>safefollow view</code>); see <code>docs/foxglove.md</code>.</p>
</body></html>
"""


def write_html(out_dir: Path, title: str, images: list[str], metrics: dict[str, Any],
               series: RunSeries | None = None) -> Path:
    path = out_dir / "report.html"
    whole = whole_run_closest(out_dir / "recording.mcap", series)
    last = out_dir / LAST_METRICS
    previous, when = None, None
    try:
        previous = json.loads(last.read_text())
        when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(last.stat().st_mtime))
    except (OSError, ValueError):
        pass  # first run here, or a damaged copy: no comparison
    path.write_text(render_html(title, images, metrics, series, whole,
                                previous if isinstance(previous, dict) else None, when))
    last.write_text(json.dumps(metrics) + "\n")  # the next run's "previous run"
    return path
