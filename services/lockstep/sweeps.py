"""The three lock-step sweeps of ``safefollow sweep`` (alpha, latency, montecarlo): jobs for
:func:`services.lockstep.pool.run_jobs`, then tables beside the paper's, plots and a report.

Each writes ``<kind>.json``, ``<kind>.md``, ``<kind>.html``, PNG plots and one
``runs/<label>/metrics.json`` per run under ``args.out``. The command line is
:mod:`services.lockstep.sweep`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from services.evaluation.metrics import summarise
from services.localisation.sensing import default_config
from services.lockstep.falsify import TargetFamily
from services.lockstep.pool import Job, JobResult, run_jobs
from services.tracker.nominal import NominalConfig

log = logging.getLogger(__name__)

# Paper, Table I: mean distance (m) per α, forward scenario, d = 3 m.
PAPER_TABLE_I_M: dict[float, float] = {
    0.5: 2.52,
    0.8: 2.71,
    1.0: 3.01,
    1.3: 2.83,
    1.5: 3.30,
    1.8: 3.12,
    2.0: 3.15,
}
# Paper, Table II: (mean latency s, response time s, mean distance m) per source.
PAPER_TABLE_II: dict[str, tuple[float, float, float]] = {
    "mocap": (0.005, 0.0156, 2.84),
    "gps": (0.100, 0.109, 2.97),
    "uips": (0.015, 0.031, 2.79),
}


def _write_run_metrics(out_dir: Path, results: Sequence[JobResult]) -> None:
    for r in results:
        d = out_dir / "runs" / r.label
        d.mkdir(parents=True, exist_ok=True)
        payload = {"label": r.label, "error": r.error, "config": r.config, "metrics": r.metrics}
        (d / "metrics.json").write_text(json.dumps(summarise(payload), indent=2, default=str))


def _speed_line(
    results: Sequence[JobResult], wall_s: float, workers: int, scheduler: str | None = None
) -> str:
    ok = [r.metrics for r in results if r.metrics and "sim_s" in r.metrics]
    sim_s = sum(m["sim_s"] for m in ok)
    per_run = [m["sim_per_wall"] for m in ok]
    mean_ratio = float(np.mean(per_run)) if per_run else math.nan
    on = f"the workers of {scheduler}" if scheduler else f"{workers} worker(s)"
    return (
        f"simulated {sim_s:.0f} s in {wall_s:.1f} s wall with {on}: "
        f"{sim_s / max(wall_s, 1e-9):.1f} sim-s per wall-s overall, "
        f"{mean_ratio:.1f} per run (single core)"
    )


def _metric(r: JobResult, key: str) -> float:
    """A run's metric by name; a dotted name reaches into a nested one
    (``smoothness.safe_cmd_jump_mps.p99``). NaN when the run failed or lacks it."""
    if r.metrics is None or r.error is not None:
        return math.nan
    v: Any = r.metrics
    for part in key.split("."):
        v = v.get(part) if isinstance(v, dict) else None
    return float(v) if isinstance(v, int | float) else math.nan


def _nanmean(x: np.ndarray) -> float:
    return float(np.nanmean(x)) if np.any(np.isfinite(x)) else math.nan


def _nanmedian(x: np.ndarray) -> float:
    return float(np.nanmedian(x)) if np.any(np.isfinite(x)) else math.nan


_CLOSENESS_COLUMNS = (
    ("λ − d_min mean (m)", "closeness.margin_over_d_min_m"),
    ("stand-off error mean (m)", "closeness.standoff_error_m.mean"),
    ("stand-off error rms (m)", "closeness.standoff_error_m.rms"),
    ("vz std (m/s)", "smoothness.vertical_speed_std_mps"),
    ("altitude excursion (m)", "smoothness.altitude_excursion_m"),
    ("cmd jump p50 (m/s)", "smoothness.safe_cmd_jump_mps.p50"),
    ("cmd jump p99 (m/s)", "smoothness.safe_cmd_jump_mps.p99"),
    ("filter active (s)", "smoothness.filter_active_s"),
)


def closeness_section(
    results: Sequence[JobResult],
) -> tuple[str, list[str], list[list[str]]]:
    """Every run's closeness and smoothness (services/evaluation/closeness.py), one row each."""
    from services.lockstep import tables

    headers = ["run", *(h for h, _ in _CLOSENESS_COLUMNS)]
    rows = [
        [r.label, *(tables.fmt(_metric(r, key)) for _, key in _CLOSENESS_COLUMNS)]
        for r in results
    ]
    return ("Closeness and smoothness", headers, rows)


