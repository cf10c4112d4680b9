"""``safefollow falsify``: an adversary that searches target tracks for the smallest distance.

CMA-ES (the ``cma`` package) over a target-trajectory parameterisation, each candidate flown
through the lock-step core (:func:`services.lockstep.scenario.run_scenario`: sensing, tracker,
nominal law, filter node, bridge gate, PX4-like follower), minimising the run's min λ.

The parameterisation (``TrackParams``, all components of θ are unbounded reals, squashed):

* start geometry: range 6-15 m from the follower, any azimuth, elevation −70..+80° (from
  below to almost straight above);
* ``KNOTS`` velocity targets, one every ``knot_s``, each any 3-D vector of norm ≤ the speed
  bound (squashed ball), plus one "lead" per knot that blends the target toward a pursuit of
  the follower's *start* (a charge) — together they make dives, charges, orbits (rotating
  knots) and zigzags (alternating knots);
* the track itself is built like ``erratic``: a stiff velocity loop toward the current knot,
  its acceleration command clipped to 97 % of the acceleration bound and reached under the
  jerk bound, with a speed guard — so every candidate is inside the configured bounds by
  construction (and checked: a candidate that is not is scored +100 m, never silently).

Outputs in ``--out``: ``worst_track.csv`` (``t_s,north_m,east_m,down_m`` at full precision,
what ``--track`` replays), ``falsify.json`` (summary: worst λ, its θ, bounds seen, history,
budget, wall time), ``falsify_progress.png`` and ``falsify_worst.png``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from schemas.models import LocalisationSource
from services.lockstep.pool import (
    SchedulerUnreachableError,
    engine,
    map_ordered,
    scheduler_address,
    task_key,
)
from services.sim import trajectories

log = logging.getLogger(__name__)

KNOTS = 6
DIM = 3 + 4 * KNOTS  # start (range, azimuth, elevation) + per knot (velocity 3-D, lead)
FAIL_PENALTY_M = 100.0  # objective of a candidate that broke its bounds or failed
STOP_S = 3.0  # after its duration every track brakes to rest within this (s)


class TargetFamily(StrEnum):
    """Which targets a Monte Carlo (or a consistency check) draws."""

    THREE_D = "3d"  # seeded tracks of this module's family: any direction, dives, orbits
    LEVEL = "level"  # a built-in scenario (erratic: the 5-15 m band)


@dataclass(frozen=True)
class Bounds:
    """The target bounds the search stays inside (the filter's assumptions)."""

    speed_mps: float = 4.0
    accel_mps2: float = 3.5
    jerk_mps3: float = 10.0


def _squash(x: float, lo: float, hi: float) -> float:
    return lo + (hi - lo) * 0.5 * (1.0 + math.tanh(x))


def _ball(v: np.ndarray, radius: float) -> np.ndarray:
    """R³ → open ball of ``radius`` (smooth, keeps direction)."""
    n = float(np.linalg.norm(v))
    return v * (radius * math.tanh(n) / n) if n > 1e-12 else np.zeros(3)


def build_track(
    theta: Sequence[float],
    bounds: Bounds = Bounds(),
    *,
    duration_s: float = 8.0,
    dt_s: float = 0.01,
) -> trajectories.GridTrajectory:
    """The target track of θ (length ``DIM``); inside ``bounds`` by construction."""
    th = np.asarray(theta, dtype=float).reshape(DIM)
    if not np.all(np.isfinite(th)):
        raise ValueError("theta must be finite")
    follower = np.array(trajectories.FOLLOWER_START_NED_M, dtype=float)
    rng_m = _squash(th[0], 6.0, 15.0)
    az = math.pi * math.tanh(th[1])
    el = math.radians(_squash(th[2], -70.0, 80.0))  # + above the follower
    start = follower + rng_m * np.array(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)]
    )
    start[2] = min(start[2], -1.0)  # above the ground
    knots = th[3:].reshape(KNOTS, 4)
    knot_s = duration_s / KNOTS
    a_max = 0.97 * bounds.accel_mps2
    v_max = 0.97 * bounds.speed_mps
    da_max = 0.97 * bounds.jerk_mps3 * dt_s
    k_vel = 3.0  # 1/s, velocity loop toward the knot
    tau_acc_s = 0.1
    # The track flies θ for duration_s, then brakes to rest within STOP_S (held after that:
    # a track that ended mid-flight would "stop" its position instantly, out of any bound).
    n = round((duration_s + STOP_S) / dt_s) + 1
    pos = np.zeros((n, 3))
    vel = np.zeros((n, 3))
    acc = np.zeros((n, 3))
    p, v, a = start.copy(), np.zeros(3), np.zeros(3)
    pos[0] = p
    for k in range(n - 1):
        t = k * dt_s
        kn = knots[min(int(t / knot_s), KNOTS - 1)]
        v_knot = _ball(kn[:3], v_max)
        lead = 0.5 * (1.0 + math.tanh(kn[3] - 1.0))  # 0: follow the knot, 1: charge
        to_f = follower - p
        dist = float(np.linalg.norm(to_f))
        charge = to_f / dist * v_max if dist > 1e-6 else np.zeros(3)
        vt = (1.0 - lead) * v_knot + lead * charge
        if t >= duration_s:
            vt = np.zeros(3)  # the stop
        # Keep off the ground: climb once the altitude left is what a descent at this speed
        # needs to stop (v²/2a, plus the jerk-limited build-up of the deceleration) + 1.5 m.
        v_down = max(float(v[2]), 0.0)
        stop_m = v_down * v_down / (2.0 * a_max) + v_down * a_max / bounds.jerk_mps3
        if -p[2] < 1.5 + stop_m:
            vt[2] = min(vt[2], -1.0)
        a_cmd = trajectories._clip_norm(k_vel * (vt - v), a_max)
        speed = float(np.linalg.norm(v))
        if speed > 0.92 * bounds.speed_mps:  # speed guard: no further speeding up
            u = v / speed
            a_cmd = a_cmd - max(float(a_cmd @ u), 0.0) * u - 0.5 * a_max * u
            a_cmd = trajectories._clip_norm(a_cmd, a_max)
        step = (a_cmd - a) * min(1.0, dt_s / tau_acc_s)
        a_next = a + trajectories._clip_norm(step, da_max)
        if k == n - 2:
            a_next = np.zeros(3)  # end at rest (the stop leaves it tiny)
        v_next = v + 0.5 * (a + a_next) * dt_s
        p = p + v * dt_s + (2.0 * a + a_next) * dt_s**2 / 6.0
        v, a = v_next, a_next
        pos[k + 1], vel[k + 1], acc[k + 1] = p, v, a
    b = trajectories.TrajectoryBounds(bounds.speed_mps, bounds.accel_mps2, bounds.jerk_mps3)
    # "replay": the lock-step core starts the follower where every scenario starts it.
    traj = trajectories.GridTrajectory("replay", dt_s, pos, vel, acc, b)
    trajectories._check_grid_bounds(traj, vel, acc, dt_s)  # RuntimeError if not inside
    return traj


