"""The track's covariance against the truth (NEES over seeds, services.evaluation.consistency):
the method tells a true covariance from a false one, and each source's track is not
over-confident where the safety filter's margins rest on it. Measured figures: docs/robust-cbf.md."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import pytest

from schemas.models import LocalisationSource
from services.evaluation.consistency import (
    ConsistencyConfig,
    ConsistencyResult,
    chi2_band,
    main,
    track_consistency,
)
from services.tracker.kalman_model import TrackerConfig

CHECK = ConsistencyConfig(seeds=30)  # the 3-D family, 12 s per seed


@functools.cache
def _figures(source: LocalisationSource) -> ConsistencyResult:
    """One run per source, shared by the position and the velocity test."""
    return track_consistency(source, CHECK)


@pytest.mark.fast
def test_that_the_chi2_band_matches_the_tables() -> None:
    # χ²(60) 2.5 % and 97.5 % quantiles: 40.482, 83.298 (any χ² table)
    lo, hi = chi2_band(60)
    assert lo == pytest.approx(40.482, rel=2e-3) and hi == pytest.approx(83.298, rel=2e-3)


@pytest.mark.montecarlo
def test_that_a_tracker_told_the_target_barely_accelerates_is_found_over_confident() -> None:
    # q 400× too small for targets that turn at 3.5 m/s²: the covariance shrinks, the error not.
    r = track_consistency(
        LocalisationSource.MOCAP,
        ConsistencyConfig(seeds=10, duration_s=8.0),
        tracker_config=TrackerConfig(initial_source="mocap", accel_psd_m2ps3=0.01,
                                     accel_psd_by_source_m2ps3={}),
    )
    vel = r.blocks["velocity"]
    assert vel.mean_nees_per_dof > 3.0 * vel.band_per_dof[1], vel


@pytest.mark.montecarlo
@pytest.mark.parametrize("source", list(LocalisationSource))
def test_that_the_velocity_covariance_is_not_over_confident(source: LocalisationSource) -> None:
    # The barrier's velocity margin is k_sigma_vel σ_v: it must not rest on too small a σ_v.
    vel = _figures(source).blocks["velocity"]
    assert vel.mean_nees_per_dof <= vel.band_per_dof[1], vel


@pytest.mark.montecarlo
@pytest.mark.parametrize("source", list(LocalisationSource))
def test_that_the_position_covariance_is_not_over_confident(source: LocalisationSource) -> None:
    pos = _figures(source).blocks["position"]
    assert pos.mean_nees_per_dof <= pos.band_per_dof[1], pos


@pytest.mark.montecarlo
def test_that_the_cli_prints_the_table_and_writes_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--sources", "uips", "--seeds", "10", "--duration", "5", "--out", str(tmp_path)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "| uips | velocity |" in out
    (doc,) = json.loads((tmp_path / "consistency.json").read_text())
    assert doc["source"] == "uips" and doc["seeds"] == 10
    assert main(["--scenario", "nope"]) == 2
    with pytest.raises(SystemExit):  # a duration inside the settling time scores nothing
        main(["--duration", "2"])


def test_that_each_source_has_its_own_process_noise() -> None:
    cfg = TrackerConfig()
    assert cfg.accel_psd_for("mocap") == 0.1 and cfg.accel_psd_for("uips") == 0.5
    assert cfg.accel_psd_for("gps") == 1.5
    assert cfg.accel_psd_for("mavlink") == cfg.accel_psd_m2ps3
    # for_accel_bound sizes one q for every source
    assert TrackerConfig.for_accel_bound(2.0).accel_psd_for("mocap") == 4.0
    with pytest.raises(ValueError, match="must be > 0"):
        TrackerConfig(accel_psd_by_source_m2ps3={"mocap": 0.0})


@pytest.mark.parametrize("source, q", [("mocap", 0.1), ("gps", 1.5), ("mavlink", 4.0)])
def test_that_the_tracker_predicts_with_the_active_sources_noise(source: str, q: float) -> None:
    import numpy as np

    from services.tracker.kalman import VehicleTracker

    trk = VehicleTracker(TrackerConfig(initial_source=source))
    cov = np.eye(3) * 1e-4
    for k in range(50):  # a hovering target, 10 Hz, 5 s: the velocity variance settles
        trk.update(0.1 * k, np.zeros(3), cov, source)
    before = trk.predict_to(4.9).covariance[3, 3]
    after = trk.predict_to(5.9).covariance[3, 3]
    assert after - before == pytest.approx(q * 1.0, rel=1e-6)  # white-noise accel: q·dt