def _common_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kw: dict[str, Any] = {"d_min_m": args.d_min, "law": args.law}
    if args.duration is not None:
        kw["duration_s"] = args.duration
    if args.track is not None:
        kw["trajectory_params"] = {"path": args.track}
    return kw


def _run(args: argparse.Namespace, jobs: Sequence[Job]) -> list[JobResult]:
    return run_jobs(jobs, args.workers, not args.no_progress, getattr(args, "scheduler", None))


def _finish(
    args: argparse.Namespace,
    kind: str,
    results: Sequence[JobResult],
    wall_s: float,
    payload: dict[str, Any],
    title: str,
    sections: Sequence[tuple[str, Sequence[str], Sequence[Sequence[str]]]],
    notes: list[str],
    images: list[str],
) -> int:
    from services.lockstep import tables

    out: Path = args.out
    scheduler = getattr(args, "scheduler", None)
    speed = _speed_line(results, wall_s, args.workers, scheduler)
    notes = [*notes, f"Speed: {speed}."]
    errors = [r for r in results if r.error is not None and r.metrics is None]
    payload = {
        "kind": kind,
        "argv": list(args.argv),
        "speed": speed,
        "wall_s": wall_s,
        "errors": [{"label": r.label, "error": r.error} for r in errors],
        **payload,
        "runs": [
            {"label": r.label, "error": r.error, "config": r.config, "metrics": r.metrics}
            for r in results
        ],
    }
    (out / f"{kind}.json").write_text(json.dumps(summarise(payload), indent=2, default=str))
    _write_run_metrics(out, results)
    md, page = tables.write_report(out, kind, title, sections, notes, images)
    print(md.read_text())
    print(speed)
    print(f"wrote {out / (kind + '.json')}, {md}, {page}")
    for r in errors:
        log.error("run %s failed: %s", r.label, r.error)
    return 1 if errors else 0


def sweep_alpha(args: argparse.Namespace) -> int:
    from services.lockstep import tables

    jobs = [
        Job(
            f"alpha{alpha:g}-{mode}",
            args.scenario,
            {
                **_common_kwargs(args),
                "source": args.source,
                "mode": mode,
                "alpha": alpha,
                "seed": args.seed,
            },
            keep_trace=True,
        )
        for mode in args.modes
        for alpha in args.alphas
    ]
    wall0 = time.perf_counter()
    results = _run(args, jobs)
    wall_s = time.perf_counter() - wall0
    by = {r.label: r for r in results}
    headers = ["α (1/s)", "Table I λ_mean (m)"]
    for mode in args.modes:
        headers += [f"{mode}: λ_mean", f"{mode}: λ_min", f"{mode}: t(λ<d) s"]
    rows = []
    ours: dict[str, list[float]] = {m: [] for m in args.modes}
    for alpha in args.alphas:
        row = [fmt_alpha(alpha), tables.fmt(PAPER_TABLE_I_M.get(alpha))]
        for mode in args.modes:
            r = by[f"alpha{alpha:g}-{mode}"]
            mean = _metric(r, "mean_distance")
            ours[mode].append(mean)
            row += [
                tables.fmt(mean),
                tables.fmt(_metric(r, "min_distance")),
                tables.fmt(_metric(r, "violation_time_s")),
            ]
        rows.append(row)
    out: Path = args.out
    images = [
        tables.plot_alpha(args.alphas, ours, PAPER_TABLE_I_M, args.d_min, out / "alpha.png"),
        tables.plot_distance_traces(
            {r.label: r.trace for r in results if r.trace is not None},
            args.d_min,
            f"λ(t), {args.scenario}, source {args.source}",
            out / "alpha_traces.png",
        ),
    ]
    notes = [
        f"Scenario {args.scenario}, source {args.source}, d_min {args.d_min} m, seed "
        f"{args.seed}, nominal law '{args.law}'"
        + (" (the paper's u_des = v_max·r, v_max = 1/s)" if args.law == "paper" else "")
        + ". Follower: PX4-like velocity loop (lag, acceleration limits), not a single "
        "integrator. λ_mean is time-weighted over the whole trajectory.",
    ]
    payload = {
        "paper_table_i_m": {str(k): v for k, v in PAPER_TABLE_I_M.items()},
        "table": {"headers": headers, "rows": rows},
    }
    return _finish(
        args,
        "alpha",
        results,
        wall_s,
        payload,
        "Mean distance vs α (paper Table I)",
        [("Table I", headers, rows), closeness_section(results)],
        notes,
        images,
    )


def fmt_alpha(alpha: float) -> str:
    return f"{alpha:g}"


