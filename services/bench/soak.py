"""``bench soak --minutes N``: one follower/target pair (the ``bench scale`` stack: router,
sim, mocap localisation, tracker, robust safety filter, bridge, each its own process) flown for
N minutes, sampled every ``--sample`` seconds: each process's resident memory (VmRSS) and CPU,
the filter's and the bridge's missed deadlines, and the bridge's end-to-end latency p50/p99
(its own figure over its last 20 000 setpoints, ~3 min at 120 Hz). Not in CI: it is the
long-run check that nothing grows or degrades. Baseline: the first sample of the same run (a
leak is RSS growing from it; a degradation is p99 growing from it).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from services.bench.scale import PairStack, _cpu_s


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _sample(stack: PairStack, cpu0: dict[str, float], t0: float) -> dict[str, Any]:
    st = stack.statuses()
    bridge = next((s for (svc, _), s in st.items() if svc == "mavlink-bridge"), None)
    flt = next((s for (svc, _), s in st.items() if svc == "safety-filter"), None)
    wall = max(time.monotonic() - t0, 1e-9)
    return {
        "t_s": wall,
        "rss_mb": {name: _rss_mb(p.pid) for name, p in stack.procs.items()},
        "cpu_cores_mean": {name: (_cpu_s(p.pid) - cpu0[name]) / wall
                           for name, p in stack.procs.items()},
        "alive": sorted(name for name, p in stack.procs.items() if p.poll() is None),
        "filter_missed": int(flt.counters.get("ticks.missed", 0)) if flt else None,
        "bridge_missed": int(bridge.counters.get("ticks.missed", 0)) if bridge else None,
        "bridge_phase": bridge.bridge_phase.value if bridge and bridge.bridge_phase else None,
        "e2e_p50_ms": bridge.counters.get("e2e_latency_p50_us", 0) / 1000 if bridge else None,
        "e2e_p99_ms": bridge.counters.get("e2e_latency_p99_us", 0) / 1000 if bridge else None,
    }


def run(*, minutes: float, sample_s: float, out_dir: Path) -> dict[str, Any]:
    samples: list[dict[str, Any]] = []
    with PairStack(1, out_dir / "logs") as stack:
        pids = {name: p.pid for name, p in stack.procs.items()}
        following = stack.wait_following()
        t0 = time.monotonic()
        cpu0 = {name: _cpu_s(p.pid) for name, p in stack.procs.items()}
        # a sample every sample_s on a fixed schedule from t0, and one at the end
        end_s = 60.0 * minutes
        times = [k * sample_s for k in range(int(end_s // sample_s) + 1)]
        if times[-1] < end_s:
            times.append(end_s)
        for t_s in times:
            time.sleep(max(0.0, t0 + t_s - time.monotonic()))
            s = _sample(stack, cpu0, t0)
            samples.append(s)
            print(f"bench soak: {s['t_s'] / 60:5.1f} min  rss "
                  f"{sum(s['rss_mb'].values()):.0f} MB  e2e p99 {s['e2e_p99_ms']} ms  "
                  f"missed filter {s['filter_missed']}  alive {len(s['alive'])}",
                  file=sys.stderr, flush=True)
    _plot(samples, out_dir)
    first, last = samples[0], samples[-1]
    growth = {name: last["rss_mb"][name] - first["rss_mb"][name] for name in first["rss_mb"]}
    return {
        "baseline": "the first sample of the same run",
        "minutes": minutes, "sample_s": sample_s, "following_at_start": following,
        "pids": pids,
        "samples": samples,
        "rss_growth_mb": growth,
        "rss_growth_mb_per_hour": {k: v / max(last["t_s"], 1e-9) * 3600 for k, v in
                                   growth.items()},
        "processes_alive_at_end": len(last["alive"]), "processes": len(first["rss_mb"]),
        "e2e_p99_ms_first_last": [first["e2e_p99_ms"], last["e2e_p99_ms"]],
        "filter_missed_total": last["filter_missed"],
    }


def _plot(samples: list[dict[str, Any]], out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    t = [s["t_s"] / 60 for s in samples]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for name in samples[0]["rss_mb"]:
        a1.plot(t, [s["rss_mb"][name] for s in samples], label=name)
    a1.set_ylabel("RSS (MB)")
    a1.legend(fontsize=7, ncol=3)
    a1.grid(True, alpha=0.3)
    a2.plot(t, [s["e2e_p50_ms"] for s in samples], "o-", ms=3, label="e2e p50")
    a2.plot(t, [s["e2e_p99_ms"] for s in samples], "s-", ms=3, label="e2e p99")
    a2.set_xlabel("minutes")
    a2.set_ylabel("latency (ms)")
    a2.legend()
    a2.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "soak.png", dpi=110)
    plt.close(fig)


def summary(doc: dict[str, Any]) -> str:
    worst = max(doc["rss_growth_mb_per_hour"].items(), key=lambda kv: kv[1])
    return (f"{doc['minutes']:g} min: {doc['processes_alive_at_end']}/{doc['processes']} "
            f"processes alive; largest RSS growth {worst[0]} {worst[1]:+.1f} MB/h; e2e p99 "
            f"{doc['e2e_p99_ms_first_last'][0]} -> {doc['e2e_p99_ms_first_last'][1]} ms; "
            f"filter missed deadlines {doc['filter_missed_total']}")


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["minute", "RSS total MB", "RSS filter MB", "RSS bridge MB", "e2e p50 ms",
               "e2e p99 ms", "filter missed", "bridge missed", "alive"]
    rows = []
    for s in doc["samples"]:
        rss = s["rss_mb"]
        rows.append([f"{s['t_s'] / 60:.1f}", f"{sum(rss.values()):.0f}",
                     f"{rss.get('filter-0', float('nan')):.1f}",
                     f"{rss.get('bridge-0', float('nan')):.1f}", s["e2e_p50_ms"],
                     s["e2e_p99_ms"], s["filter_missed"], s["bridge_missed"], len(s["alive"])])
    return headers, rows
