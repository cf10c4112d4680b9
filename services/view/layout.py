"""The Foxglove layout for the view's topics, built with the SDK's layout API.

One layout serves a live stack (``safefollow view``) and a recording (``recording.mcap``): both
carry the same topics from the same core. ``python -m services.view.layout`` prints it; the
committed copy is ``deploy/foxglove/safefollow-layout.json`` (a test keeps them equal).
"""

from __future__ import annotations

import json
import sys

import foxglove.layouts as fl

from schemas.models import FilterStatus
from services.view.messages import ViewTopic

F = ViewTopic.FILTER.value
S = ViewTopic.SOURCE.value


def build_layout() -> fl.Layout:
    scene = fl.ThreeDeePanel(
        title="Scene: follower (blue), target (red), d_min sphere, velocities, track 2σ",
        config=fl.ThreeDeeConfig(
            follow_tf="follower",
            follow_mode="follow-position",
            camera_state=fl.ThreeDeeCameraState(distance=30.0, phi=55.0, theta_offset=45.0,
                                                perspective=True),
            topics={
                ViewTopic.SCENE.value: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
            layers={"grid": fl.BaseRendererGridLayerSettings(
                visible=True, frame_id="world", size=100.0, divisions=20.0)},
        ),
    )
    distance = fl.PlotPanel(
        title="λ (true distance), d_min and the barrier value h (m)",
        config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=f"{F}.distance_m", label="λ (m)", color="#1f77b4"),
            fl.PlotSeries(value=f"{F}.d_min_m", label="d_min (m)", color="#d62728",
                          line_style="dashed"),
            fl.PlotSeries(value=f"{F}.h_m", label="h (m)", color="#2ca02c"),
        ], show_legend=True, y_axis_label="m"),
    )
    status = fl.StateTransitionsPanel(
        title="Filter status",
        config=fl.StateTransitionsConfig(paths=[
            fl.StateTransitionsSeries(value=f"{F}.status", label="status"),
            fl.StateTransitionsSeries(value=f"{S}.source", label="source in use"),
        ], show_points=True),
    )
    speeds = fl.PlotPanel(
        title="Nominal and safe speed, correction (m/s)",
        config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=f"{F}.desired_speed_mps", label="|u_des|", color="#7f7f7f"),
            fl.PlotSeries(value=f"{F}.safe_speed_mps", label="|u_safe|", color="#2ca02c"),
            fl.PlotSeries(value=f"{F}.correction_mps", label="|u_safe − u_des|",
                          color="#ff7f0e"),
        ], show_legend=True, y_axis_label="m/s"),
    )
    source = fl.IndicatorPanel(
        title="Localisation source",
        config=fl.IndicatorConfig(path=f"{S}.source", style="background", fallback_color="#555",
                                  fallback_label="unknown", rules=[
            fl.IndicatorRule(raw_value=name, operator="=", color=color, label=name)
            for name, color in (("mocap", "#2a9d2a"), ("uips", "#1f77b4"), ("gps", "#b58900"))
        ]),
    )
    filter_state = fl.IndicatorPanel(
        title="Filter",
        config=fl.IndicatorConfig(path=f"{F}.status_code", style="background", rules=[
            fl.IndicatorRule(raw_value="0", operator="=", color="#2a9d2a",
                             label=FilterStatus.UNCHANGED.value),
            fl.IndicatorRule(raw_value="1", operator="=", color="#e69500",
                             label=FilterStatus.FILTERED.value),
            fl.IndicatorRule(raw_value="2", operator=">=", color="#c62828",
                             label="fallback: retreat or brake"),
        ], fallback_label="no command"),
    )
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=source), fl.SplitItem(content=filter_state)])),
        fl.SplitItem(proportion=3, content=distance),
        fl.SplitItem(proportion=2, content=status),
        fl.SplitItem(proportion=2, content=speeds),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene),
        fl.SplitItem(proportion=2, content=right),
    ]))


def layout_json() -> str:
    """Indented, stable JSON (the SDK writes it compact)."""
    return json.dumps(json.loads(build_layout().to_json()), indent=2, ensure_ascii=False) + "\n"


if __name__ == "__main__":
    sys.stdout.write(layout_json())
