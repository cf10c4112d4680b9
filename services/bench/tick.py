"""Bench ``tick``: the robust filter's tick on inputs recorded from real lock-step flights.

``bench qp`` times one fixed geometry; this one times the ticks a follower really sees. It flies
the scenarios in lock-step (robust mode, follow law), records every ``SafetyFilter.filter`` call's
configuration and inputs, then replays each flight through a fresh filter, in order (the filter
has memory: the dead-time history, the last escape, the carried correction), timing every call.
Baseline, interleaved in every repetition: the closed-form half-space projection of one row, as
in ``bench qp``.

``outputs_sha256`` digests every replayed result (command, status, active rows, certificate,
escape) bit for bit: two implementations that give the same digest on the same recording made
the same decisions with the same numbers.
"""

from __future__ import annotations

import copy
import gc
import hashlib
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.bench.common import fmt, ratio_summary, stats
from services.safety_filter.cbf import FilterResult, SafetyFilter, closed_form_projection
from services.safety_filter.config import FilterConfig
from services.safety_filter.filter_types import FilterInputs

SCENARIOS = ("forward", "backward", "turns", "erratic")
SOURCES = ("mocap", "gps", "uips")


@dataclass
class Flight:
    """One filter's recorded calls: its configuration and its inputs in order."""

    scenario: str
    source: str
    config: FilterConfig
    inputs: list[FilterInputs]


@contextmanager
def _recording(calls: list[tuple[int, FilterConfig, FilterInputs]]) -> Iterator[None]:
    original = SafetyFilter.filter

    def record(self: SafetyFilter, inputs: FilterInputs) -> FilterResult:
        calls.append((id(self), copy.deepcopy(self.config), copy.deepcopy(inputs)))
        return original(self, inputs)

    SafetyFilter.filter = record  # type: ignore[method-assign]
    try:
        yield
    finally:
        SafetyFilter.filter = original  # type: ignore[method-assign]


def record(scenarios: Sequence[str], sources: Sequence[str], seed: int = 0) -> list[Flight]:
    """Fly each (scenario, source) in lock-step and keep the filter's calls."""
    from services.lockstep.scenario import run_scenario

    flights: list[Flight] = []
    for source in sources:
        for scenario in scenarios:
            calls: list[tuple[int, FilterConfig, FilterInputs]] = []
            with _recording(calls):
                run_scenario(scenario, source=source, mode="robust", seed=seed,
                             replay_check=False)
            by_filter: dict[int, Flight] = {}
            for fid, config, inputs in calls:
                by_filter.setdefault(fid, Flight(scenario, source, config, [])).inputs.append(
                    inputs
                )
            flights.extend(by_filter.values())
    return flights


def _digest(h: Any, r: FilterResult) -> None:
    esc = b"-" if r.escape_ned is None else np.asarray(r.escape_ned, dtype=float).tobytes()
    h.update(np.asarray(r.u_safe_ned_mps, dtype=float).tobytes())
    h.update(np.array([r.h_m, r.certificate_m, r.cbf_margin_mps], dtype=float).tobytes())
    h.update(f"{r.status}|{','.join(r.active_constraints)}|{r.barrier_satisfied}|".encode())
    h.update(esc)


def replay(flight: Flight, digest: Any | None = None) -> tuple[np.ndarray, Counter[str]]:
    """Every call's wall time (µs) through a fresh filter, and the statuses it returned."""
    f = SafetyFilter(flight.config)
    times = np.empty(len(flight.inputs))
    statuses: Counter[str] = Counter()
    for i, inputs in enumerate(flight.inputs):
        t0 = time.perf_counter()
        r = f.filter(inputs)
        times[i] = (time.perf_counter() - t0) * 1e6
        statuses[str(r.status)] += 1
        if digest is not None:
            _digest(digest, r)
    return times, statuses


