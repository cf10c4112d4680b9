"""The run report's figures: distance, velocities, the 3-D and top-down trajectories and the
filter's status over time, each a PNG next to ``report.html`` (``report.py`` lays them out)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no screen on companion computers and CI

import matplotlib.pyplot as plt
import numpy as np

from schemas.models import FilterStatus
from services.run.report import Event, EventKind, RunSeries, worst_moment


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
