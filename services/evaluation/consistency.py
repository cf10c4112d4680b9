"""Is the tracker's covariance true? NEES of the target track against the truth, over seeds.

The safety filter's margins are k-sigma multiples of the track's covariance, so they are only
as honest as that covariance. This module flies a target trajectory through a source's sensing
model (noise, bias, latency, loss: ``services.localisation.sensing``) into the tracker core
(``services.tracker.core``), the same cores the lock-step and the services run, and scores each
track output against the truth at its stamp:

- NEES (normalised estimation error squared) ``eᵀ P⁻¹ e`` for position (3 dof), velocity (3)
  and the full state (6), per output, with e = estimate − truth and P the track's covariance;
- over N seeds the mean NEES at one output time is χ²(N·dof)/N when P is true: its two-sided
  95 % band is the consistency test (Bar-Shalom, Li, Kirubarajan, *Estimation with
  Applications to Tracking and Navigation*, 2001, §5.4).

``inside_band`` is the share of output times whose seed-averaged NEES lies inside the band
(≈ 0.95 for a consistent tracker); ``mean_nees_per_dof`` is the average over times (≈ 1; above:
the tracker is over-confident and the margins resting on it are too thin; below: it is
pessimistic and the follower keeps more distance than it needs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.localisation.sensing import DelayLine, SensingConfig, SensingModel, default_config
from services.localisation.service import to_pose
from services.sim import trajectories
from services.tracker.core import TrackerCore, TrackerServiceConfig
from services.tracker.kalman_model import TrackerConfig

THREE_D = "3d"  # scenario name of the seeded 3-D erratic family (services.lockstep.falsify)
_FOLLOWER = "follower"
_TARGET = "target"
_Z_975 = 1.959963984540054  # standard normal 97.5 % quantile


def chi2_band(dof_total: int) -> tuple[float, float]:
    """Two-sided 95 % band of χ²(dof_total), by Wilson–Hilferty (relative error < 1e-3 for
    dof_total ≥ 30, which every use here exceeds)."""
    k = float(dof_total)
    c = 2.0 / (9.0 * k)
    return k * (1.0 - c - _Z_975 * math.sqrt(c)) ** 3, k * (1.0 - c + _Z_975 * math.sqrt(c)) ** 3


_BLOCKS = {"position": slice(0, 3), "velocity": slice(3, 6), "state": slice(0, 6)}


@dataclass(frozen=True)
class NeesFigures:
    """One block's consistency over the seeds."""

    dof: int
    mean_nees_per_dof: float
    inside_band: float  # share of output times whose seed-mean NEES is inside the 95 % band
    band_per_dof: tuple[float, float]
    rms_error: float  # m or m/s, over seeds and times


@dataclass(frozen=True)
class ConsistencyResult:
    source: str
    scenario: str
    seeds: int
    outputs_per_seed: int
    blocks: dict[str, NeesFigures]


