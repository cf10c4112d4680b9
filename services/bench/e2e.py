"""Bench ``e2e``: localisation sample → tracker → filter → bridge → MAVLink setpoint.

One ``safefollow run --scenario forward --source mocap --filter-rate R --no-land --quiet`` per
rate and pipeline trigger, every service its own process: ``measurement``, the services'
defaults (a pose runs the tracker, a track the filter, a command the bridge, at once; the
rates are deadlines), and ``clock``, the fixed-rate loops they replaced (``--config`` with
``[tracker] trigger``, ``[safety_filter.filter] trigger`` and ``[mavlink_bridge] trigger``),
run interleaved so that the before/after is measured on the same machine state. From each
run: ``metrics.json`` (``e2e_latency_ms``, measured by the bridge as setpoint send time − stamp
of the localisation sample the command rests on, and ``commands.safe_command_max_gap_ms``) and,
from ``recording.mcap``, the last ``ServiceStatus`` counters of every service (the filter's
``ticks.missed``).

Baseline, measured in the same invocation: the one-way hop p50 of ``bench hop`` (read from
``--hop-json``, or measured now) × 3 hops, plus the mocap latency and the pipeline's tick
periods. A stage that runs on a clock makes a sample wait for its next tick (with ``clock``:
the tracker, the filter, the bridge at 20 Hz); an event-driven stage adds no wait.
The model gives the floor (hops + sensor latency), the mean with uniformly random phases (half
of every clocked period) and the worst case (every clocked period in full).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
TRACKER_RATE_HZ = 50.0  # deploy/compose.yaml runs the tracker at its default rate
BRIDGE_RATE_HZ = 20.0  # BridgeConfig.setpoint_rate_hz
MOCAP_RATE_HZ = 120.0
MOCAP_LATENCY_S = 0.005  # mean; sensing.default_config("mocap")
HOPS = 3  # localisation → tracker → filter → bridge


def _mocap() -> tuple[float, float]:
    try:
        from services.localisation.sensing import default_config

        c = default_config("mocap")
        return float(c.rate_hz), float(c.latency_mean_s)
    except Exception:  # fall back to the paper's Table II figures (docs/paper.md)
        return MOCAP_RATE_HZ, MOCAP_LATENCY_S


def _hop_us(hop_json: Path) -> tuple[float, float, str]:
    """(codec one-way p50, p99) in µs and where it came from."""
    if hop_json.is_file():
        doc = json.loads(hop_json.read_text())
        codec = next(c for c in doc["cases"] if c["name"] == "codec")
        return float(codec["p50"]), float(codec["p99"]), str(hop_json)
    from services.bench import hop

    doc = hop.run(n=300, repeat=1, warmup=50)
    codec = next(c for c in doc["cases"] if c["name"] == "codec")
    return float(codec["p50"]), float(codec["p99"]), "measured now (bench hop --n 300)"


def model_ms(rate_hz: float, hop_us: float, trigger: str = "clock") -> dict[str, float]:
    _, m_lat = _mocap()
    floor = m_lat * 1e3 + HOPS * hop_us / 1e3
    # the clocked stages a sample may wait for (none in the event-driven pipeline)
    periods = (
        [1e3 / TRACKER_RATE_HZ, 1e3 / rate_hz, 1e3 / BRIDGE_RATE_HZ] if trigger == "clock" else []
    )
    return {
        "floor": floor,
        "sum_of_hops": HOPS * hop_us / 1e3,
        "sum_of_periods": sum(periods),
        "mean_random_phase": floor + sum(periods) / 2,
        "worst": floor + sum(periods),
    }


# The whole pipeline's triggers: the services' defaults, or every stage on its clock.
_PIPELINE_CONFIG = {
    "measurement": "",
    "clock": '[tracker]\ntrigger = "clock"\n[safety_filter.filter]\ntrigger = "clock"\n'
             '[mavlink_bridge]\ntrigger = "clock"\n',
}


# Where a sample's time goes on its way to the autopilot, per command, from the recording.
STAGES = (
    "sensor latency (the model)",  # pose stamp -> the adapter sends it
    "pose sent -> track stamped (hop, tracker)",
    "track stamped -> filter step starts (hop, nominal wait)",
    "filter step (solve_time_us)",
)


def stage_breakdown(path: Path) -> dict[str, dict[str, float]]:
    """p50/p99 (ms) of each of STAGES over the run's commands, each traced back through its
    track (``track_seq``) to the target's pose it rests on (``newest_measurement_stamp``: the
    tracker copies the pose's stamp, so the float matches exactly), and ``matched``: how many
    of the commands could be traced (one before its track's recording cannot)."""
    from schemas import PoseEstimate, SafeCommand, TrackState
    from services.run.recorder import read_recording

    poses: dict[tuple[str, str, float], PoseEstimate] = {}
    tracks: dict[int, TrackState] = {}
    samples: list[tuple[float, ...]] = []
    commands = 0
    for rec in read_recording(path):
        m = rec.message
        if isinstance(m, PoseEstimate) and m.sent_at is not None:
            poses[(m.vehicle, m.source, m.stamp)] = m
        elif isinstance(m, TrackState):
            tracks[m.seq] = m
        elif isinstance(m, SafeCommand) and m.track_seq is not None:
            commands += 1
            track = tracks.get(m.track_seq)
            pose = (poses.get((track.target, track.source, track.newest_measurement_stamp))
                    if track else None)
            if track is None or pose is None:  # (only poses with sent_at are kept)
                continue
            samples.append((pose.sent_at - pose.stamp, track.stamp - pose.sent_at,
                            m.stamp - track.stamp, m.solve_time_us * 1e-6))
    if not samples:
        return {"matched": {"commands": float(commands), "traced": 0.0}}
    import numpy as np

    a = np.asarray(samples) * 1e3
    out = {name: {"p50": float(np.percentile(a[:, i], 50)),
                  "p99": float(np.percentile(a[:, i], 99))} for i, name in enumerate(STAGES)}
    out["matched"] = {"commands": float(commands), "traced": float(len(samples))}
    return out


def _statuses(path: Path) -> dict[str, dict[str, int]]:
    from schemas import ServiceStatus
    from services.run.recorder import read_recording

    last: dict[str, dict[str, int]] = {}
    if not path.is_file():
        return last
    try:
        for rec in read_recording(path):
            if isinstance(rec.message, ServiceStatus):
                last[rec.message.service] = dict(rec.message.counters)
    except Exception as exc:  # e.g. a recording from another schema version: keep the rest
        last["_error"] = {f"{type(exc).__name__}: {str(exc)[:200]}": 1}
    return last


def run(*, rates: list[float], out_dir: Path, hop_json: Path, timeout_s: float,
        triggers: list[str] | None = None) -> dict[str, Any]:
    hop_p50, hop_p99, hop_src = _hop_us(hop_json)
    results = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for rate, trigger in [(r, t) for r in rates for t in (triggers or ["measurement"])]:
        run_dir = out_dir / f"rate-{rate:g}-{trigger}"
        config = (out_dir / f"pipeline-{trigger}.toml").resolve()
        config.write_text(_PIPELINE_CONFIG[trigger])
        cmd = [sys.executable, "-m", "services.cli", "run", "--scenario", "forward",
               "--source", "mocap", "--filter-rate", f"{rate:g}", "--no-land", "--quiet",
               "--config", str(config), "--out", str(run_dir)]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True,
                                  timeout=timeout_s)
            rc, tail = proc.returncode, (proc.stdout + proc.stderr)[-2000:]
        except subprocess.TimeoutExpired:
            rc, tail = -1, "timeout"
        wall = time.perf_counter() - t0
        entry: dict[str, Any] = {"rate_hz": rate, "tracker_trigger": trigger, "rc": rc,
                                 "wall_s": wall, "out": str(run_dir),
                                 "model_ms": model_ms(rate, hop_p50, trigger)}
        mpath = run_dir / "metrics.json"
        if mpath.is_file():
            m = json.loads(mpath.read_text())
            entry["e2e_latency_ms"] = m.get("e2e_latency_ms")
            entry["safe_command_max_gap_ms"] = m.get("commands", {}).get(
                "safe_command_max_gap_ms")
            entry["by_status"] = m.get("commands", {}).get("by_status")
            entry["min_distance"] = m.get("min_distance")
        else:
            entry["error"] = tail
        st = _statuses(run_dir / "recording.mcap")
        entry["counters"] = st
        try:
            entry["stages_ms"] = stage_breakdown(run_dir / "recording.mcap")
        except Exception as exc:  # a broken recording: the figures above still stand
            entry["stages_ms"] = {"_error": {f"{type(exc).__name__}: {exc}"[:200]: 0.0}}
        hold = st.get("mavlink-bridge", {})
        if "cmd_hold_p50_us" in hold and STAGES[0] in entry["stages_ms"]:
            entry["stages_ms"]["bridge: command in -> setpoint out"] = {
                "p50": hold["cmd_hold_p50_us"] / 1e3, "p99": hold["cmd_hold_p99_us"] / 1e3}
        flt = st.get("safety-filter", {})
        entry["filter_ticks_missed"] = int(flt.get("ticks.missed", 0)) if st else None
        entry["tracker_ticks_missed"] = int(st.get("tracker", {}).get("ticks.missed", 0))
        entry["bridge_ticks_missed"] = int(st.get("mavlink-bridge", {}).get("ticks.missed", 0))
        entry["sim_ticks_missed"] = int(st.get("sim", {}).get("ticks.missed", 0))
        p50 = (entry.get("e2e_latency_ms") or {}).get("p50")
        entry["ratio_p50_to_hops"] = None if p50 is None else p50 / (HOPS * hop_p50 / 1e3)
        entry["ratio_p50_to_mean_model"] = (
            None if p50 is None else p50 / entry["model_ms"]["mean_random_phase"])
        results.append(entry)
    for r in results:  # the same rate's clock-triggered run is this one's "before"
        before = next((b for b in results if b["rate_hz"] == r["rate_hz"]
                       and b["tracker_trigger"] == "clock"), None)
        p50 = (r.get("e2e_latency_ms") or {}).get("p50")
        b50 = ((before or {}).get("e2e_latency_ms") or {}).get("p50")
        r["ratio_p50_to_clock_tracker"] = None if p50 is None or not b50 else p50 / b50
    ok = [r["rate_hz"] for r in results if r.get("filter_ticks_missed") == 0 and r["rc"] == 0]
    doc = {
        "baseline": f"{HOPS} × bench hop codec one-way p50 + mocap latency + tick periods",
        "hop_one_way_us": {"p50": hop_p50, "p99": hop_p99, "source": hop_src},
        "tracker_rate_hz": TRACKER_RATE_HZ,
        "bridge_rate_hz": BRIDGE_RATE_HZ,
        "highest_rate_no_missed_tick": max(ok) if ok else None,
        "cases": results,
    }
    _plot(doc, out_dir)
    return doc