def sweep_latency(args: argparse.Namespace) -> int:
    from services.lockstep import tables

    jobs = [
        Job(
            f"{source}-{mode}",
            args.scenario,
            {
                **_common_kwargs(args),
                "source": source,
                "mode": mode,
                "alpha": args.alpha,
                "seed": args.seed,
            },
            keep_trace=True,
        )
        for mode in args.modes
        for source in args.sources
    ]
    wall0 = time.perf_counter()
    results = _run(args, jobs)
    wall_s = time.perf_counter() - wall0
    by = {r.label: r for r in results}
    headers = ["source", "latency (ms)", "Table II response (s)", "Table II λ_mean (m)"]
    for mode in args.modes:
        headers += [f"{mode}: response (s)", f"{mode}: λ_mean", f"{mode}: λ_min"]
    rows = []
    ours: dict[str, list[tuple[float, float]]] = {m: [] for m in args.modes}
    for source in args.sources:
        paper = PAPER_TABLE_II.get(source, (math.nan, math.nan, math.nan))
        lat_ms = default_config(source).latency_mean_s * 1e3  # type: ignore[arg-type]
        row = [source, tables.fmt(lat_ms, 0), tables.fmt(paper[1], 4), tables.fmt(paper[2])]
        for mode in args.modes:
            r = by[f"{source}-{mode}"]
            resp, mean = _metric(r, "response_time_s"), _metric(r, "mean_distance")
            ours[mode].append((resp, mean))
            row += [tables.fmt(resp, 4), tables.fmt(mean), tables.fmt(_metric(r, "min_distance"))]
        rows.append(row)
    out: Path = args.out
    images = [
        tables.plot_latency(args.sources, ours, PAPER_TABLE_II, out / "latency.png"),
        tables.plot_distance_traces(
            {r.label: r.trace for r in results if r.trace is not None},
            args.d_min,
            f"λ(t), {args.scenario}, α {args.alpha}",
            out / "latency_traces.png",
        ),
    ]
    notes = [
        f"Scenario {args.scenario}, α {args.alpha}, d_min {args.d_min} m, seed {args.seed}, "
        f"nominal law '{args.law}'. Response time: mean over localisation samples of the time "
        "from the sample being true to the first safe command computed from it reaching the "
        "vehicle (sensor latency + wait for the 50 Hz tracker and filter ticks + wait for the "
        "20 Hz setpoint stream).",
    ]
    payload = {
        "paper_table_ii": {k: list(v) for k, v in PAPER_TABLE_II.items()},
        "table": {"headers": headers, "rows": rows},
    }
    return _finish(
        args,
        "latency",
        results,
        wall_s,
        payload,
        "Response time and mean distance per localisation source (paper Table II)",
        [("Table II", headers, rows), closeness_section(results)],
        notes,
        images,
    )


def summarise_montecarlo(results: Sequence[JobResult], d_min_m: float) -> dict[str, dict[str, Any]]:
    """Per ``mode/source`` group: rates and distributions over the scored runs.

    Runs whose target broke its stated bounds are counted apart and not scored.
    """
    groups: dict[str, list[JobResult]] = {}
    for r in results:
        key = f"{r.config.get('mode')}/{r.config.get('source')}"
        groups.setdefault(key, []).append(r)
    summary: dict[str, dict[str, Any]] = {}
    for key, rs in groups.items():
        oob = [r for r in rs if r.metrics is not None and r.metrics.get("target_out_of_bounds")]
        failed = [r for r in rs if r.metrics is None]
        scored = [r for r in rs if r not in oob and r not in failed]
        mins = np.array([_metric(r, "min_distance") for r in scored])
        means = np.array([_metric(r, "mean_distance") for r in scored])
        close = np.array([_metric(r, "tracking_closeness_m") for r in scored])
        viol = np.array([_metric(r, "violation_time_s") for r in scored])
        resp = np.array([_metric(r, "response_time_s") for r in scored])
        margin = np.array([_metric(r, "closeness.margin_over_d_min_m") for r in scored])
        vz_std = np.array([_metric(r, "smoothness.vertical_speed_std_mps") for r in scored])
        jump99 = np.array([_metric(r, "smoothness.safe_cmd_jump_mps.p99") for r in scored])
        n = len(scored)
        summary[key] = {
            "runs": len(rs),
            "scored": n,
            "target_out_of_bounds": len(oob),
            "target_out_of_bounds_labels": [r.label for r in oob],
            "failed": len(failed),
            "violation_rate": float(np.mean(mins < d_min_m)) if n else math.nan,
            "min_distance_min": float(mins.min()) if n else math.nan,
            "min_distance_p5": float(np.percentile(mins, 5)) if n else math.nan,
            "min_distance_p50": float(np.percentile(mins, 50)) if n else math.nan,
            "mean_distance": float(means.mean()) if n else math.nan,
            "tracking_closeness_m": float(close.mean()) if n else math.nan,
            "violation_time_s_mean": float(viol.mean()) if n else math.nan,
            "response_time_s": float(np.nanmean(resp)) if n else math.nan,
            # closeness and smoothness (issue 14): means over the runs, and the median run's
            # tick-to-tick command jump p99
            "margin_over_d_min_m": _nanmean(margin),
            "vertical_speed_std_mps": _nanmean(vz_std),
            "safe_cmd_jump_p99_mps_median": _nanmedian(jump99),
            "min_distances": mins.tolist(),
        }
    return summary


