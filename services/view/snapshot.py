"""A still picture of what the view's topics carry, drawn from a recording without Foxglove.

``python -m services.view.snapshot out/main-job/recording.mcap view.png`` decodes the
recorded ``/view/scene`` (Foxglove protobuf, with the schema stored in the file) and
``/view/filter`` rows, and draws the scene at the closest approach beside the series the
layout plots. It is a stand-in where the Foxglove app cannot run (no network, no sign-in); it
reads the same bytes Foxglove would. Needs the ``protobuf`` package (a test dependency).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from mcap.reader import make_reader

from services.view.messages import ViewTopic


def _decoder(schema: Any) -> Any:
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return lambda data: json_format.MessageToDict(cls.FromString(data),
                                                  preserving_proto_field_name=True)


def read_view(path: Path) -> tuple[list[tuple[float, dict]], list[dict]]:
    """(scenes as (stamp s, update), filter rows) from a recording."""
    scenes: list[tuple[float, dict]] = []
    rows: list[dict] = []
    decode = None
    with path.open("rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages(
            topics=[ViewTopic.SCENE.value, ViewTopic.FILTER.value], log_time_order=True
        ):
            if channel.topic == ViewTopic.FILTER.value:
                rows.append(json.loads(msg.data))
            else:
                decode = decode or _decoder(schema)
                scenes.append((msg.publish_time / 1e9, decode(msg.data)))
    return scenes, rows


def _v(d: dict) -> np.ndarray:
    return np.array([d.get("x", 0.0), d.get("y", 0.0), d.get("z", 0.0)])


def _rot(q: dict) -> np.ndarray:
    x, y, z, w = (q.get(k, 0.0) for k in ("x", "y", "z", "w"))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _ellipsoid(ax: Any, sphere: dict, color: str, alpha: float) -> None:
    u, v = np.mgrid[0:2 * np.pi:24j, 0:np.pi:12j]
    unit = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
    pts = (unit * (_v(sphere["size"]) / 2.0)) @ _rot(sphere["pose"].get("orientation", {})).T
    pts += _v(sphere["pose"]["position"])
    ax.plot_wireframe(pts[..., 0], pts[..., 1], pts[..., 2], color=color, alpha=alpha, lw=0.5)


def draw(scene: dict, stamp: float, rows: list[dict], out: Path) -> None:
    ents = {e["id"]: e for e in scene.get("entities", [])}
    fig = plt.figure(figsize=(13, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for name, color in (("follower", "tab:blue"), ("target", "tab:red")):
        cubes = ents.get(name, {}).get("cubes")
        if cubes:
            p = _v(cubes[0]["pose"]["position"])
            ax.scatter(*p, color=color, s=60, depthshade=False)
            label = ents[name]["texts"][0]["text"]
            ax.text(*(p + np.array([0.0, 0.0, 0.8])), label, color=color, fontsize=8)
        line = ents.get(f"{name}_trail", {}).get("lines")
        if line:
            pts = np.array([_v(q) for q in line[0]["points"]])
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color=color, alpha=0.5, lw=1)
    if ents.get("d_min", {}).get("spheres"):
        _ellipsoid(ax, ents["d_min"]["spheres"][0], "tab:red", 0.25)
    if ents.get("track_uncertainty", {}).get("spheres"):
        _ellipsoid(ax, ents["track_uncertainty"]["spheres"][0], "goldenrod", 0.6)
    for name, color in (("nominal_velocity", "grey"), ("safe_velocity", "tab:green")):
        arrows = ents.get(name, {}).get("arrows")
        if arrows:
            a = arrows[0]
            length = a.get("shaft_length", 0.0) + a.get("head_length", 0.0)
            d = _rot(a["pose"].get("orientation", {})) @ np.array([length, 0.0, 0.0])
            ax.quiver(*_v(a["pose"]["position"]), *d, color=color, lw=2,
                      label=name.replace("_", " "))
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)")
    ax.set_box_aspect((1, 1, 1))
    centre = _v(ents["follower"]["cubes"][0]["pose"]["position"]) if "follower" in ents else 0
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), np.broadcast_to(centre, 3),
                         strict=True):
        setter(c - 8, c + 8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("/view/scene at the closest approach (decoded protobuf)", fontsize=10)

    t0 = rows[0]["stamp"] if rows else stamp
    t = np.array([r["stamp"] - t0 for r in rows])
    ax1 = fig.add_subplot(2, 2, 2)
    lam = [r.get("distance_m", np.nan) for r in rows]
    ax1.plot(t, lam, label="λ distance_m", color="tab:blue")
    ax1.plot(t, [r["d_min_m"] for r in rows], "--", color="tab:red", label="d_min_m")
    ax1.plot(t, [r["h_m"] for r in rows], color="tab:green", label="h_m")
    ax1.axvline(stamp - t0, color="black", lw=0.8)
    ax1.set_ylabel("m")
    ax1.legend(fontsize=8, loc="upper right")
    ax1.grid(True, alpha=0.3)
    ax1.set_title("/view/filter", fontsize=10)
    ax2 = fig.add_subplot(2, 2, 4, sharex=ax1)
    ax2.step(t, [r["status_code"] for r in rows], where="post", color="tab:orange")
    ax2.set_yticks(sorted({r["status_code"] for r in rows}))
    ax2.set_yticklabels([next(r["status"] for r in rows if r["status_code"] == c)
                         for c in sorted({r["status_code"] for r in rows})], fontsize=8)
    ax2.axvline(stamp - t0, color="black", lw=0.8)
    ax2.set_xlabel("time (s)")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: python -m services.view.snapshot RECORDING.mcap OUT.png", file=sys.stderr)
        return 2
    scenes, rows = read_view(Path(argv[0]))
    if not scenes or not rows:
        print(f"{argv[0]}: no /view/scene or /view/filter in this recording", file=sys.stderr)
        return 1
    with_d = [r for r in rows if "distance_m" in r]
    t_closest = min(with_d, key=lambda r: r["distance_m"])["stamp"] if with_d else scenes[-1][0]
    stamp, scene = min(scenes, key=lambda s: abs(s[0] - t_closest))
    draw(scene, stamp, rows, Path(argv[1]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
