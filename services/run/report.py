"""Plots and an HTML page for one run: the paper's figures (trajectories top view and 3-D,
velocities of both vehicles, inter-vehicle distance with d_min), for our run."""

from __future__ import annotations

import html
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no screen on companion computers and CI

import matplotlib.pyplot as plt
import numpy as np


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


def _save(fig: plt.Figure, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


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
        ax.fill_between(
            series.t_cmd_s,
            0,
            top,
            where=series.cmd_active > 0,
            color="tab:orange",
            alpha=0.15,
            step="post",
            label="filter active",
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right")
    ax.set_title(f"{title}: inter-vehicle distance")
    files.append(_save(fig, out_dir / "distance.png"))
    return files


def write_html(out_dir: Path, title: str, images: list[str], metrics: dict[str, Any]) -> Path:
    rows = []
    for key, value in metrics.items():
        if key == "config":
            continue
        shown = json.dumps(value) if isinstance(value, dict | list) else str(value)
        rows.append(f"<tr><th>{html.escape(key)}</th><td>{html.escape(shown)}</td></tr>")
    imgs = "\n".join(
        f'<figure><img src="{html.escape(name)}" alt="{html.escape(name)}">'
        f"<figcaption>{html.escape(name)}</figcaption></figure>"
        for name in images
    )
    config = html.escape(json.dumps(metrics.get("config", {}), indent=2))
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1100px; }}
table {{ border-collapse: collapse; }}
th, td {{ border: 1px solid #ccc; padding: 4px 8px; text-align: left; }}
figure {{ display: inline-block; margin: 0.5em; }} img {{ max-width: 520px; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<h2>Metrics</h2><table>{"".join(rows)}</table>
<h2>Figures</h2>{imgs}
<h2>Configuration</h2><pre>{config}</pre>
</body></html>
"""
    path = out_dir / "report.html"
    path.write_text(page)
    return path