def _plot(doc: dict[str, Any], out_dir: Path) -> None:
    rows = [r for r in doc["cases"] if r.get("e2e_latency_ms")]
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for trigger in dict.fromkeys(r.get("tracker_trigger", "clock") for r in rows):
        sel = [r for r in rows if r.get("tracker_trigger", "clock") == trigger]
        x = [r["rate_hz"] for r in sel]
        for key, style in (("p50", "o-"), ("p99", "s-")):
            ax.plot(x, [r["e2e_latency_ms"][key] for r in sel], style,
                    label=f"tracker {trigger}: measured {key}")
        ax.plot(x, [r["model_ms"]["mean_random_phase"] for r in sel], "--",
                label=f"tracker {trigger}: model, hops + latency + ½ clocked periods")
    x = [r["rate_hz"] for r in rows]
    ax.plot(x, [r["model_ms"]["floor"] for r in rows], "k:", label="floor: 3 hops + latency")
    ax.set_xlabel("filter rate (Hz)")
    ax.set_ylabel("e2e latency (ms)")
    ax.set_title("sample → setpoint latency vs filter rate")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out_dir / "e2e_latency_vs_rate.png", dpi=120)
    plt.close(fig)


def summary(doc: dict[str, Any]) -> str:
    h = doc["hop_one_way_us"]
    lines = [f"hop one-way p50 {h['p50']:.0f} µs ({h['source']}); highest filter rate with no "
             f"missed filter tick: {doc['highest_rate_no_missed_tick']}"]
    for r in doc["cases"]:
        stages = {k: v for k, v in (r.get("stages_ms") or {}).items()
                  if not k.startswith("_") and k != "matched"}
        e2e_p50 = (r.get("e2e_latency_ms") or {}).get("p50")
        if STAGES[0] not in stages or e2e_p50 is None:
            continue
        n = r["stages_ms"]["matched"]
        lines.append(f"\nwhere the time goes, {r['rate_hz']:g} Hz {r['tracker_trigger']} "
                     f"(p50 / p99 ms, per command; {n['traced']:.0f} of {n['commands']:.0f} "
                     "traced to their pose):")
        lines += [f"  {name:<58} {v['p50']:6.2f} / {v['p99']:6.2f}" for name, v in stages.items()]
        rest = e2e_p50 - sum(v["p50"] for v in stages.values())
        lines.append(f"  {'rest: filter publish, sign, hop, verify (e2e p50 - the p50s)':<58} "
                     f"{rest:6.2f}")
    return "\n".join(lines)


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["filter Hz", "tracker", "e2e p50 ms", "p99", "max", "model mean ms", "floor ms",
               "×model", "×3 hops", "×clock tracker", "cmd max gap ms", "filter missed",
               "sim missed", "rc"]
    rows = []
    for r in doc["cases"]:
        e = r.get("e2e_latency_ms") or {}
        rows.append([f"{r['rate_hz']:g}", r.get("tracker_trigger", "clock"), e.get("p50"),
                     e.get("p99"), e.get("max"),
                     r["model_ms"]["mean_random_phase"], r["model_ms"]["floor"],
                     r.get("ratio_p50_to_mean_model"), r.get("ratio_p50_to_hops"),
                     r.get("ratio_p50_to_clock_tracker"),
                     r.get("safe_command_max_gap_ms"), str(r.get("filter_ticks_missed")),
                     str(r.get("sim_ticks_missed")), str(r["rc"])])
    return headers, rows