def _montecarlo_job(args: argparse.Namespace, seed: int, source: str, mode: str) -> Job:
    """``--targets 3d`` (default): a seeded 3-D erratic target from the falsifier's track
    family (any start from 70° below to 80° above, dives, charges, orbits, zigzags; inside
    the bounds by construction); ``level``: the ``--scenario`` (``erratic``: 5-15 m band)."""
    kw: dict[str, Any] = {
        **_common_kwargs(args),
        "source": source,
        "mode": mode,
        "alpha": args.alpha,
        "seed": seed,
    }
    scenario = args.scenario
    if args.targets is TargetFamily.THREE_D and args.track is None:
        from services.lockstep.falsify import random_track

        scenario = "replay"
        kw["trajectory"] = random_track(seed, duration_s=args.target_duration)
        kw.setdefault("duration_s", args.target_duration + 3.0)  # flight + its stop
    kw["replay_check"] = args.replay_check
    return Job(f"seed{seed}-{source}-{mode}", scenario, kw)


def sweep_montecarlo(args: argparse.Namespace) -> int:
    from services.lockstep import tables

    jobs = [
        _montecarlo_job(args, seed, source, mode)
        for seed in range(args.seed, args.seed + args.runs)
        for source in args.sources
        for mode in args.modes
    ]
    wall0 = time.perf_counter()
    results = _run(args, jobs)
    wall_s = time.perf_counter() - wall0
    summary = summarise_montecarlo(results, args.d_min)
    headers = [
        "mode/source",
        "scored",
        "target out of bounds",
        "violation rate",
        "λ_min min (m)",
        "λ_min p5",
        "λ_min p50",
        "λ_mean (m)",
        "λ_mean − d_follow (m)",
        "t(λ<d) mean (s)",
        "response (s)",
        "λ − d_min mean (m)",
        "vz std (m/s)",
        "median run's cmd jump p99 (m/s)",
    ]
    rows = [
        [
            key,
            str(s["scored"]),
            str(s["target_out_of_bounds"]),
            tables.fmt(s["violation_rate"]),
            tables.fmt(s["min_distance_min"]),
            tables.fmt(s["min_distance_p5"]),
            tables.fmt(s["min_distance_p50"]),
            tables.fmt(s["mean_distance"]),
            tables.fmt(s["tracking_closeness_m"]),
            tables.fmt(s["violation_time_s_mean"]),
            tables.fmt(s["response_time_s"], 4),
            tables.fmt(s["margin_over_d_min_m"]),
            tables.fmt(s["vertical_speed_std_mps"]),
            tables.fmt(s["safe_cmd_jump_p99_mps_median"]),
        ]
        for key, s in summary.items()
    ]
    out: Path = args.out
    images = [
        tables.plot_min_distance_histogram(
            {k: s["min_distances"] for k, s in summary.items()},
            args.d_min,
            out / "montecarlo_min_distance.png",
        )
    ]
    d_follow = NominalConfig().d_follow_m
    notes = [
        (
            f"Targets: seeded 3-D erratic tracks of {args.target_duration:g} s and a stop"
            if args.targets is TargetFamily.THREE_D and args.track is None
            else f"Scenario {args.scenario}"
        )
        + f", {args.runs} seeds from {args.seed}, α {args.alpha}, "
        f"d_min {args.d_min} m, nominal law '{args.law}' (d_follow {d_follow} m). Violation "
        "rate: share of scored runs with any λ < d_min. Runs whose target broke its stated "
        "speed/acceleration/jerk bounds are listed as 'target out of bounds' and not scored.",
    ]
    payload = {"summary": summary, "table": {"headers": headers, "rows": rows}}
    return _finish(
        args,
        "montecarlo",
        results,
        wall_s,
        payload,
        "Monte Carlo over erratic targets",
        [("Per mode and source", headers, rows)],
        notes,
        images,
    )
