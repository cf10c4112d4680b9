"""Tracker Kalman filter: accuracy per source, latency handling, purity, switching, gating.

Stated bounds (target at 2 m/s: straight, a quarter turn of radius 8 m, straight; 50 Hz
queries at "now" from 3 s on; 25 s; default sensing models and TrackerConfig):

| source | RMS error bound | max error bound | measured, seeds 0-9 (RMS; max) |
| mocap  | 0.02 m  | 0.15 m | 2.6-6.3 mm; 6-72 mm |
| uips   | 0.10 m  | 0.50 m | 48-67 mm; 0.11-0.33 m |
| gps    | 3.0 m   | -      | 0.94-2.39 m; 2.2-3.7 m (bias-limited: 3-D bias std 1.41 m) |
| gps, bias off | 1.0 m | - | 0.71-0.88 m; 1.5-2.8 m |
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.localisation.sensing import (
    DelayLine,
    Measurement,
    SensingConfig,
    SensingModel,
    default_config,
)
from services.tracker.kalman import VehicleTracker
from services.tracker.kalman_model import TrackerConfig, UpdateOutcome

V_MPS = 2.0
R_TURN_M = 8.0
T_STRAIGHT_S = 10.0
OUT_DT_S = 0.02  # 50 Hz output


def truth(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Straight north, quarter turn to the east, straight east; stays within 30 m of origin."""
    t_turn = math.pi * R_TURN_M / 2.0 / V_MPS
    x0, y0, z = -12.0, -8.0, -5.0
    if t_s < T_STRAIGHT_S:
        return np.array([x0 + V_MPS * t_s, y0, z]), np.array([V_MPS, 0.0, 0.0])
    if t_s < T_STRAIGHT_S + t_turn:
        a = (t_s - T_STRAIGHT_S) * V_MPS / R_TURN_M
        p = [
            x0 + V_MPS * T_STRAIGHT_S + R_TURN_M * math.sin(a),
            y0 + R_TURN_M * (1 - math.cos(a)),
            z,
        ]
        return np.array(p), np.array([V_MPS * math.cos(a), V_MPS * math.sin(a), 0.0])
    dt = t_s - T_STRAIGHT_S - t_turn
    p = [x0 + V_MPS * T_STRAIGHT_S + R_TURN_M, y0 + R_TURN_M + V_MPS * dt, z]
    return np.array(p), np.array([0.0, V_MPS, 0.0])


def _variant(source: str, **kw: object) -> SensingConfig:
    return SensingConfig(**{**default_config(source).model_dump(), **kw})  # type: ignore[arg-type]


def simulate(
    models: list[SensingModel],
    tracker: VehicleTracker,
    duration_s: float,
    *,
    on_tick: Callable[[float, VehicleTracker], None] | None = None,
    stamp_of: Callable[[Measurement], float] = lambda m: m.t_true_s,
) -> tuple[np.ndarray, np.ndarray, list]:
    """Lock-step at 50 Hz: sample, deliver due samples, query the estimate at now.

    Returns the query times, the position errors (query − truth at query time), estimates.
    """
    line = DelayLine()
    times, errs, ests = [], [], []
    t = 0.0
    while t < duration_s:
        t = round(t + OUT_DT_S, 9)
        for model in models:
            while (ts := model.next_sample_time_s()) <= t:
                m = model.measure(ts, truth(ts)[0])
                if m is not None:
                    line.push(m)
        for m in line.pop_due(t):
            tracker.update(stamp_of(m), m.position_ned_m, m.covariance_ned_m2, m.source)
        if on_tick is not None:
            on_tick(t, tracker)
        est = tracker.predict_to(t)
        if est is not None:
            times.append(t)
            errs.append(est.position_ned_m - truth(t)[0])
            ests.append(est)
    return np.array(times), np.array(errs), ests