def random_track(
    seed: int, bounds: Bounds = Bounds(), *, duration_s: float = 12.0
) -> trajectories.GridTrajectory:
    """A seeded 3-D erratic target from the same family (θ ~ N(0, 1)): the Monte Carlo's."""
    theta = np.random.default_rng([seed & 0xFFFFFFFF, 0x3D]).normal(0.0, 1.0, DIM)
    return build_track(theta, bounds, duration_s=duration_s)


def dive_prior() -> np.ndarray:
    """Where the search starts: a charge from ~60° above at mid range (the geometry the old
    radial barrier lost); σ0 = 1 still reaches every start and every knot."""
    th = np.zeros(DIM)
    th[2] = 1.0  # elevation ≈ 60°
    th[3:].reshape(KNOTS, 4)[:, 3] = 2.0  # lead toward the follower's start: a charge
    return th


@dataclass(frozen=True)
class EvalSpec:
    mode: str
    source: str
    d_min_m: float
    duration_s: float
    seed: int
    bounds: Bounds


def fly(spec: EvalSpec, *, replay_check: bool = False, **track: Any) -> Any:
    """The lock-step flight of one track (``trajectory=`` or ``trajectory_params=``) and its
    stop, as ``spec`` configures it: every evaluation, rerun and replay goes through here.
    The search scores distance only, so it skips the command replay check (a fifth of a
    run's cost); the worst track's rerun checks its commands too."""
    from services.lockstep.scenario import run_scenario  # lazy: worker start-up stays light

    return run_scenario(
        "replay",
        source=spec.source,
        mode=spec.mode,
        seed=spec.seed,
        d_min_m=spec.d_min_m,
        duration_s=spec.duration_s + STOP_S,  # the flight and its stop
        replay_check=replay_check,
        **track,
    )


