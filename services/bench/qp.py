"""Bench ``qp``: one safety-filter tick, piqp warm vs set up anew vs the closed form.

Geometry (NED, metres): follower at 10 m altitude, target 6 m north flying north at 1 m/s,
follower flying north at 3 m/s (robust mode's follower velocity) and a nominal command of
8 m/s north + 1 m/s east, so the target barrier is active in every mode (FILTERED: the solver
runs; UNCHANGED short-circuits and would measure nothing). Each tick's positions get 1 cm of
seeded noise so the ``update`` path sees new data every tick.

Cases (``<path>/<mode>/<rows>``):

* ``closed_form``: :func:`closed_form_projection` of the paper's target row (the baseline),
  ``closed_form+rows``: the same plus building the rows with :func:`barrier_rows`.
* ``warm``: one :class:`SafetyFilter` reused (piqp ``update``), ``cold``: ``reset()`` before each
  tick (piqp ``setup`` each tick).
* ``lim``: the default config (1 barrier + 16-gon xy limit + 2 z limits = 19 rows);
  ``N`` (1, 4, 16, 64): ``limit_shape="none"`` and N barrier rows: the target, other vehicles as
  ``Obstacle`` and (N ≥ 16) the six geofence faces.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import piqp

from services.safety_filter.cbf import (
    FilterConfig,
    FilterInputs,
    Obstacle,
    SafetyFilter,
    barrier_rows,
    closed_form_projection,
    limit_rows,
)

MODES = ("paper", "aware", "robust")
ROW_COUNTS = (1, 4, 16, 64)
GEOFENCE = ((-200.0, -200.0, -120.0), (200.0, 200.0, 0.0))
_PF = np.array([0.0, 0.0, -10.0])
_PT = np.array([6.0, 0.0, -10.0])
_VT = np.array([1.0, 0.0, 0.0])
_VF = np.array([3.0, 0.0, 0.0])
_UDES = np.array([8.0, 1.0, 0.0])


def _obstacles(k: int, rng: np.random.Generator) -> list[Obstacle]:
    """k other vehicles 9–30 m away, hovering or drifting slowly (their rows mostly inactive)."""
    out = []
    for i in range(k):
        d = rng.normal(size=3)
        d[2] *= 0.3
        d /= np.linalg.norm(d)
        p = _PF + d * rng.uniform(9.0, 30.0)
        out.append(Obstacle(p, rng.normal(scale=0.3, size=3), name=f"v{i + 2}"))
    return out


def make_inputs(rows: int, variants: int, seed: int = 1) -> list[FilterInputs]:
    """``variants`` ticks of inputs with ``rows`` barrier rows (target [+ obstacles] [+ fence])."""
    rng = np.random.default_rng(seed)
    fence_rows = 6 if rows >= 16 else 0
    obstacles = _obstacles(rows - 1 - fence_rows, rng)
    out = []
    for _ in range(variants):
        out.append(
            FilterInputs(
                follower_position_ned_m=_PF + rng.normal(scale=0.01, size=3),
                target_position_ned_m=_PT + rng.normal(scale=0.01, size=3),
                target_velocity_ned_mps=_VT + rng.normal(scale=0.01, size=3),
                u_des_ned_mps=_UDES + rng.normal(scale=0.01, size=3),
                obstacles=obstacles,
                follower_velocity_ned_mps=_VF + rng.normal(scale=0.01, size=3),
            )
        )
    return out


def _config(mode: str, rows: int | None) -> FilterConfig:
    if rows is None:  # default limits, no fence
        return FilterConfig(mode=mode)  # type: ignore[arg-type]
    return FilterConfig(
        mode=mode,  # type: ignore[arg-type]
        limit_shape="none",
        geofence_ned_m=GEOFENCE if rows >= 16 else None,
    )


class Case:
    """One measured thing: ``tick(i)`` runs one tick on input variant i."""

    def __init__(self, name: str, tick: Callable[[int], Any], info: dict[str, Any]) -> None:
        self.name = name
        self.tick = tick
        self.info = info
        self.reps: list[list[float]] = []
        self.statuses: dict[str, int] = {}
        self.solve_us: list[float] = []


def build_cases(modes: tuple[str, ...], row_counts: tuple[int, ...], variants: int) -> list[Case]:
    cases: list[Case] = []
    base_inputs = make_inputs(1, variants)
    paper = FilterConfig(mode="paper", limit_shape="none")
    rows0 = [barrier_rows(paper, x)[0] for x in base_inputs]
    ab = [(r.a, r.b, x.u_des_ned_mps) for r, x in zip(rows0, base_inputs, strict=True)]

    def closed(i: int) -> Any:
        a, b, u = ab[i]
        return closed_form_projection(a, b, u)

    def closed_rows(i: int) -> Any:
        x = base_inputs[i]
        r = barrier_rows(paper, x)[0]
        return closed_form_projection(r.a, r.b, x.u_des_ned_mps)

    cases.append(Case("closed_form", closed, {"rows": 1, "path": "closed_form", "mode": "paper"}))
    cases.append(
        Case("closed_form+rows", closed_rows, {"rows": 1, "path": "closed_form", "mode": "paper"})
    )

    def filter_case(name: str, mode: str, rows: int | None, cold: bool) -> Case:
        flt = SafetyFilter(_config(mode, rows))
        inputs = make_inputs(1 if rows is None else rows, variants)
        n_rows = len(barrier_rows(flt.config, inputs[0])) + len(limit_rows(flt.config))
        case = Case(
            name,
            lambda i: None,
            {"rows": n_rows, "path": "cold" if cold else "warm", "mode": mode},
        )

        def tick(i: int) -> Any:
            if cold:
                flt.reset()
            res = flt.filter(inputs[i])
            case.statuses[res.status.value] = case.statuses.get(res.status.value, 0) + 1
            case.solve_us.append(res.solve_time_us)
            return res

        case.tick = tick
        return case

    def piqp_case(name: str, rows: int | None, cold: bool) -> Case:
        """piqp alone on the filter's own G, h (aware mode): the solver's floor."""
        cfg = _config("aware", rows)
        inputs = make_inputs(1 if rows is None else rows, variants)
        lim = limit_rows(cfg)
        P = np.asfortranarray(np.eye(3))
        data = []
        for x in inputs:
            rr = barrier_rows(cfg, x) + lim
            G = np.asfortranarray(np.array([r.a for r in rr], dtype=float))
            data.append((G, np.array([r.b for r in rr], dtype=float), -x.u_des_ned_mps))
        holder: list[Any] = []

        def fresh(i: int) -> Any:
            G, h, c = data[i]
            s = piqp.DenseSolver()
            s.settings.verbose = False
            s.setup(P, c, None, None, G, None, h)
            return s

        def tick(i: int) -> Any:
            if cold or not holder:
                holder[:] = [fresh(i)]
            else:
                G, h, c = data[i]
                holder[0].update(c=c, G=G, h_u=h)
            return holder[0].solve()

        return Case(name, tick, {"rows": len(data[0][1]), "path": "piqp_only", "mode": "aware"})

    cases.append(piqp_case("piqp_only/warm/lim", None, cold=False))
    cases.append(piqp_case("piqp_only/cold/lim", None, cold=True))
    for n in row_counts:
        cases.append(piqp_case(f"piqp_only/warm/{n}", n, cold=False))
    for mode in modes:
        cases.append(filter_case(f"warm/{mode}/lim", mode, None, cold=False))
        cases.append(filter_case(f"cold/{mode}/lim", mode, None, cold=True))
        for n in row_counts:
            cases.append(filter_case(f"warm/{mode}/{n}", mode, n, cold=False))
        if 1 in row_counts:
            cases.append(filter_case(f"cold/{mode}/1", mode, 1, cold=True))
    return cases


def run(
    *,
    n: int,
    repeat: int,
    warmup: int,
    modes: tuple[str, ...] = MODES,
    row_counts: tuple[int, ...] = ROW_COUNTS,
) -> dict[str, Any]:
    """Measure every case ``repeat`` times, ``n`` ticks each, interleaved in blocks."""
    from services.bench.common import ratio_summary, stats

    variants = 64
    cases = build_cases(modes, row_counts, variants)
    for c in cases:  # warm-up: imports, first setup, caches
        for i in range(warmup):
            c.tick(i % variants)
        c.statuses.clear()
        c.solve_us.clear()
    block = max(1, min(50, n))
    perf = time.perf_counter_ns
    for _ in range(repeat):
        gc.collect()
        samples: dict[str, list[float]] = {c.name: [] for c in cases}
        done = 0
        while done < n:
            m = min(block, n - done)
            for c in cases:  # round-robin blocks: load bursts hit every case alike
                s = samples[c.name]
                tick = c.tick
                for j in range(done, done + m):
                    t0 = perf()
                    tick(j % variants)
                    s.append((perf() - t0) / 1e3)
            done += m
        for c in cases:
            c.reps.append(samples[c.name])
    base = cases[0]
    results = []
    for c in cases:
        pooled = [x for r in c.reps for x in r]
        row: dict[str, Any] = {"name": c.name, **c.info, "unit": "us", **stats(pooled)}
        row.update(ratio_summary(c.reps, base.reps))
        row["rep_p50"] = [stats(r)["p50"] for r in c.reps]
        if c.statuses:
            row["statuses"] = dict(c.statuses)
            solved = [s for s in c.solve_us if s > 0]
            row["solver_us_p50"] = stats(solved)["p50"] if solved else 0.0
        results.append(row)
    bd = {f"{mode}/{'lim' if r is None else r}": breakdown(mode, r)
          for mode in modes for r in (None, 64) if r is None or r in row_counts}
    return {
        "baseline": base.name,
        "breakdown_us": bd,
        "params": {"n": n, "repeat": repeat, "warmup": warmup, "modes": list(modes),
                   "row_counts": list(row_counts)},
        "cases": results,
    }


def breakdown(mode: str = "aware", rows: int | None = None, n: int = 2000) -> dict[str, float]:
    """Mean µs of the pieces of one warm tick (private cbf functions; {} if they moved)."""
    try:
        from services.safety_filter import qp
        from services.safety_filter.cbf import FilterStatus
        from services.safety_filter.rows import _barrier_rows_detail
    except ImportError:  # pragma: no cover
        return {}
    try:
        flt = SafetyFilter(_config(mode, rows))
        inputs = make_inputs(1 if rows is None else rows, 64)
        for i in range(200):
            flt.filter(inputs[i % 64])
        cfg = flt.config
        lim = limit_rows(cfg)
        rr = _barrier_rows_detail(cfg, inputs[0])[0] + lim
        G, h = qp._stack(rr)
        u = inputs[0].u_des_ned_mps
        x = flt.filter(inputs[0]).u_safe_ned_mps
        solver = flt._qp.solver
        perf = time.perf_counter_ns

        def mean_us(fn: Callable[[], Any]) -> float:
            t0 = perf()
            for _ in range(n):
                fn()
            return (perf() - t0) / 1e3 / n

        return {
            "tick": mean_us(lambda: flt.filter(inputs[0])),
            "barrier_rows": mean_us(lambda: _barrier_rows_detail(cfg, inputs[0])),
            "stack": mean_us(lambda: qp._stack(rr)),
            "piqp_update+solve": mean_us(
                lambda: (solver.update(c=-u, G=G, h_u=h), solver.solve())
            ),
            "polish": mean_us(lambda: qp._polish(G, h, u, x)),
            "max_violation": mean_us(lambda: qp._max_violation(rr, x)),
            "result": mean_us(
                lambda: flt._result(x, 0.0, FilterStatus.FILTERED, rr, 0.0, 0, True)
            ),
        }
    except Exception as exc:  # private API changed: report, do not fail the bench
        return {"error": f"{type(exc).__name__}: {exc}"}


def table_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    headers = ["case", "rows", "p50 µs", "p99 µs", "max µs", "×closed p50 [range]",
               "piqp solve p50 µs", "status"]
    rows = []
    for c in doc["cases"]:
        lo, hi = c["ratio_p50_range"]
        st = ",".join(f"{k}:{v}" for k, v in c.get("statuses", {}).items()) or "-"
        rows.append([
            c["name"], str(c["rows"]), c["p50"], c["p99"], c["max"],
            f"{c['ratio_p50']:.1f} [{lo:.1f}–{hi:.1f}]", c.get("solver_us_p50"), st,
        ])
    return headers, rows
