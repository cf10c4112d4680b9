"""Shared pieces of ``safefollow bench``: statistics, ratios, tables, JSON, machine facts.

Every bench measures its cases *interleaved* inside each repetition (round-robin), so a burst
of load from another process on this shared 2-core machine hits the case and its baseline
alike. Results are reported as p50/p99/max over all samples plus the ratio of each case's p50
to its baseline's p50, computed per repetition (median and range over repetitions): ratios
are what survives the noise, absolute numbers are for this machine on this day.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from collections.abc import Iterable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

PACKAGES = ("numpy", "numba", "piqp", "msgpack", "pydantic", "eclipse-zenoh", "matplotlib")


def stats(samples: Sequence[float] | np.ndarray) -> dict[str, float]:
    """p50/p99/max/mean/min and n of one sample set."""
    x = np.asarray(samples, dtype=float)
    if x.size == 0:
        nan = float("nan")
        return {"n": 0, "p50": nan, "p99": nan, "max": nan, "mean": nan, "min": nan}
    return {
        "n": int(x.size),
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
        "mean": float(x.mean()),
        "min": float(x.min()),
    }


def ratio_summary(
    case_reps: Sequence[Sequence[float]], base_reps: Sequence[Sequence[float]]
) -> dict[str, Any]:
    """Ratio of p50(case) to p50(baseline) per repetition: median and [min, max]."""
    ratios = []
    for c, b in zip(case_reps, base_reps, strict=True):
        if len(c) and len(b):
            bp = float(np.percentile(b, 50))
            if bp > 0:
                ratios.append(float(np.percentile(c, 50)) / bp)
    if not ratios:
        return {"ratio_p50": float("nan"), "ratio_p50_range": [float("nan"), float("nan")]}
    return {
        "ratio_p50": float(np.median(ratios)),
        "ratio_p50_range": [float(min(ratios)), float(max(ratios))],
        "ratio_p50_per_rep": ratios,
    }


def _git_rev() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parents[2],
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    versions = {}
    for pkg in PACKAGES:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    cpu = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "nproc": os.cpu_count(),
        "cpu": cpu,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "packages": versions,
        "loadavg_at_start": load,
        "git": _git_rev(),
    }


def write_json(out_dir: Path, name: str, doc: dict[str, Any]) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.json"
    path.write_text(json.dumps(doc, indent=2, sort_keys=False, default=_json_default) + "\n")
    return path


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def fmt(x: Any, digits: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if x != x:  # nan
            return "-"
        if abs(x) >= 1e5:
            return f"{x:.3g}"
        return f"{x:.{digits}f}"
    return str(x)


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A Markdown table (also readable on a terminal)."""
    body = [[fmt(c) if not isinstance(c, str) else c for c in r] for r in rows]
    widths = [len(h) for h in headers]
    for r in body:
        for i, c in enumerate(r):
            widths[i] = max(widths[i], len(c))
    line = "| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    out = [line, sep]
    for r in body:
        out.append("| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |")
    return "\n".join(out)
