"""The run report as one self-contained HTML page: the verdict, the tables, the figures and the
configuration (``write_html`` writes ``report.html`` next to the PNGs)."""

from __future__ import annotations

import html
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from services.run.report import (
    FOXGLOVE_LAYOUT,
    LAST_METRICS,
    Closest,
    RunSeries,
    verdict,
    whole_run_closest,
)
from services.run.report_tables import config_rows, figure_groups

CAPTIONS = {
    "trajectory_top.png": "Trajectories seen from above (dots: start).",
    "trajectory_3d.png": "Trajectories in 3-D.",
    "velocities.png": "Velocities of both vehicles, north/east/down.",
    "distance.png": "Distance λ between the vehicles with d_min; shaded where the filter "
                    "changed the command; the closest moment marked.",
    "filter_status.png": "The filter over time: the barrier value h it used, and its status "
                         "per command; faults and source switches marked.",
}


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
