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
from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.models import LocalisationSource
from services.localisation.sensing import DelayLine, SensingConfig, SensingModel, default_config
from services.localisation.service import to_pose
from services.lockstep.falsify import TargetFamily
from services.sim import trajectories
from services.tracker.core import TrackerCore, TrackerServiceConfig
from services.tracker.kalman_model import TrackerConfig

_FOLLOWER = "follower"
_TARGET = "target"
_Z_975 = 1.959963984540054  # standard normal 97.5 % quantile


def chi2_band(dof_total: int) -> tuple[float, float]:
    """Two-sided 95 % band of χ²(dof_total), by Wilson–Hilferty (relative error below 0.3 %
    from 30 degrees of freedom on, ~1 % at 10: the CLI asks for at least 10 seeds)."""
    k = float(dof_total)
    c = 2.0 / (9.0 * k)
    return k * (1.0 - c - _Z_975 * math.sqrt(c)) ** 3, k * (1.0 - c + _Z_975 * math.sqrt(c)) ** 3


_BLOCKS = {"position": slice(0, 3), "velocity": slice(3, 6), "state": slice(0, 6)}


@dataclass(frozen=True)
class NeesFigures:
    """One block's consistency over the seeds. ``band_per_dof`` is the 95 % band of one output
    time's seed mean; ``mean_nees_per_dof`` averages that seed mean over the times."""

    dof: int
    mean_nees_per_dof: float
    inside_band: float  # share of output times whose seed-mean NEES is inside the 95 % band
    band_per_dof: tuple[float, float]
    rms_error_norm: float  # rms |e| over seeds and times: m (position), m/s (velocity), mixed


class ConsistencyConfig(BaseModel):
    """What one consistency check flies (the only copy of its defaults; the CLI's too)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: str = Field(
        default=TargetFamily.THREE_D.value,
        min_length=1,
        description="a built-in trajectory, or 3d (the Monte Carlo's family)",
    )
    seeds: int = Field(default=50, ge=10, le=100_000, description="seeds 0..N-1")
    duration_s: float = Field(default=12.0, gt=0.0, le=3600.0, description="per seed (s)")
    output_rate_hz: float = Field(default=50.0, gt=0.0, le=1000.0, description="track outputs")
    settle_s: float = Field(
        default=3.0, ge=0.0, description="outputs before this are dropped (initialisation)"
    )

    @model_validator(mode="after")
    def _scores_something(self) -> ConsistencyConfig:
        if self.duration_s <= self.settle_s:
            raise ValueError(
                f"duration_s {self.duration_s} s must exceed settle_s {self.settle_s} s"
            )
        return self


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
    if scenario == TargetFamily.THREE_D:  # the Monte Carlo's and the falsifier's family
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
    source: LocalisationSource,
    config: ConsistencyConfig | None = None,
    *,
    sensing_config: SensingConfig | None = None,
    tracker_config: TrackerConfig | None = None,
) -> ConsistencyResult:
    """NEES of ``source``'s track over the configured seeds (see the module docstring)."""
    cfg = config or ConsistencyConfig()
    s_cfg = sensing_config or default_config(LocalisationSource(source))
    t_cfg = tracker_config or TrackerConfig(initial_source=s_cfg.source)
    scenario, settle_s, seeds = cfg.scenario, cfg.settle_s, range(cfg.seeds)
    runs = [
        _one_seed(s_cfg, t_cfg, scenario, s, cfg.duration_s, cfg.output_rate_hz, settle_s)
        for s in seeds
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
            rms_error_norm=float(np.sqrt(np.mean(errs[:, valid, sl] ** 2) * dof)),
        )
    return ConsistencyResult(s_cfg.source, scenario, n, int(valid.sum()), blocks)


def main(argv: Sequence[str] | None = None) -> int:
    """``safefollow consistency``: the NEES table per source (and optionally a JSON file)."""
    import argparse
    import json
    import sys
    from dataclasses import asdict
    from pathlib import Path

    p = argparse.ArgumentParser(
        prog="safefollow consistency",
        description="Is the tracker's covariance true? NEES of the track against the truth.",
    )
    p.add_argument(
        "--sources",
        type=lambda s: [LocalisationSource(x) for x in s.split(",")],
        default=list(LocalisationSource),
    )
    defaults = ConsistencyConfig()
    p.add_argument("--scenario", default=defaults.scenario, help="a built-in trajectory, or 3d")
    p.add_argument("--seeds", type=int, default=defaults.seeds, help="at least 10")
    p.add_argument("--duration", type=float, default=defaults.duration_s, help="per seed (s)")
    p.add_argument("--accel-psd", type=float, default=None, help="tracker q (m²/s³) to try")
    p.add_argument("--out", type=Path, default=None, help="write consistency.json here")
    args = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        cfg = ConsistencyConfig(
            scenario=args.scenario, seeds=args.seeds, duration_s=args.duration
        )
    except ValueError as exc:
        p.error(str(exc))
    results = []
    print("| source | block | NEES/dof (1 = true) | inside 95 % band | band | rms error |")
    print("|---|---|---|---|---|---|")
    for src in args.sources:
        t_cfg = (
            None
            if args.accel_psd is None
            else TrackerConfig(initial_source=src, accel_psd_m2ps3=args.accel_psd,
                               accel_psd_by_source_m2ps3={})
        )
        try:
            r = track_consistency(src, cfg, tracker_config=t_cfg)
        except ValueError as exc:
            print(f"safefollow consistency: {exc}", file=sys.stderr)
            return 2
        results.append(asdict(r))
        for name, b in r.blocks.items():
            lo, hi = b.band_per_dof
            print(
                f"| {src} | {name} | {b.mean_nees_per_dof:.2f} | {b.inside_band:.2f} "
                f"| {lo:.2f}–{hi:.2f} | {b.rms_error_norm:.3f} |"
            )
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "consistency.json").write_text(json.dumps(results, indent=1))
    return 0