def _floor_samples(n: int) -> np.ndarray:
    a, b, u = np.array([1.0, 0.0, 0.0]), 2.0, np.array([8.0, 1.0, 0.0])
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        closed_form_projection(a, b, u)
        out[i] = (time.perf_counter() - t0) * 1e6
    return out


def run(
    *,
    scenarios: Sequence[str] = SCENARIOS,
    sources: Sequence[str] = SOURCES,
    repeat: int = 3,
    seed: int = 0,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    flights = record(scenarios, sources, seed)
    record_s = time.perf_counter() - t0
    for fl in flights:  # warm-up (and numba's first compile, if any) outside the timing
        replay(Flight(fl.scenario, fl.source, fl.config, fl.inputs[:50]))
    floor_reps: list[np.ndarray] = []
    case_reps: dict[str, list[np.ndarray]] = {s: [] for s in (*sources, "all")}
    statuses: Counter[str] = Counter()
    digests: set[str] = set()
    cpu_per_tick_us: list[float] = []
    for _ in range(repeat):
        gc.collect()
        h = hashlib.sha256()
        rep: dict[str, list[np.ndarray]] = {s: [] for s in sources}
        c0 = time.process_time()
        n_ticks = 0
        for fl in flights:
            floor_reps.append(_floor_samples(200))  # interleaved with the flights
            times, st = replay(fl, h)
            rep[fl.source].append(times)
            statuses.update(st)
            n_ticks += times.size
        cpu_per_tick_us.append((time.process_time() - c0) / n_ticks * 1e6)
        digests.add(h.hexdigest())
        for s in sources:
            case_reps[s].append(np.concatenate(rep[s]))
        case_reps["all"].append(np.concatenate([case_reps[s][-1] for s in sources]))
    # one floor sample set per repetition: the flights' floors of that repetition pooled
    per_rep = len(flights)
    floor_by_rep = [
        np.concatenate(floor_reps[i * per_rep:(i + 1) * per_rep]) for i in range(repeat)
    ]
    cases = []
    for name, reps in case_reps.items():
        pooled = np.concatenate(reps)
        cases.append({
            "name": name,
            "ticks_per_rep": int(reps[0].size),
            **stats(pooled),
            "p90": float(np.percentile(pooled, 90)),
            **ratio_summary(reps, floor_by_rep),
        })
    return {
        "baseline": "closed_form_projection of one row, interleaved",
        "scenarios": list(scenarios),
        "sources": list(sources),
        "seed": seed,
        "repeat": repeat,
        "record_s": record_s,
        "floor_us": stats(np.concatenate(floor_by_rep)),
        "cases": cases,
        "cpu_per_tick_us": cpu_per_tick_us,
        "statuses": dict(statuses),
        "outputs_sha256": sorted(digests),
        "deterministic": len(digests) == 1,
    }


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["source", "ticks", "p50 µs", "p90 µs", "p99 µs", "max µs", "×floor p50 [range]"]
    rows = []
    for c in doc["cases"]:
        lo, hi = c["ratio_p50_range"]
        rows.append([
            c["name"], c["ticks_per_rep"], fmt(c["p50"]), fmt(c["p90"]),
            fmt(c["p99"]), fmt(c["max"]), f"{fmt(c['ratio_p50'])} [{fmt(lo)}–{fmt(hi)}]",
        ])
    return headers, rows


def summary(doc: dict[str, Any]) -> str:
    cpu = ", ".join(f"{x:.0f}" for x in doc["cpu_per_tick_us"])
    st = ", ".join(f"{k} {v}" for k, v in sorted(doc["statuses"].items()))
    same = "the same in every repetition" if doc["deterministic"] else "DIFFERED per repetition"
    return (
        f"floor (closed form) p50 {fmt(doc['floor_us']['p50'], 2)} µs; "
        f"CPU per tick per repetition: {cpu} µs\n"
        f"statuses: {st}\n"
        f"outputs_sha256 {doc['outputs_sha256'][0][:16]}… ({same})"
    )