def evaluate(spec: EvalSpec, theta: Sequence[float]) -> dict[str, Any]:
    """One candidate through the lock-step core: its min λ (or the penalty) and metrics."""
    try:
        traj = build_track(theta, spec.bounds, duration_s=spec.duration_s)
    except (RuntimeError, ValueError) as exc:
        return {"objective": FAIL_PENALTY_M, "error": f"track: {exc}"}
    try:
        r = fly(spec, trajectory=traj)
    except Exception as exc:  # one broken run is reported, not fatal
        log.exception("evaluation failed")
        return {"objective": FAIL_PENALTY_M, "error": f"{type(exc).__name__}: {exc}"}
    m = r.metrics
    if m.get("target_out_of_bounds"):
        return {"objective": FAIL_PENALTY_M, "error": "target out of bounds", "metrics": m}
    keep = (
        "min_distance",
        "mean_distance",
        "violation_time_s",
        "filter_status_counts",
        "target_observed",
        "sim_per_cpu",
        "closeness",
        "smoothness",
    )
    return {"objective": float(m["min_distance"]), "metrics": {k: m.get(k) for k in keep}}


def _evaluate_star(args: tuple[EvalSpec, list[float]]) -> dict[str, Any]:
    return evaluate(*args)


def falsify(
    spec: EvalSpec,
    budget: int,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    seed: int = 0,
    sigma0: float = 1.0,
    popsize: int | None = None,
    progress: bool = True,
    checkpoint: Path | None = None,
) -> dict[str, Any]:
    """CMA-ES over θ for ``budget`` evaluations; the worst (smallest min λ) candidate found.
    Each generation's candidates are evaluated as one batch of Dask tasks (:mod:`.pool`: an
    embedded cluster of ``workers`` processes, or the workers of ``scheduler``), in order.
    ``checkpoint``: after every generation the search so far is written there (JSON + CSV),
    so a long search stopped early still leaves its worst track."""
    import cma
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    x0 = dive_prior() + rng.normal(0.0, 0.3, DIM)
    opts: dict[str, Any] = {
        "seed": int(seed) + 1,  # cma treats 0 as "random"
        "verbose": -9,
        "maxfevals": budget,
        "bounds": [-3.0, 3.0],  # tanh squashing saturates beyond; keeps the search compact
    }
    if popsize is not None:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0, sigma0, opts)
    t0 = time.perf_counter()
    best: dict[str, Any] = {"objective": math.inf}
    history: list[float] = []
    evals = 0
    bar = tqdm(total=budget, desc=f"falsify {spec.mode}/{spec.source}", unit="run",
               file=sys.stderr, disable=not progress)

    def failed(_k: int, exc: BaseException) -> dict[str, Any]:
        log.error("evaluation failed on the cluster: %s", exc)
        return {"objective": FAIL_PENALTY_M, "error": f"{type(exc).__name__}: {exc}"}

    try:
        with engine(workers, scheduler) as client:
            while evals < budget and not es.stop():
                xs = es.ask()
                xs = xs[: budget - evals]
                jobs = [(spec, [float(v) for v in x]) for x in xs]
                keys = [task_key(f"falsify-g{len(history)}-c{k}", j) for k, j in enumerate(jobs)]
                outs = map_ordered(
                    client, _evaluate_star, jobs, keys, failed, lambda: bar.update(1)
                )
                fs = [o["objective"] for o in outs]
                for x, o in zip(xs, outs, strict=True):
                    if o["objective"] < best["objective"]:
                        best = {**o, "theta": [float(v) for v in x]}
                evals += len(xs)
                history.append(float(best["objective"]))
                bar.set_postfix(min_lambda=f"{best['objective']:.3f}")
                if checkpoint is not None:
                    wall_s = time.perf_counter() - t0
                    _write_checkpoint(checkpoint, spec, best, evals, history, wall_s)
                if len(xs) == es.popsize:
                    es.tell(xs, fs)
                else:
                    break
    finally:
        bar.close()
    return {"best": best, "evaluations": evals, "history_best_m": history}


