"""Bench ``lockstep``: simulated s per wall s of ``services.lockstep.scenario.run_scenario``.

Each (scenario, mode) is run ``--repeat`` times, interleaved, after ``--warmup`` untimed runs;
wall time is taken around the call. The baseline (measured in the same run, interleaved) is
the first scenario in ``paper`` mode (or the first mode given); the absolute reference is real
time (1 sim-s per wall-s: the distributed stack can only run at 1×). ``--profile`` cProfiles
one extra run (first scenario, ``aware``) and reports where the wall time goes.
"""

from __future__ import annotations

import cProfile
import io
import pstats
import time
from pathlib import Path
from typing import Any


def _import_run_scenario() -> Any:
    try:
        from services.lockstep.scenario import run_scenario
    except ImportError as exc:
        raise RuntimeError(f"services.lockstep.scenario.run_scenario is missing: {exc}") from None
    return run_scenario


def _profile(run_scenario: Any, scenario: str, mode: str) -> dict[str, Any]:
    prof = cProfile.Profile()
    prof.enable()
    res = run_scenario(scenario, mode=mode, seed=0)
    prof.disable()
    st = pstats.Stats(prof)
    total = max(st.total_tt, 1e-9)  # type: ignore[attr-defined]
    rows = []
    for (file, line, func), (_cc, nc, tt, ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        rows.append({"function": f"{Path(file).name}:{line}({func})", "calls": nc,
                     "tottime_s": tt, "cumtime_s": ct, "cum_share": ct / total})
    top_cum = sorted(rows, key=lambda r: -r["cumtime_s"])[:25]
    top_tot = sorted(rows, key=lambda r: -r["tottime_s"])[:15]
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(30)
    shares: dict[str, float] = {}
    for (file, _line, _func), (_cc, _nc, tt, _ct, _callers) in st.stats.items():  # type: ignore[attr-defined]
        comp = _component(file)
        shares[comp] = shares.get(comp, 0.0) + tt / total
    stages = {}
    for name, file_end, func in _STAGES:
        stages[name] = sum(ct for (f, _l, fn), (_cc, _nc, _tt, ct, _c) in st.stats.items()  # type: ignore[attr-defined]
                           if f.endswith(file_end) and fn == func) / total
    stages["the rest (loop, records, metrics)"] = max(0.0, 1.0 - sum(stages.values()))
    return {"scenario": scenario, "mode": mode, "profiled_wall_s": total,
            "sim_s": res.metrics.get("sim_s"), "top_cumulative": top_cum,
            "top_tottime": top_tot, "component_share": dict(sorted(shares.items(),
                                                                   key=lambda kv: -kv[1])),
            "stage_share": stages, "text": buf.getvalue()[-12000:]}


# Cumulative time of each pipeline stage's entry point (they do not nest in each other).
_STAGES = (
    ("safety filter (FilterNode.step)", "safety_filter/node.py", "step"),
    ("tracker add (Kalman update + replay)", "tracker/kalman.py", "add"),
    ("tracker predict_to", "tracker/kalman.py", "predict_to"),
    ("sensing model measure", "localisation/sensing.py", "measure"),
    ("nominal law", "tracker/nominal.py", "nominal_command"),
    ("vehicle step", "sim/vehicle.py", "step"),
    ("vehicle estimate", "sim/vehicle.py", "estimate"),
    ("vehicle state", "sim/vehicle.py", "state"),
    ("target trajectory", "sim/trajectories.py", "sample"),
    ("bridge gate", "mavlink_bridge/core.py", "gate"),
)


# Self time (cProfile tottime) grouped by where the code lives: numpy/pydantic time is charged
# to the library, not to the caller; ``component_share`` sums to 1.
_COMPONENTS = (
    ("services/sim/vehicle", "vehicle model"),
    ("services/safety_filter/", "safety filter (cbf, node)"),
    ("services/tracker/", "tracker (kalman, nominal)"),
    ("services/localisation/", "sensing model"),
    ("services/sim/trajectories", "target trajectory"),
    ("services/mavlink_bridge/", "bridge gate"),
    ("services/lockstep/", "lock-step loop"),
    ("services/run/", "metrics"),
    ("/pydantic", "pydantic (message construction)"),
    ("/numpy/", "numpy (python-level wrappers)"),
    ("/piqp", "piqp"),
)


def _component(file: str) -> str:
    f = file.replace("\\", "/")
    for needle, name in _COMPONENTS:
        if needle in f:
            return name
    if f.startswith("~") or f.startswith("<"):
        return "builtins / C (numpy kernels, math, ...)"
    return "other python"


def run(*, scenarios: list[str], modes: list[str], repeat: int, warmup: int, profile: bool,
        out_dir: Path) -> dict[str, Any]:
    from services.bench.common import ratio_summary, stats

    run_scenario = _import_run_scenario()
    keys = [(s, m) for s in scenarios for m in modes]
    for s, m in keys[:1] * max(0, warmup):  # imports, caches, first piqp setup
        run_scenario(s, mode=m, seed=0)
    reps: dict[tuple[str, str], list[list[float]]] = {k: [] for k in keys}
    sim_s: dict[tuple[str, str], float] = {}
    walls: dict[tuple[str, str], list[float]] = {k: [] for k in keys}
    # CPU time of this process too: on a shared machine wall time includes waiting for a core.
    cpus: dict[tuple[str, str], list[float]] = {k: [] for k in keys}
    extra: dict[tuple[str, str], dict[str, Any]] = {}
    for _ in range(repeat):
        for k in keys:
            t0, c0 = time.perf_counter(), time.process_time()
            res = run_scenario(k[0], mode=k[1], seed=0)
            wall = time.perf_counter() - t0
            cpus[k].append(time.process_time() - c0)
            sim = float(res.metrics.get("sim_s", 0.0))
            sim_s[k] = sim
            walls[k].append(wall)
            # sim-s per wall-s as one "sample"; ratios use the inverse (wall per sim-s)
            reps[k].append([wall / sim if sim > 0 else float("nan")])
            qp = res.metrics.get("qp_solve_us", {})
            extra[k] = {"qp_solve_us": qp,
                        "filter_ticks": sum(res.metrics.get("filter_status_counts", {}).values()),
                        "filter_status_counts": res.metrics.get("filter_status_counts")}
    base = keys[0]
    base_key = next(((s, m) for s, m in keys if m == "paper"), base)
    cases = []
    for k in keys:
        spw = [sim_s[k] / w for w in walls[k]]
        r = ratio_summary(reps[base_key], reps[k])  # baseline wall/sim over this wall/sim
        cases.append({
            "name": f"{k[0]}/{k[1]}", "scenario": k[0], "mode": k[1], "sim_s": sim_s[k],
            "unit": "sim_s_per_wall_s", **stats(spw),
            "wall_s": stats(walls[k]),
            "sim_s_per_cpu_s": stats([sim_s[k] / c for c in cpus[k] if c > 0]),
            "ratio_to_baseline": r["ratio_p50"], "ratio_range": r["ratio_p50_range"],
            **extra[k],
        })
    doc: dict[str, Any] = {
        "baseline": f"{base_key[0]}/{base_key[1]} (and real time = 1)",
        "params": {"scenarios": scenarios, "modes": modes, "repeat": repeat, "warmup": warmup},
        "cases": cases,
    }
    if profile:
        doc["profile"] = _profile(run_scenario, scenarios[0],
                                  "aware" if "aware" in modes else modes[0])
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "profile.txt").write_text(doc["profile"]["text"])
    return doc