@pytest.mark.parametrize(
    ("source", "rms_bound_m", "max_bound_m", "overrides"),
    [
        ("mocap", 0.02, 0.15, {}),
        ("uips", 0.10, 0.50, {}),
        ("gps", 3.0, math.inf, {}),
        ("gps", 1.0, math.inf, {"bias_std_ned_m": (0.0, 0.0, 0.0)}),
    ],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_error_bound_per_source(
    source: str, rms_bound_m: float, max_bound_m: float, overrides: dict, seed: int
) -> None:
    model = SensingModel(_variant(source, **overrides), seed=seed, vehicle="target")
    tracker = VehicleTracker(TrackerConfig(initial_source=source), vehicle="target")
    times, errs, _ = simulate([model], tracker, 25.0)
    e = np.linalg.norm(errs[times > 3.0], axis=1)
    rms = float(np.sqrt(np.mean(e**2)))
    assert rms < rms_bound_m, (source, rms)
    assert e.max() < max_bound_m, (source, e.max())


def _gather(cfg: SensingConfig, duration_s: float, seed: int = 0) -> list[Measurement]:
    model = SensingModel(cfg, seed=seed, vehicle="t")
    out = []
    while (ts := model.next_sample_time_s()) < duration_s:
        m = model.measure(ts, truth(ts)[0])
        if m is not None:
            out.append(m)
    return out


def _feed(tracker: VehicleTracker, ms: list[Measurement]) -> None:
    for m in ms:
        tracker.add(m)


def test_out_of_order_equals_in_order() -> None:
    # precise, very jittery link that reorders: many samples arrive after newer ones
    cfg = _variant("uips", latency_mean_s=0.2, latency_min_s=0.01, latency_std_s=0.1,
                   allow_reordering=True, sample_jitter_std_s=0.0)  # fmt: skip
    ms = _gather(cfg, 20.0)
    by_delivery = sorted(ms, key=lambda m: m.deliver_at_s)
    by_stamp = sorted(ms, key=lambda m: m.t_true_s)
    assert by_delivery != by_stamp
    a = VehicleTracker(TrackerConfig(initial_source="uips"))
    b = VehicleTracker(TrackerConfig(initial_source="uips"))
    _feed(a, by_stamp)
    _feed(b, by_delivery)
    assert b.stats.replays > 50 and a.stats.replays == 0
    for t in (19.0, 19.5, 20.0, 21.0):  # inside the window and ahead of it
        ea, eb = a.predict_to(t), b.predict_to(t)
        assert ea is not None and eb is not None
        np.testing.assert_allclose(eb.position_ned_m, ea.position_ned_m, atol=1e-9)
        np.testing.assert_allclose(eb.velocity_ned_mps, ea.velocity_ned_mps, atol=1e-9)
        np.testing.assert_allclose(eb.covariance, ea.covariance, atol=1e-12)
    assert a.stats[UpdateOutcome.ACCEPTED] == b.stats[UpdateOutcome.ACCEPTED]


def test_late_samples_beat_applying_them_as_current() -> None:
    cfg = _variant("uips", latency_mean_s=0.15, latency_min_s=0.05, latency_std_s=0.05,
                   allow_reordering=True)  # fmt: skip
    results = {}
    for name, stamp_of in (("stamped", lambda m: m.t_true_s), ("naive", lambda m: m.deliver_at_s)):
        model = SensingModel(cfg, seed=4, vehicle="t")
        tracker = VehicleTracker(TrackerConfig(initial_source="uips"))
        times, errs, _ = simulate([model], tracker, 25.0, stamp_of=stamp_of)
        e = np.linalg.norm(errs[times > 3.0], axis=1)
        results[name] = float(np.sqrt(np.mean(e**2)))
    # naive lags by ~latency·speed = 0.3 m; stamped compensates the latency
    assert results["stamped"] < 0.12
    assert results["naive"] > 2.0 * results["stamped"], results


def test_too_old_duplicate_invalid_and_late_first_sample() -> None:
    tr = VehicleTracker(TrackerConfig(initial_source="mocap", history_s=1.0))
    cov = np.eye(3) * 1e-6
    assert tr.predict_to(0.0) is None
    assert tr.update(5.0, np.array([5.0, 0, 0]), cov, "mocap") is UpdateOutcome.INITIALISED
    # a sample older than the first one: re-initialises from it and replays the rest
    assert tr.update(4.0, np.array([4.0, 0, 0]), cov, "mocap") is UpdateOutcome.INITIALISED
    for k in range(1, 300):
        t = 5.0 + k / 100
        tr.update(t, np.array([t, 0, 0]), cov, "mocap")
    est = tr.predict_to(8.0)
    assert est is not None
    np.testing.assert_allclose(est.velocity_ned_mps, [1.0, 0, 0], atol=1e-3)
    assert tr.update(6.0, np.array([6.0, 0, 0]), cov, "mocap") is UpdateOutcome.TOO_OLD
    assert tr.update(7.5, np.array([7.5, 0, 0]), cov, "mocap") is UpdateOutcome.DUPLICATE
    nan = np.array([np.nan, 0, 0])
    assert tr.update(7.995, nan, cov, "mocap") is UpdateOutcome.INVALID
    assert tr.update(7.995, np.zeros(3), -cov, "mocap") is UpdateOutcome.INVALID
    assert tr.update(7.995, np.zeros(3), cov, "gps") is UpdateOutcome.IGNORED_SOURCE
    for outcome in (UpdateOutcome.TOO_OLD, UpdateOutcome.DUPLICATE, UpdateOutcome.IGNORED_SOURCE):
        assert tr.stats[outcome] == 1
    assert tr.stats[UpdateOutcome.INVALID] == 2


@settings(max_examples=30, deadline=None)
@given(queries=st.lists(st.floats(min_value=-5.0, max_value=30.0), min_size=1, max_size=20))
def test_predict_to_is_pure(queries: list[float]) -> None:
    ms = _gather(default_config("gps"), 12.0, seed=1)
    a = VehicleTracker(TrackerConfig(initial_source="gps"))
    b = VehicleTracker(TrackerConfig(initial_source="gps"))
    for m in ms[: len(ms) // 2]:
        a.add(m)
        b.add(m)
        for q in queries:
            a.predict_to(q)
    e1 = a.predict_to(12.0)
    for q in queries:
        a.predict_to(q)
    e2, eb = a.predict_to(12.0), b.predict_to(12.0)
    assert e1 is not None and e2 is not None and eb is not None
    np.testing.assert_array_equal(e1.position_ned_m, e2.position_ned_m)
    np.testing.assert_array_equal(e2.position_ned_m, eb.position_ned_m)
    np.testing.assert_array_equal(e2.covariance, eb.covariance)
    for m in ms[len(ms) // 2 :]:  # and the filter keeps working identically afterwards
        assert a.add(m) is b.add(m)
    np.testing.assert_array_equal(
        a.predict_to(13.0).position_ned_m, b.predict_to(13.0).position_ned_m
    )  # type: ignore[union-attr]


def test_predict_to_reports_stamp_age_and_growing_covariance() -> None:
    tr = VehicleTracker(TrackerConfig(initial_source="mocap"))
    _feed(tr, _gather(default_config("mocap"), 5.0))
    newest = tr.predict_to(5.0)
    assert newest is not None
    later = tr.predict_to(6.0)
    assert later is not None
    assert later.stamp_s == 6.0
    assert later.age_s == pytest.approx(6.0 - later.newest_measurement_stamp_s)
    assert later.newest_measurement_stamp_s <= 5.0
    assert np.trace(later.covariance[:3, :3]) > np.trace(newest.covariance[:3, :3])
    # CV extrapolation of the straight leg, consistent with the stated covariance (3σ)
    err = later.position_ned_m - truth(6.0)[0]
    assert np.linalg.norm(err) < 3.0 * math.sqrt(np.trace(later.covariance[:3, :3]))
    assert np.linalg.norm(err) < 0.1


SWITCH_T_S = 12.0


def _switch_run(cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray, list, VehicleTracker]:
    gps = SensingModel(
        _variant("gps", bias_std_ned_m=(1.0, 1.0, 1.0), outage_mean_interval_s=None),
        seed=2,
        vehicle="target",
    )
    mocap = SensingModel(default_config("mocap"), seed=2, vehicle="target")
    tracker = VehicleTracker(cfg, vehicle="target")

    def on_tick(t: float, tr: VehicleTracker) -> None:
        if abs(t - SWITCH_T_S) < 1e-9:
            tr.switch_source("mocap", t)

    times, errs, ests = simulate([gps, mocap], tracker, 25.0, on_tick=on_tick)
    return times, errs, ests, tracker


def test_bumpless_switch_gps_to_mocap() -> None:
    """Biased gps → mocap on a target in its turn: error drops, no output step.

    Bound: between consecutive 50 Hz outputs from the switch on, the output moves at most
    the target's own motion (2 m/s · 20 ms = 4 cm) + 5 cm.
    """
    cfg = TrackerConfig(initial_source="gps")
    times, errs, ests, tracker = _switch_run(cfg)
    e = np.linalg.norm(errs, axis=1)
    before = e[(times > 5.0) & (times < SWITCH_T_S)]
    assert before.mean() > 0.5, "the gps stream must carry an offset for this test to mean much"
    assert tracker.stats[UpdateOutcome.IGNORED_SOURCE] > 0  # mocap ignored before, gps after
    assert tracker.stats[UpdateOutcome.SWITCHED] == 1
    assert tracker.active_source == "mocap" and tracker.pending_source is None

    pos = np.array([x.position_ned_m for x in ests])
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    # from the step into the first mocap-based output on (gps updates before it step by up to
    # ~1 m at 10 Hz: that is gps, not the switch)
    i_sw = next(i for i, x in enumerate(ests) if x.source == "mocap")
    assert times[i_sw] >= SWITCH_T_S
    bound_m = V_MPS * OUT_DT_S + 0.05
    assert steps[i_sw - 1 :].max() < bound_m, steps[i_sw - 1 :].max()

    # the remaining offset is carried in the covariance while it decays
    i0 = int(np.searchsorted(times, SWITCH_T_S + 0.1))
    est0 = ests[i0]
    off = float(np.linalg.norm(est0.switch_offset_ned_m))
    assert off > 0.4
    assert np.trace(est0.covariance[:3, :3]) >= off**2
    # converged to mocap once the blend is over (1.5·|offset|/0.5 m/s ≤ ~10 s here)
    settled = e[times > SWITCH_T_S + 11.0]
    assert settled.max() < 0.02, settled.max()
    assert ests[-1].source == "mocap"
    assert np.all(ests[-1].switch_offset_ned_m == 0.0)


def test_hard_switch_would_step() -> None:
    """The same run without blending jumps by the gps offset: the bumpless test can fail."""
    cfg = TrackerConfig(initial_source="gps", switch_blend_s=0.0, switch_max_rate_mps=1e9)
    _, _, ests, _ = _switch_run(cfg)
    pos = np.array([x.position_ned_m for x in ests])
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    i_sw = next(i for i, x in enumerate(ests) if x.source == "mocap")
    assert steps[i_sw - 1] > 0.4  # the jump into the first mocap-based output


def test_switch_keeps_old_source_until_new_one_arrives() -> None:
    tr = VehicleTracker(TrackerConfig(initial_source="gps"))
    cov = np.eye(3) * 0.5
    for k in range(20):
        tr.update(k * 0.1, np.array([k * 0.1, 0, 0]), cov, "gps")
    tr.switch_source("uips", 2.0)
    assert tr.active_source == "gps" and tr.pending_source == "uips"
    assert tr.update(2.0, np.array([2.0, 0, 0]), cov, "gps") is UpdateOutcome.ACCEPTED
    assert tr.update(1.95, np.zeros(3), cov, "uips") is UpdateOutcome.IGNORED_SOURCE
    # the first uips sample stamped at/after the request switches; gps after it is ignored
    assert tr.update(2.05, np.array([2.3, 0, 0]), cov, "uips") is UpdateOutcome.SWITCHED
    assert tr.update(2.1, np.array([2.1, 0, 0]), cov, "gps") is UpdateOutcome.IGNORED_SOURCE
    # a late gps sample from before the switch still counts
    assert tr.update(2.02, np.array([2.02, 0, 0]), cov, "gps") is UpdateOutcome.ACCEPTED
    assert tr.active_source == "uips"


def test_switch_before_any_data_is_immediate() -> None:
    tr = VehicleTracker(TrackerConfig(initial_source="gps"))
    tr.switch_source("mocap", 0.0)
    assert tr.active_source == "mocap" and tr.pending_source is None
    cov = np.eye(3) * 1e-6
    assert tr.update(0.1, np.zeros(3), cov, "gps") is UpdateOutcome.IGNORED_SOURCE
    assert tr.update(0.1, np.zeros(3), cov, "mocap") is UpdateOutcome.INITIALISED


def test_gating_rejects_an_outlier_and_resets_after_a_real_jump() -> None:
    cfg = TrackerConfig(initial_source="mocap", reset_after_rejections=5)
    tr = VehicleTracker(cfg)
    cov = np.eye(3) * 1e-4  # 1 cm
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(100):
        t += 0.01
        tr.update(t, rng.normal(0.0, 0.01, 3), cov, "mocap")
    t += 0.01
    assert tr.update(t, np.array([10.0, 0, 0]), cov, "mocap") is UpdateOutcome.REJECTED
    assert tr.stats[UpdateOutcome.REJECTED] == 1
    est = tr.predict_to(t)
    assert est is not None and np.linalg.norm(est.position_ned_m) < 0.05
    for _ in range(20):  # back to normal: no more rejections
        t += 0.01
        assert tr.update(t, rng.normal(0.0, 0.01, 3), cov, "mocap") is UpdateOutcome.ACCEPTED
    # the target really is somewhere else (e.g. a relocalisation): not locked out forever
    outcomes = []
    for _ in range(8):
        t += 0.01
        outcomes.append(tr.update(t, np.array([5.0, 0, 0]), cov, "mocap"))
    assert outcomes[:4] == [UpdateOutcome.REJECTED] * 4
    assert outcomes[4] is UpdateOutcome.RESET
    assert all(o is UpdateOutcome.ACCEPTED for o in outcomes[5:])
    est = tr.predict_to(t)
    assert est is not None and abs(est.position_ned_m[0] - 5.0) < 0.05
    assert tr.stats[UpdateOutcome.RESET] == 1


def test_for_accel_bound() -> None:
    assert TrackerConfig.for_accel_bound(3.0).accel_psd_m2ps3 == pytest.approx(9.0)
    with pytest.raises(ValueError, match="-1"):
        TrackerConfig.for_accel_bound(-1.0)