def _write_checkpoint(
    out: Path, spec: EvalSpec, best: dict[str, Any], evals: int, history: list[float], wall_s: float
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "mode": spec.mode,
        "source": spec.source,
        "d_min_m": spec.d_min_m,
        "evaluations": evals,
        "wall_s": wall_s,
        "worst_min_distance_m": best.get("objective"),
        "worst_theta": best.get("theta"),
        "worst_metrics": best.get("metrics"),
        "history_best_m": history,
        "complete": False,
    }
    (out / "falsify_checkpoint.json").write_text(json.dumps(summary, indent=2, default=str))
    if best.get("theta") is not None:
        _write_track(out / "worst_track.csv", best["theta"], spec)


def _write_track(path: Path, theta: Sequence[float], spec: EvalSpec) -> None:
    traj = build_track(theta, spec.bounds, duration_s=spec.duration_s)
    t = np.arange(0.0, traj.duration_s + 1e-9, 0.01)
    p = np.array([traj.sample(float(x)).position_ned_m for x in t])
    trajectories.write_track_csv(path, t, p)


def _write_outputs(out: Path, spec: EvalSpec, result: dict[str, Any], wall_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    out.mkdir(parents=True, exist_ok=True)
    best = result["best"]
    summary: dict[str, Any] = {
        "mode": spec.mode,
        "source": spec.source,
        "d_min_m": spec.d_min_m,
        "duration_s": spec.duration_s,
        "run_seed": spec.seed,
        "bounds": vars(spec.bounds),
        "evaluations": result["evaluations"],
        "wall_s": wall_s,
        "worst_min_distance_m": best.get("objective"),
        "violation": bool(best.get("objective", math.inf) < spec.d_min_m),
        "worst_theta": best.get("theta"),
        "worst_metrics": best.get("metrics"),
        "history_best_m": result["history_best_m"],
        "track_csv": "worst_track.csv",
        "complete": True,
    }
    theta = best.get("theta")
    if theta is not None:
        traj = build_track(theta, spec.bounds, duration_s=spec.duration_s)
        _write_track(out / "worst_track.csv", theta, spec)
        r = fly(spec, trajectory=traj, replay_check=True)
        summary["worst_rerun_min_distance_m"] = float(r.metrics["min_distance"])
        summary["worst_rerun_barrier_row_violation_max_mps"] = float(
            r.metrics["barrier_row_violation_max_mps"]
        )
        # What `--track worst_track.csv` flies: the replay reader resamples and smooths the
        # recording (a spline), so it is close to, not identical with, the searched track.
        replayed = fly(spec, trajectory_params={"path": str(out / "worst_track.csv")})
        summary["worst_replayed_from_csv_min_distance_m"] = float(
            replayed.metrics["min_distance"]
        )
        fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
        ax[0].plot(r.t_s, r.distance_m, label="λ (truth)")
        ax[0].axhline(spec.d_min_m, color="r", ls="--", label="d_min")
        ax[0].set_xlabel("t (s)")
        ax[0].set_ylabel("distance (m)")
        ax[0].legend()
        ax[0].set_title(
            f"worst track: {spec.mode}/{spec.source}, min {r.metrics['min_distance']:.2f} m"
        )
        ax[1].plot(r.target_position_ned_m[:, 1], -r.target_position_ned_m[:, 2], label="target")
        ax[1].plot(r.follower_position_ned_m[:, 1], -r.follower_position_ned_m[:, 2],
                   label="follower")
        ax[1].set_xlabel("east (m)")
        ax[1].set_ylabel("altitude (m)")
        ax[1].set_aspect("equal", adjustable="datalim")
        ax[1].legend()
        fig.tight_layout()
        fig.savefig(out / "falsify_worst.png", dpi=110)
        plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(np.arange(1, len(result["history_best_m"]) + 1), result["history_best_m"])
    ax.axhline(spec.d_min_m, color="r", ls="--", label="d_min")
    ax.set_xlabel("generation")
    ax.set_ylabel("worst min λ so far (m)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "falsify_progress.png", dpi=110)
    plt.close(fig)
    (out / "falsify.json").write_text(json.dumps(summary, indent=2, default=str))


def _scheduler(text: str) -> str:
    try:
        return scheduler_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="safefollow falsify",
        description="CMA-ES search for the target track (inside the bounds) that brings the "
        "follower closest, flown in lock-step",
    )
    p.add_argument("--mode", choices=("paper", "aware", "robust"), default="robust")
    p.add_argument("--source", choices=tuple(LocalisationSource), default="mocap")
    p.add_argument("--budget", type=int, default=200, help="evaluations (lock-step runs)")
    p.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="processes of the embedded Dask cluster",
    )
    p.add_argument(
        "--scheduler",
        type=_scheduler,
        default=None,
        metavar="tcp://HOST:PORT",
        help="evaluate on this Dask scheduler's workers instead of an embedded cluster",
    )
    p.add_argument("--seed", type=int, default=0, help="search seed (CMA-ES and x0)")
    p.add_argument("--run-seed", type=int, default=0, help="sensing/vehicle seed of each run")
    p.add_argument("--d-min", type=float, default=3.0)
    p.add_argument("--duration", type=float, default=8.0, help="target track length (s)")
    p.add_argument("--sigma0", type=float, default=1.0)
    p.add_argument("--popsize", type=int, default=None)
    p.add_argument("--v-max", type=float, default=Bounds.speed_mps)
    p.add_argument("--a-max", type=float, default=Bounds.accel_mps2)
    p.add_argument("--j-max", type=float, default=Bounds.jerk_mps3)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.budget < 1 or args.workers < 1 or not args.duration > 0:
        log.error("--budget and --workers must be >= 1, --duration > 0")
        return 2
    spec = EvalSpec(
        args.mode,
        args.source,
        args.d_min,
        args.duration,
        args.run_seed,
        Bounds(args.v_max, args.a_max, args.j_max),
    )
    out = args.out or Path("out") / f"falsify-{args.mode}-{args.source}"
    t0 = time.perf_counter()
    try:
        result = falsify(
            spec,
            args.budget,
            workers=args.workers,
            scheduler=args.scheduler,
            seed=args.seed,
            sigma0=args.sigma0,
            popsize=args.popsize,
            progress=not args.no_progress,
            checkpoint=out,
        )
    except SchedulerUnreachableError as exc:
        print(f"safefollow falsify: --scheduler {exc}", file=sys.stderr)
        return 2
    wall_s = time.perf_counter() - t0
    _write_outputs(out, spec, result, wall_s)
    best = result["best"]
    print(
        f"{args.mode}/{args.source}: worst min λ {best['objective']:.3f} m after "
        f"{result['evaluations']} evaluations in {wall_s:.0f} s "
        f"({'VIOLATION' if best['objective'] < args.d_min else 'no violation'}); wrote {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
