"""Sensing models: rate, latency, noise, dropouts, range limit, fix loss, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from services.localisation.sensing import (
    SOURCES,
    DelayLine,
    DropReason,
    Measurement,
    Quality,
    SensingConfig,
    SensingModel,
    TruthBuffer,
    default_config,
    interpolate_position_ned_m,
)

P0 = np.array([1.0, 2.0, -3.0])


def _run(
    model: SensingModel, duration_s: float, truth=lambda t: P0
) -> tuple[list[Measurement], list[float]]:
    """Lock-step: sample at every sensor tick until duration; returns delivered, sample times."""
    out: list[Measurement] = []
    times: list[float] = []
    while (t := model.next_sample_time_s()) < model.t0_s + duration_s:
        times.append(t)
        m = model.measure(t, truth(t))
        if m is not None:
            out.append(m)
    return out, times


def _variant(source: str, **kw: object) -> SensingConfig:
    """The default config of ``source`` with changes, validated."""
    return SensingConfig(**{**default_config(source).model_dump(), **kw})  # type: ignore[arg-type]


def _no_loss(source: str, **kw: object) -> SensingConfig:
    """No link loss, fix loss or range limit (plus changes)."""
    no_loss = {"loss_good": 0.0, "loss_bad": 0.0, "outage_mean_interval_s": None,
               "range_max_m": None}  # fmt: skip
    return _variant(source, **{**no_loss, **kw})


def test_sources_and_defaults() -> None:
    assert set(SOURCES) == {"gps", "mocap", "uips"}
    assert default_config("mocap").rate_hz == 120.0
    assert default_config("gps").latency_mean_s == pytest.approx(0.1)
    assert default_config("uips").range_max_m == 80.0
    with pytest.raises(ValueError, match="lidar"):
        default_config("lidar")  # type: ignore[arg-type]


@pytest.mark.parametrize("source", SOURCES)
def test_rate_latency_noise_match_config(source: str) -> None:
    cfg = _no_loss(source, bias_std_ned_m=(0.0, 0.0, 0.0))
    model = SensingModel(cfg, seed=3, vehicle="target")
    duration_s = {"mocap": 20.0, "gps": 200.0, "uips": 120.0}[source]
    out, times = _run(model, duration_s)
    # rate
    assert len(times) / duration_s == pytest.approx(cfg.rate_hz, rel=0.01)
    assert np.mean(np.diff(times)) == pytest.approx(cfg.period_s, rel=1e-3)
    assert len(out) == len(times)  # no loss configured
    # latency: mean, floor, FIFO
    lat = np.array([m.latency_s for m in out])
    assert lat.mean() == pytest.approx(cfg.latency_mean_s, rel=0.05)
    assert lat.min() >= cfg.latency_min_s
    assert lat.std() == pytest.approx(cfg.latency_std_s, rel=0.15)
    assert np.all(np.diff([m.deliver_at_s for m in out]) >= 0.0)
    # noise std per axis
    err = np.array([m.position_ned_m for m in out]) - P0
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=4 * max(cfg.noise_std_ned_m) / 30)
    np.testing.assert_allclose(err.std(axis=0), cfg.noise_std_ned_m, rtol=0.1)
    # seq counts samples; stamps are the sample times
    assert [m.seq for m in out] == list(range(len(out)))
    assert [m.t_true_s for m in out] == times


@pytest.mark.parametrize("source", SOURCES)
def test_default_models_noise_by_differencing(source: str) -> None:
    """With the default slowly varying bias on, consecutive differences still show σ_noise."""
    cfg = default_config(source)  # type: ignore[arg-type]
    out, _ = _run(SensingModel(cfg, seed=11, vehicle="target"), 60.0)
    err = np.array([m.position_ned_m for m in out]) - P0
    seq = np.array([m.seq for m in out])
    consecutive = np.diff(seq) == 1
    d = np.diff(err, axis=0)[consecutive]
    np.testing.assert_allclose(d.std(axis=0) / math.sqrt(2), cfg.noise_std_ned_m, rtol=0.15)
    np.testing.assert_allclose(
        np.diag(out[0].covariance_ned_m2), np.diag(cfg.stated_covariance_ned_m2())
    )


@pytest.mark.parametrize("source", SOURCES)
def test_dropout_fraction_matches_config(source: str) -> None:
    cfg = _variant(source, outage_mean_interval_s=None, range_max_m=None)
    model = SensingModel(cfg, seed=5, vehicle="target")
    duration_s = 3000.0 if source == "gps" else 600.0  # enough bursts for a tight estimate
    out, times = _run(model, duration_s)
    lost = 1.0 - len(out) / len(times)
    expected = cfg.expected_link_loss_fraction()
    assert model.stats.dropped_link == len(times) - len(out)
    assert lost == pytest.approx(expected, rel=0.2), (lost, expected)


def test_losses_come_in_bursts() -> None:
    """Gilbert–Elliott: a lost sample is followed by another far more often than at random."""
    cfg = _no_loss("mocap", loss_good=0.01, loss_bad=0.9, burst_mean_good_s=2.0,
                   burst_mean_bad_s=0.1)  # fmt: skip
    model = SensingModel(cfg, seed=2, vehicle="t")
    lost: list[bool] = []
    while (t := model.next_sample_time_s()) < 300.0:
        lost.append(model.measure(t, P0) is None)
    a = np.array(lost)
    p_loss = a.mean()
    p_loss_after_loss = a[1:][a[:-1]].mean()
    assert p_loss_after_loss > 5 * p_loss


def test_deterministic_for_seed_and_differs_across_seeds_and_vehicles() -> None:
    cfg = default_config("gps")

    def series(seed: int, vehicle: str) -> np.ndarray:
        out, _ = _run(SensingModel(cfg, seed=seed, vehicle=vehicle), 30.0)
        return np.array([[m.t_true_s, m.deliver_at_s, *m.position_ned_m] for m in out])

    a, b = series(7, "target"), series(7, "target")
    np.testing.assert_array_equal(a, b)
    assert a.shape != series(8, "target").shape or not np.array_equal(a, series(8, "target"))
    assert not np.array_equal(a[:5], series(7, "follower")[:5])


def test_uips_range_limit() -> None:
    cfg = _variant("uips", loss_good=0.0, loss_bad=0.0, range_max_m=30.0)
    model = SensingModel(cfg, seed=1, vehicle="t")
    # fly north at 2 m/s from the anchor: in range for 15 s, then out
    out, times = _run(model, 25.0, truth=lambda t: np.array([2.0 * t, 0.0, 0.0]))
    assert out, "no samples in range"
    assert max(np.linalg.norm(m.position_ned_m) for m in out) < 30.5
    assert max(m.t_true_s for m in out) <= 15.0 + 1e-9
    assert model.stats.dropped_range == sum(1 for t in times if 2.0 * t > 30.0)
    assert model.last_drop is DropReason.OUT_OF_RANGE
    assert any(m.quality & Quality.NEAR_RANGE_LIMIT for m in out)


def test_gps_scripted_fix_loss_and_reacquire() -> None:
    cfg = _no_loss("gps", outage_windows_s=((5.0, 8.0),))
    model = SensingModel(cfg, seed=1, vehicle="t", t0_s=1000.0)
    out, times = _run(model, 12.0)
    stamps = np.array([m.t_true_s for m in out]) - 1000.0
    assert not np.any((stamps >= 5.0) & (stamps < 8.0))
    assert model.stats.dropped_no_fix == sum(1 for t in times if 5.0 <= t - 1000.0 < 8.0)
    first_after = next(m for m in out if m.t_true_s - 1000.0 >= 8.0)
    assert first_after.quality & Quality.REACQUIRED
    assert sum(1 for m in out if m.quality & Quality.REACQUIRED) == 1


def test_gps_random_fix_loss_fraction() -> None:
    cfg = _no_loss("gps", outage_mean_interval_s=30.0, outage_mean_duration_s=3.0,
                   outage_min_duration_s=1.0)  # fmt: skip
    model = SensingModel(cfg, seed=4, vehicle="t")
    out, times = _run(model, 6000.0)
    frac = model.stats.dropped_no_fix / len(times)
    # mean outage = 1 + 3·e^{-1/3} s (exponential with a floor), gap ~30 s between starts
    mean_outage_s = 1.0 + 3.0 * math.exp(-1.0 / 3.0)
    expected = mean_outage_s / (30.0 + mean_outage_s)
    assert frac == pytest.approx(expected, rel=0.25), (frac, expected)
    # outages are periods, not scattered samples
    assert len(out) + model.stats.dropped_no_fix == len(times)


def test_gauss_markov_bias_statistics() -> None:
    cfg = _no_loss("gps", noise_std_ned_m=(0.0, 0.0, 0.0), bias_std_ned_m=(1.0, 0.5, 2.0),
                   bias_tau_s=1.0, latency_std_s=0.0, latency_min_s=0.1)  # fmt: skip
    out, _ = _run(SensingModel(cfg, seed=9, vehicle="t"), 2000.0)
    b = np.array([m.position_ned_m for m in out]) - P0
    np.testing.assert_allclose(b.std(axis=0), cfg.bias_std_ned_m, rtol=0.1)
    # lag-1 autocorrelation = exp(-dt/τ)
    x = b[:, 0]
    rho = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert rho == pytest.approx(math.exp(-cfg.period_s / cfg.bias_tau_s), abs=0.02)


def test_reordering_off_by_default_and_possible_when_enabled() -> None:
    base = _no_loss("mocap", latency_std_s=0.006, latency_mean_s=0.012, latency_min_s=0.002)
    for allow, expect_reorder in ((False, False), (True, True)):
        cfg = base.model_copy(update={"allow_reordering": allow})
        out, _ = _run(SensingModel(cfg, seed=1, vehicle="t"), 10.0)
        d = np.diff([m.deliver_at_s for m in out])
        assert bool(np.any(d < 0.0)) is expect_reorder
        line = DelayLine()
        for m in out:
            line.push(m)
        got = line.pop_due(math.inf)
        assert [m.deliver_at_s for m in got] == sorted(m.deliver_at_s for m in out)


def test_delay_line_releases_on_time() -> None:
    cfg = default_config("gps")
    out, _ = _run(SensingModel(cfg, seed=1, vehicle="t"), 5.0)
    line = DelayLine()
    for m in out:
        line.push(m)
    now, got = 0.0, []
    while len(line):
        nxt = line.next_due_s()
        assert nxt is not None
        now = nxt
        batch = line.pop_due(now)
        assert batch and all(m.deliver_at_s <= now for m in batch)
        got.extend(batch)
    assert line.next_due_s() is None and len(got) == len(out)
    assert line.pop_due(1e9) == []


def test_measurement_is_read_only_and_times_must_increase() -> None:
    model = SensingModel(default_config("mocap"), seed=0, vehicle="t")
    t = model.next_sample_time_s()
    m = None
    while m is None:
        m = model.measure(t, P0)
        t = model.next_sample_time_s()
    with pytest.raises(ValueError):
        m.position_ned_m[0] = 0.0
    with pytest.raises(ValueError, match="increase"):
        model.measure(m.t_true_s, P0)
    with pytest.raises(ValueError, match="finite"):
        model.measure(t + 1.0, np.array([np.nan, 0.0, 0.0]))


def test_bad_config_values_are_quoted() -> None:
    with pytest.raises(ValidationError, match="-5"):
        SensingConfig(source="x", rate_hz=-5, latency_mean_s=0.0, noise_std_ned_m=(0, 0, 0))
    with pytest.raises(ValidationError, match=r"0\.2.*0\.1"):
        SensingConfig(source="x", rate_hz=10, latency_mean_s=0.1, latency_min_s=0.2,
                      noise_std_ned_m=(0, 0, 0))  # fmt: skip
    with pytest.raises(ValidationError, match=r"-0\.1"):
        SensingConfig(source="x", rate_hz=10, latency_mean_s=0.1, noise_std_ned_m=(0, -0.1, 0))
    with pytest.raises(ValidationError, match=r"\(3\.0, 2\.0\)"):
        SensingConfig(source="x", rate_hz=10, latency_mean_s=0.1, noise_std_ned_m=(0, 0, 0),
                      outage_windows_s=((3.0, 2.0),))  # fmt: skip
    with pytest.raises(ValidationError, match="extra"):
        SensingConfig(source="x", rate_hz=10, latency_mean_s=0.1, noise_std_ned_m=(0, 0, 0),
                      bogus=1)  # type: ignore[call-arg]  # fmt: skip


def test_truth_interpolation() -> None:
    # constant acceleration: Hermite with velocities is exact
    a = np.array([1.0, -2.0, 0.5])
    p = lambda t: 0.5 * a * t * t + np.array([1.0, 0.0, 0.0]) * t  # noqa: E731
    v = lambda t: a * t + np.array([1.0, 0.0, 0.0])  # noqa: E731
    got = interpolate_position_ned_m(0.013, 0.01, p(0.01), 0.02, p(0.02), v(0.01), v(0.02))
    np.testing.assert_allclose(got, p(0.013), atol=1e-12)
    lin = interpolate_position_ned_m(0.5, 0.0, np.zeros(3), 1.0, np.ones(3))
    np.testing.assert_allclose(lin, 0.5)

    buf = TruthBuffer(max_extrapolation_s=0.01)
    for k in range(20):
        t = k * 0.01
        buf.push(t, p(t), v(t))
    assert buf.at(-0.1) is None
    np.testing.assert_allclose(buf.at(0.0833), p(0.0833), atol=1e-12)
    assert buf.at(0.19 + 0.02) is None  # beyond the extrapolation horizon
    ext = buf.at(0.195)
    assert ext is not None and np.linalg.norm(ext - p(0.195)) < 1e-3
    # a 120 Hz sensor reads a 100 Hz truth stream
    model = SensingModel(_no_loss("mocap"), seed=0, vehicle="t")
    n = 0
    while (t := model.next_sample_time_s()) < 0.18:
        truth = buf.at(t)
        assert truth is not None
        assert model.measure(t, truth) is not None
        n += 1
    assert n >= 20