def summary(doc: dict[str, Any]) -> str:
    p = doc.get("profile")
    if not p:
        return ""
    lines = [f"cProfile of {p['scenario']}/{p['mode']} ({p['profiled_wall_s']:.1f} s profiled "
             f"wall for {p['sim_s']:.0f} sim-s), top cumulative:"]
    for r in p["top_cumulative"][:15]:
        lines.append(f"  {r['cum_share'] * 100:5.1f}%  {r['calls']:>8}  {r['function']}")
    lines.append("cumulative time by pipeline stage:")
    for name, share in p.get("stage_share", {}).items():
        lines.append(f"  {share * 100:5.1f}%  {name}")
    lines.append("self time by component:")
    for name, share in p.get("component_share", {}).items():
        lines.append(f"  {share * 100:5.1f}%  {name}")
    return "\n".join(lines)


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["case", "sim s", "sim-s/wall-s p50", "min", "max", "sim-s/cpu-s p50",
               "wall s p50", "× baseline speed [range]", "filter ticks", "qp solve p50 µs"]
    rows = []
    for c in doc["cases"]:
        lo, hi = c["ratio_range"]
        rows.append([c["name"], c["sim_s"], c["p50"], c["min"], c["max"],
                     (c.get("sim_s_per_cpu_s") or {}).get("p50"), c["wall_s"]["p50"],
                     f"{c['ratio_to_baseline']:.2f} [{lo:.2f}–{hi:.2f}]", str(c["filter_ticks"]),
                     (c.get("qp_solve_us") or {}).get("p50")])
    return headers, rows