def _one_seed(
    source_cfg: SensingConfig,
    tracker_cfg: TrackerConfig,
    scenario: str,
    seed: int,
    duration_s: float,
    output_rate_hz: float,
    settle_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per output time: the normalised squared errors per block (T, 3) and the errors (T, 6)."""
    if scenario == THREE_D:  # the Monte Carlo's and the falsifier's family
        from services.lockstep.falsify import random_track

        traj = random_track(seed, duration_s=duration_s)
    else:
        traj = trajectories.make_trajectory(scenario, seed=seed)
    sensing = SensingModel(source_cfg, seed=seed, vehicle=_TARGET)
    delay = DelayLine()
    tracker = TrackerCore(
        TrackerServiceConfig(
            follower=_FOLLOWER, target=_TARGET, source=source_cfg.source, kalman=tracker_cfg
        ),
        0.0,
    )
    n_out = math.floor(duration_s * output_rate_hz)
    nees = np.full((n_out, 3), np.nan)
    errs = np.full((n_out, 6), np.nan)
    for k in range(1, n_out + 1):
        now = k / output_rate_hz
        while sensing.next_sample_time_s() <= now:
            ts = sensing.next_sample_time_s()
            m = sensing.measure(ts, traj.sample(ts).position_ned_m)
            if m is not None:
                delay.push(m)
        for m in delay.pop_due(now):
            tracker.ingest(to_pose(m, sent_at=m.deliver_at_s), now)
        track = tracker.output(now, None).track
        if track is None or now < settle_s:
            continue
        truth = traj.sample(track.stamp)
        e = np.concatenate(
            [
                np.asarray(track.position_ned_m) - truth.position_ned_m,
                np.asarray(track.velocity_ned_mps) - truth.velocity_ned_mps,
            ]
        )
        cov = np.asarray(track.covariance, dtype=float).reshape(6, 6)
        for j, sl in enumerate(_BLOCKS.values()):
            ej = e[sl]
            nees[k - 1, j] = float(ej @ np.linalg.solve(cov[sl, sl], ej))
        errs[k - 1] = e
    return nees, errs


def track_consistency(
    source: str,
    *,
    scenario: str = "erratic",
    seeds: Sequence[int] = tuple(range(50)),
    duration_s: float = 20.0,
    output_rate_hz: float = 50.0,
    settle_s: float = 3.0,
    sensing_config: SensingConfig | None = None,
    tracker_config: TrackerConfig | None = None,
) -> ConsistencyResult:
    """NEES of ``source``'s track over ``seeds`` (see the module docstring). ``scenario``: a
    built-in trajectory, or ``"3d"`` for the seeded 3-D erratic family of the Monte Carlo."""
    if not seeds:
        raise ValueError("need at least one seed")
    s_cfg = sensing_config or default_config(source)  # type: ignore[arg-type]
    t_cfg = tracker_config or TrackerConfig(initial_source=s_cfg.source)
    runs = [
        _one_seed(s_cfg, t_cfg, scenario, s, duration_s, output_rate_hz, settle_s) for s in seeds
    ]
    nees = np.stack([r[0] for r in runs])  # (N, T, 3)
    errs = np.stack([r[1] for r in runs])  # (N, T, 6)
    valid = np.all(np.isfinite(nees), axis=(0, 2))  # times every seed has a track
    if not np.any(valid):
        raise ValueError(f"no track output after {settle_s} s for source {source!r}")
    n = len(seeds)
    blocks: dict[str, NeesFigures] = {}
    for j, (name, sl) in enumerate(_BLOCKS.items()):
        dof = sl.stop - sl.start
        mean_t = nees[:, valid, j].mean(axis=0)  # seed-mean NEES per time
        lo, hi = (x / n for x in chi2_band(n * dof))
        blocks[name] = NeesFigures(
            dof=dof,
            mean_nees_per_dof=float(mean_t.mean() / dof),
            inside_band=float(np.mean((mean_t >= lo) & (mean_t <= hi))),
            band_per_dof=(float(lo / dof), float(hi / dof)),
            rms_error=float(np.sqrt(np.mean(errs[:, valid, sl] ** 2) * dof)),
        )
    return ConsistencyResult(s_cfg.source, scenario, n, int(valid.sum()), blocks)


def main(argv: Sequence[str] | None = None) -> int:
    """``safefollow consistency``: the NEES table per source (and optionally a JSON file)."""
    import argparse
    import json
    import sys
    from dataclasses import asdict
    from pathlib import Path

    from schemas.models import LocalisationSource

    p = argparse.ArgumentParser(
        prog="safefollow consistency",
        description="Is the tracker's covariance true? NEES of the track against the truth.",
    )
    p.add_argument(
        "--sources",
        type=lambda s: [LocalisationSource(x) for x in s.split(",")],
        default=list(LocalisationSource),
    )
    p.add_argument("--scenario", default=THREE_D, help="a built-in trajectory, or 3d (default)")
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--duration", type=float, default=12.0, help="per seed (s)")
    p.add_argument("--accel-psd", type=float, default=None, help="tracker q (m²/s³) to try")
    p.add_argument("--out", type=Path, default=None, help="write consistency.json here")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.seeds < 2:
        p.error("--seeds must be at least 2")
    results = []
    print("| source | block | NEES/dof (1 = true) | inside 95 % band | band | rms error |")
    print("|---|---|---|---|---|---|")
    for src in args.sources:
        t_cfg = (
            None
            if args.accel_psd is None
            else TrackerConfig(initial_source=src, accel_psd_m2ps3=args.accel_psd)
        )
        try:
            r = track_consistency(
                src,
                scenario=args.scenario,
                seeds=range(args.seeds),
                duration_s=args.duration,
                tracker_config=t_cfg,
            )
        except ValueError as exc:
            print(f"safefollow consistency: {exc}", file=sys.stderr)
            return 2
        results.append(asdict(r))
        for name, b in r.blocks.items():
            lo, hi = b.band_per_dof
            print(
                f"| {src} | {name} | {b.mean_nees_per_dof:.2f} | {b.inside_band:.2f} "
                f"| {lo:.2f}–{hi:.2f} | {b.rms_error:.3f} |"
            )
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "consistency.json").write_text(json.dumps(results, indent=1))
    return 0
