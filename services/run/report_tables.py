"""The run report's tables: the figures grouped by what they answer (safety, closeness,
timing, the paper's own numbers beside ours), the configuration and the target's bounds."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from services.run.report import (
    ACCEL_RATE_HZ,
    PAPER_TABLE_I_MEAN_DISTANCE_M,
    PAPER_TABLE_II,
    SOURCE_NAMES,
    Closest,
    RunSeries,
    fmt,
    follower_acceleration,
    worst_moment,
)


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
