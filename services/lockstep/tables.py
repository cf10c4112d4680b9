"""Tables (Markdown, HTML) and plots (PNG) of the lock-step sweeps. No simulation here.

Plots use matplotlib's Agg backend (no display). Every function writes only the file it is
given and returns its path (or the text), so the sweep decides where results go.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

Cell = str | float | int | bool | None


def fmt(value: Cell, digits: int = 2) -> str:
    """A table cell: floats to ``digits`` decimals, NaN/None as an en dash."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        return f"{value:.{digits}f}"
    return str(value)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table of already formatted cells."""
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out) + "\n"


def html_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


_CSS = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
    "table{border-collapse:collapse;margin:1em 0}"
    "th,td{border:1px solid #bbb;padding:4px 8px;text-align:right}"
    "th{background:#eee}td:first-child,th:first-child{text-align:left}"
    "img{max-width:100%;margin:1em 0}pre{background:#f6f6f6;padding:8px}"
)


def write_report(
    out_dir: Path,
    stem: str,
    title: str,
    sections: Sequence[tuple[str, Sequence[str], Sequence[Sequence[str]]]],
    notes: Sequence[str],
    images: Sequence[str],
) -> tuple[Path, Path]:
    """Write ``<stem>.md`` and ``<stem>.html``: notes, one table per section, the images."""
    md = [f"# {title}\n"]
    md += [f"{n}\n" for n in notes]
    body = [f"<h1>{html.escape(title)}</h1>"]
    body += [f"<p>{html.escape(n)}</p>" for n in notes]
    for heading, headers, rows in sections:
        md.append(f"## {heading}\n")
        md.append(markdown_table(headers, rows))
        body.append(f"<h2>{html.escape(heading)}</h2>")
        body.append(html_table(headers, rows))
    for img in images:
        md.append(f"![{img}]({img})\n")
        body.append(f'<img src="{html.escape(img)}" alt="{html.escape(img)}">')
    md_path = out_dir / f"{stem}.md"
    html_path = out_dir / f"{stem}.html"
    md_path.write_text("\n".join(md))
    html_path.write_text(
        "<!doctype html><html><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
        + "\n".join(body)
        + "</body></html>\n"
    )
    return md_path, html_path


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def plot_alpha(
    alphas: Sequence[float],
    ours_by_mode: Mapping[str, Sequence[float]],
    paper: Mapping[float, float],
    d_min_m: float,
    path: Path,
) -> str:
    """Mean distance vs α: the paper's Table I beside ours per mode."""
    fig, ax = plt.subplots(figsize=(7, 4))
    xs = sorted(paper)
    ax.plot(xs, [paper[a] for a in xs], "ks--", label="paper (Table I)")
    for mode, values in ours_by_mode.items():
        ax.plot(alphas, values, "o-", label=f"ours, mode {mode}")
    ax.axhline(d_min_m, color="r", lw=0.8, ls=":", label="d_min")
    ax.set_xlabel("α (1/s)")
    ax.set_ylabel("mean distance λ_mean (m)")
    ax.set_title("Mean inter-vehicle distance vs α (forward)")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_latency(
    sources: Sequence[str],
    ours_by_mode: Mapping[str, Sequence[tuple[float, float]]],
    paper: Mapping[str, tuple[float, float, float]],
    path: Path,
) -> str:
    """Response time and mean distance per source: paper vs ours per mode (bars)."""
    fig, (ax_r, ax_d) = plt.subplots(1, 2, figsize=(10, 4))
    n = 1 + len(ours_by_mode)
    width = 0.8 / n
    x = np.arange(len(sources))
    ax_r.bar(x, [paper[s][1] * 1e3 for s in sources], width, color="k", label="paper")
    ax_d.bar(x, [paper[s][2] for s in sources], width, color="k", label="paper")
    for k, (mode, vals) in enumerate(ours_by_mode.items(), start=1):
        ax_r.bar(x + k * width, [v[0] * 1e3 for v in vals], width, label=f"ours {mode}")
        ax_d.bar(x + k * width, [v[1] for v in vals], width, label=f"ours {mode}")
    for ax, label in ((ax_r, "response time (ms)"), (ax_d, "mean distance (m)")):
        ax.set_xticks(x + 0.4 - width / 2, sources)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
    fig.suptitle("Per localisation source (forward)")
    return _save(fig, path)


def plot_min_distance_histogram(
    groups: Mapping[str, Sequence[float]], d_min_m: float, path: Path
) -> str:
    """Histogram of per-run minimum distance, one series per group (e.g. ``mode/source``)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    finite = [v for vals in groups.values() for v in vals if math.isfinite(v)]
    lo = min([*finite, d_min_m]) - 0.2 if finite else 0.0
    hi = max([*finite, d_min_m]) + 0.2 if finite else d_min_m + 1.0
    bins = np.linspace(lo, hi, 30)
    for name, vals in groups.items():
        v = [x for x in vals if math.isfinite(x)]
        if v:
            ax.hist(v, bins=bins, histtype="step", lw=1.5, label=f"{name} (n={len(v)})")
    ax.axvline(d_min_m, color="r", ls=":", label="d_min")
    ax.set_xlabel("minimum distance over the run (m)")
    ax.set_ylabel("runs")
    ax.set_title("Monte Carlo: minimum distance per run (erratic target)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_distance_traces(
    traces: Mapping[str, tuple[np.ndarray, np.ndarray]], d_min_m: float, title: str, path: Path
) -> str:
    """λ(t) of several runs on one axis."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, (t, lam) in traces.items():
        ax.plot(t, lam, lw=1.0, label=name)
    ax.axhline(d_min_m, color="r", ls=":", label="d_min")
    ax.set_xlabel("t (s, trajectory time)")
    ax.set_ylabel("distance λ (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)
