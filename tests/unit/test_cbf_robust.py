"""Robust mode of the CBF-QP filter (docs/robust-cbf.md), flown on the real follower model.

The closed-loop tests step ``services.sim.vehicle.MulticopterModel`` (PX4 velocity loop with
latency, attitude lag, tilt limit, drag) at 50 Hz with the filter's command held between ticks,
and feed the filter the autopilot's *biased* velocity estimate, as in flight.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas.models import FilterStatus as WireStatus
from schemas.models import StateSource, TrackState, VehicleState, VelocityCommand
from services.safety_filter import backup, flight_plan
from services.safety_filter.cbf import (
    FilterConfig,
    FilterInputs,
    FilterStatus,
    Obstacle,
    SafetyFilter,
    constraint_rows,
)
from services.safety_filter.node import FilterNode, FilterNodeConfig
from services.sim.vehicle import MulticopterModel

DT_S = 0.02  # filter tick = command hold
D_MIN_M = 3.0
ALT_NED_M = -10.0


def _fly(
    mode: str,
    target_at: object,
    duration_s: float,
    u_des_at: object,
    *,
    cov: np.ndarray | None = None,
    start_ned_m: tuple[float, float, float] = (0.0, 0.0, ALT_NED_M),
    **config: object,
) -> tuple[np.ndarray, np.ndarray, list[FilterStatus]]:
    """Closed loop: returns true distances, true follower positions and statuses per tick."""
    model = MulticopterModel(initial_position_ned_m=start_ned_m, seed=3)
    model.step(2.0, np.zeros(3), armed=True)  # settle in hover
    f = SafetyFilter(FilterConfig(mode=mode, **config))  # type: ignore[arg-type]
    lams, positions, statuses = [], [], []
    t = 0.0
    while t < duration_s:
        p_t, v_t = target_at(t)  # type: ignore[operator]
        est = model.estimate()  # velocity carries the autopilot's 0.3-0.6 m/s bias
        u_des = u_des_at(est.position_ned_m, p_t, v_t)  # type: ignore[operator]
        res = f.filter(
            FilterInputs(
                est.position_ned_m,
                p_t,
                v_t,
                u_des,
                follower_velocity_ned_mps=est.velocity_ned_mps,
                target_covariance=cov,
            )
        )
        statuses.append(res.status)
        assert np.all(np.isfinite(res.u_safe_ned_mps))
        model.step(DT_S, res.u_safe_ned_mps, armed=True)
        t += DT_S
        p_t_true, _ = target_at(t)  # type: ignore[operator]
        pos = model.state.position_ned_m
        lams.append(float(np.linalg.norm(p_t_true - pos)))
        positions.append(pos)
    return np.array(lams), np.array(positions), statuses


def _charging_target(x0_m: float, a_mps2: float, v_max_mps: float = 4.0) -> object:
    """Target flying straight at the follower (−north), accelerating at a_mps2 up to v_max."""
    t_c = v_max_mps / a_mps2

    def at(t: float) -> tuple[np.ndarray, np.ndarray]:
        if t < t_c:
            x, v = x0_m - 0.5 * a_mps2 * t * t, -a_mps2 * t
        else:
            x, v = x0_m - 0.5 * a_mps2 * t_c * t_c - v_max_mps * (t - t_c), -v_max_mps
        return np.array([x, 0.0, ALT_NED_M]), np.array([v, 0.0, 0.0])

    return at


def _braking_target(x0_m: float, v0_mps: float, a_mps2: float, t_brake_s: float) -> object:
    """Target flying north at v0, braking at a_mps2 from t_brake_s to a stop."""
    t_stop = t_brake_s + v0_mps / a_mps2

    def at(t: float) -> tuple[np.ndarray, np.ndarray]:
        if t < t_brake_s:
            return np.array([x0_m + v0_mps * t, 0.0, ALT_NED_M]), np.array([v0_mps, 0.0, 0.0])
        tb = min(t, t_stop) - t_brake_s
        x = x0_m + v0_mps * t_brake_s + v0_mps * tb - 0.5 * a_mps2 * tb * tb
        return np.array([x, 0.0, ALT_NED_M]), np.array([v0_mps - a_mps2 * tb, 0.0, 0.0])

    return at


def _follow_law(p_f: np.ndarray, p_t: np.ndarray, v_t: np.ndarray) -> np.ndarray:
    """Nominal law: feed-forward plus P toward a stand-off of 3.5 m (inside the robust margin)."""
    r = p_t - p_f
    lam = float(np.linalg.norm(r))
    return v_t + 1.5 * (lam - 3.5) * r / lam


def _chase(p_f: np.ndarray, p_t: np.ndarray, v_t: np.ndarray) -> np.ndarray:
    """The paper's law u = r: drives straight at the target."""
    return p_t - p_f


def test_that_robust_mode_keeps_d_min_when_the_target_charges_at_worst_case_accel() -> None:
    target = _charging_target(x0_m=9.0, a_mps2=3.5)
    lams, _, _ = _fly("robust", target, 6.0, _chase)
    assert lams.min() >= D_MIN_M


def test_that_aware_mode_violates_d_min_there_because_it_ignores_the_lag() -> None:
    target = _charging_target(x0_m=9.0, a_mps2=3.5)
    lams, _, _ = _fly("aware", target, 6.0, _chase)
    assert lams.min() < D_MIN_M


def test_that_robust_mode_keeps_d_min_when_a_followed_target_brakes_hard() -> None:
    target = _braking_target(x0_m=5.0, v0_mps=4.0, a_mps2=3.5, t_brake_s=4.0)
    lams, _, _ = _fly("robust", target, 8.0, _follow_law)
    assert lams.min() >= D_MIN_M
    assert lams[-50:].mean() < 8.0  # not absurdly conservative once the target hovers


def test_that_aware_mode_violates_d_min_when_a_followed_target_brakes_hard() -> None:
    target = _braking_target(x0_m=5.0, v0_mps=4.0, a_mps2=3.5, t_brake_s=4.0)
    lams, _, _ = _fly("aware", target, 8.0, _follow_law)
    assert lams.min() < D_MIN_M


def _hover_target(t: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([8.0, 0.0, ALT_NED_M]), np.zeros(3)


def test_that_the_stand_off_grows_with_the_position_uncertainty() -> None:
    finals = []
    for sigma_m in (0.0, 0.5, 1.0):
        cov = np.diag([sigma_m**2] * 3 + [0.0] * 3)
        lams, _, _ = _fly("robust", _hover_target, 6.0, _chase, cov=cov)
        assert lams.min() >= D_MIN_M
        finals.append(lams[-1])
    k = FilterConfig().k_sigma_pos
    assert finals[1] > finals[0] + 0.5 * k * 0.5
    assert finals[2] > finals[1] + 0.5 * k * 0.5


def _far_target(t: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([200.0, 0.0, ALT_NED_M]), np.zeros(3)


def test_that_the_altitude_floor_holds_under_a_full_speed_descent() -> None:
    def descend(p_f: np.ndarray, p_t: np.ndarray, v_t: np.ndarray) -> np.ndarray:
        return np.array([0.0, 0.0, 1.5])  # PX4's MPC_Z_VEL_MAX_DN, straight down

    _, pos, _ = _fly("robust", _far_target, 8.0, descend, altitude_floor_m=7.0)
    assert (-pos[:, 2]).min() >= 7.0
    assert (-pos[:, 2]).min() < 8.5  # it did descend toward the floor


def test_that_the_geofence_holds_when_commanded_through_it() -> None:
    def dash(p_f: np.ndarray, p_t: np.ndarray, v_t: np.ndarray) -> np.ndarray:
        return np.array([6.0, -6.0, 0.0])

    fence = ((-50.0, -10.0, -40.0), (15.0, 50.0, 0.0))
    _, pos, _ = _fly("robust", _far_target, 8.0, dash, geofence_ned_m=fence)
    assert pos[:, 0].max() <= 15.0
    assert pos[:, 1].min() >= -10.0
    assert pos[:, 0].max() > 10.0  # it did fly toward the fence


def test_that_the_geofence_without_robust_mode_is_still_a_row() -> None:
    cfg = FilterConfig(mode="aware", geofence_ned_m=((-5.0, -5.0, -20.0), (5.0, 5.0, 0.0)))
    rows = constraint_rows(
        cfg,
        FilterInputs(np.array([4.0, 0, -10]), np.array([50.0, 0, -10]), np.zeros(3), np.zeros(3)),
    )
    fence = {r.name: r for r in rows if r.name.startswith("fence:")}
    assert set(fence) == {f"fence:{a}_{s}" for a in "xyz" for s in ("min", "max")}
    assert fence["fence:x_max"].b == pytest.approx(cfg.alpha_per_s * 1.0)
    assert all(r.kind == "barrier" for r in fence.values())


vec = st.tuples(*[st.floats(-20.0, 20.0)] * 3).map(np.array)
vel = st.tuples(*[st.floats(-8.0, 8.0)] * 3).map(np.array)


def _robust_inputs(
    pf: np.ndarray,
    pt: np.ndarray,
    vt: np.ndarray,
    vf: np.ndarray,
    u: np.ndarray,
    sigma: float,
    age: float,
    obstacles: tuple[Obstacle, ...] = (),
) -> FilterInputs:
    cov = np.diag([sigma**2] * 3 + [(2 * sigma) ** 2] * 3)
    return FilterInputs(pf, pt, vt, u, obstacles, vf, cov, age)


def _reference_certificate(cfg: FilterConfig, inputs: FilterInputs, u: np.ndarray) -> float:
    """The certificate of command u for a filter with no past, in plain numpy (independent of
    the compiled kernel): the best escape direction's value."""
    pf = np.asarray(inputs.follower_position_ned_m, dtype=float)
    vf = np.asarray(inputs.follower_velocity_ned_mps, dtype=float)
    others = backup._others_for_backup(cfg, inputs)
    r = others[0].position_ned_m - pf
    lam = float(np.linalg.norm(r))
    n = r / lam if lam > cfg.coincident_tol_m else np.array([0.0, 0.0, 1.0])
    plan = flight_plan._Plan(cfg, pf, vf, [])
    dirs = flight_plan._directions(n)
    ub = dirs * flight_plan._max_speed_along(cfg, dirs)[:, None]
    floor = None if cfg.altitude_floor_m is None else -cfg.altitude_floor_m
    vals = backup.backup_certificate_reference(cfg, plan, others, np.tile(u, (len(dirs), 1)), ub, floor)
    return float(np.max(vals))


@settings(max_examples=100, deadline=None)
@given(vec, vec, vel, vel, vel, st.floats(0.0, 3.0), st.floats(0.0, 0.5))
def test_that_robust_rows_are_finite_and_a_state_inside_the_margin_is_never_certified(
    pf: np.ndarray,
    pt: np.ndarray,
    vt: np.ndarray,
    vf: np.ndarray,
    u: np.ndarray,
    sigma: float,
    age: float,
) -> None:
    # Replaces "never looser than aware": the aware row asks for a retreat along n, which
    # from below a diving target is straight down at more than PX4 can descend; the 3-D
    # barrier escapes sideways instead, so it is not row-wise stricter than aware any more.
    inputs = _robust_inputs(pf, pt, vt, vf, u, sigma, age)
    cfg = FilterConfig(mode="robust")
    rows = constraint_rows(cfg, inputs)
    for r in rows:
        assert np.all(np.isfinite(r.a)) and math.isfinite(r.b)
    assert rows[0].name == "cbf:target"
    res = SafetyFilter(cfg).filter(inputs)
    assert np.all(np.isfinite(res.u_safe_ned_mps))
    other = backup._others_for_backup(cfg, inputs)[0]
    lam = float(np.linalg.norm(pt - pf))
    margin = other.margin_along_m(pt - pf) if lam > 1e-9 else other.margin_m
    if lam - margin - backup._GRID_TOL_M < cfg.d_min_m:
        assert not res.barrier_satisfied and not res.certificate_m >= 0.0


@settings(max_examples=100, deadline=None)
@given(vec, vec, vel, vel, vel, st.floats(0.0, 2.0), vec, vel)
def test_that_a_command_claimed_safe_has_an_escape_in_the_reference_certificate(
    pf: np.ndarray,
    pt: np.ndarray,
    vt: np.ndarray,
    vf: np.ndarray,
    u: np.ndarray,
    sigma: float,
    po: np.ndarray,
    vo: np.ndarray,
) -> None:
    cfg = FilterConfig(
        mode="robust",
        altitude_floor_m=-25.0,
        geofence_ned_m=((-40.0, -40.0, -40.0), (40.0, 40.0, 30.0)),
    )
    inputs = _robust_inputs(pf, pt, vt, vf, u, sigma, 0.1, (Obstacle(po, vo, name="other"),))
    res = SafetyFilter(cfg).filter(inputs)
    assert np.all(np.isfinite(res.u_safe_ned_mps))
    rows = constraint_rows(cfg, inputs)
    assert {"cbf:target", "cbf:other", "floor", "fence:x_max"} <= {r.name for r in rows}
    assert res.barrier_satisfied == (res.certificate_m >= 0.0)
    if res.barrier_satisfied:  # a claim of safety must be true, checked independently
        assert _reference_certificate(cfg, inputs, res.u_safe_ned_mps) >= -1e-9
    if res.status in (FilterStatus.UNCHANGED, FilterStatus.FILTERED):
        planes = [r for r in rows if r.name == "floor" or r.name.startswith("fence:")]
        assert all(r.slack(res.u_safe_ned_mps) >= -1e-6 for r in planes)
    else:
        assert res.status in (FilterStatus.RETREAT_INFEASIBLE, FilterStatus.RETREAT_COINCIDENT)


@pytest.mark.fast
@settings(max_examples=60, deadline=None)
@given(vec, vec, vel, vel, vel, vel, st.floats(0.0, 2.0), st.floats(0.0, 0.5))
def test_that_the_compiled_certificate_equals_the_numpy_reference(
    pf: np.ndarray,
    pt: np.ndarray,
    vt: np.ndarray,
    vf: np.ndarray,
    u: np.ndarray,
    hist: np.ndarray,
    sigma: float,
    age: float,
) -> None:
    cfg = FilterConfig(mode="robust")
    inputs = _robust_inputs(pf, pt, vt, vf, u, sigma, age)
    others = backup._others_for_backup(cfg, inputs)
    plan = flight_plan._Plan(cfg, pf, vf, [hist] * 7)
    dirs = flight_plan._directions(np.array([0.6, 0.0, -0.8]))
    ub = dirs * flight_plan._max_speed_along(cfg, dirs)[:, None]
    cands = np.tile(u, (len(dirs), 1))
    fast, _ = backup.backup_certificate(cfg, plan, others, cands, ub, -2.0)
    ref = backup.backup_certificate_reference(cfg, plan, others, cands, ub, -2.0)
    assert np.array_equal(np.isinf(fast.value_m), np.isinf(ref))
    ok = np.isfinite(ref)
    np.testing.assert_allclose(fast.value_m[ok], ref[ok], atol=1e-9)


def test_that_an_uncertifiable_state_reports_it_and_flees() -> None:
    # Target 3.5 m ahead closing at 6 m/s (beyond its speed bound) while the follower still
    # flies at it at 4 m/s: no escape is certified; the filter says so and flees anyway.
    inputs = FilterInputs(
        np.array([0.0, 0.0, -10.0]),
        np.array([3.5, 0.0, -10.0]),
        np.array([-6.0, 0.0, 0.0]),
        np.array([4.0, 0.0, 0.0]),
        follower_velocity_ned_mps=np.array([4.0, 0.0, 0.0]),
    )
    cfg = FilterConfig(mode="robust", altitude_floor_m=2.0)
    res = SafetyFilter(cfg).filter(inputs)
    assert res.status is FilterStatus.RETREAT_INFEASIBLE
    assert not res.barrier_satisfied and not res.certificate_m >= 0.0
    u = res.u_safe_ned_mps
    assert np.all(np.isfinite(u))
    assert u[0] <= 1e-9  # never toward the target (sideways or back: the best escape)
    assert float(np.linalg.norm(u[:2])) >= 0.9 * cfg.backup_speed_xy_mps  # at full speed


def test_that_robust_mode_needs_the_follower_velocity() -> None:
    inputs = FilterInputs(np.zeros(3), np.array([10.0, 0, 0]), np.zeros(3), np.zeros(3))
    res = SafetyFilter(FilterConfig(mode="robust")).filter(inputs)
    assert res.status is FilterStatus.RETREAT_BAD_INPUT


def test_that_the_certificate_shrinks_with_age_and_sigma() -> None:
    cfg = FilterConfig(mode="robust")

    def cert(cov: np.ndarray, age: float) -> float:
        inputs = FilterInputs(
            np.array([0.0, 0.0, -10.0]),
            np.array([10.0, 0, -10]),
            np.zeros(3),
            np.zeros(3),
            follower_velocity_ned_mps=np.zeros(3),
            target_covariance=cov,
            target_age_s=age,
        )
        return SafetyFilter(cfg).filter(inputs).certificate_m

    base = cert(np.zeros((6, 6)), 0.0)
    assert cert(np.zeros((6, 6)), 0.3) < base
    assert cert(np.eye(6), 0.0) < base


def _diving_target(elevation_deg: float, range_m: float, speed_mps: float) -> object:
    """Target above the follower at ``elevation_deg``, flying straight at the follower's
    start at ``speed_mps`` (reached at 3.5 m/s² from rest), through it and on."""
    el = math.radians(elevation_deg)
    start = np.array([range_m * math.cos(el), 0.0, ALT_NED_M - range_m * math.sin(el)])
    d = -start + np.array([0.0, 0.0, ALT_NED_M])
    d /= np.linalg.norm(d)
    t_c = speed_mps / 3.5

    def at(t: float) -> tuple[np.ndarray, np.ndarray]:
        if t < t_c:
            return start + d * 0.5 * 3.5 * t * t, d * 3.5 * t
        return start + d * (0.5 * 3.5 * t_c * t_c + speed_mps * (t - t_c)), d * speed_mps

    return at


@pytest.mark.parametrize("elevation_deg", [30.0, 50.0, 90.0])
def test_that_robust_mode_keeps_d_min_against_a_target_diving_from_above(
    elevation_deg: float,
) -> None:
    # The geometry: 20-90° above, descending at 3.5 m/s; PX4 descends at 1.5 m/s, so
    # the only escape is sideways, and it has to start early enough.
    target = _diving_target(elevation_deg, 9.0, 3.5)
    lams, pos, _ = _fly("robust", target, 7.0, _follow_law)
    assert lams.min() >= D_MIN_M
    assert (-pos[:, 2]).min() >= 2.0  # and the escape did not end in the ground


def test_that_aware_mode_lets_a_target_diving_from_above_inside_d_min() -> None:
    target = _diving_target(90.0, 9.0, 3.5)
    lams, _, _ = _fly("aware", target, 7.0, _follow_law)
    assert lams.min() < D_MIN_M


TARGET_AHEAD_M = 9.0  # far enough that a fresh, precise track lets the follower approach


def _messages(
    now_s: float, age_s: float, sigma_m: float
) -> tuple[TrackState, VehicleState, VelocityCommand]:
    cov = np.diag([sigma_m**2] * 3 + [0.25] * 3).reshape(-1)
    track = TrackState(
        stamp=now_s,
        follower="f",
        target="t",
        source="gps",
        position_ned_m=(TARGET_AHEAD_M, 0.0, -10.0),
        velocity_ned_mps=(0.0, 0.0, 0.0),
        covariance=tuple(float(x) for x in cov),
        newest_measurement_stamp=now_s - age_s,
        measurement_age_s=age_s,
        oldest_input_stamp=now_s - age_s,
    )
    state = VehicleState(
        stamp=now_s,
        vehicle="f",
        source=StateSource.AUTOPILOT,
        position_ned_m=(0.0, 0.0, -10.0),
        velocity_ned_mps=(2.0, 0.0, 0.0),
    )
    desired = VelocityCommand(
        stamp=now_s,
        follower="f",
        velocity_ned_mps=(3.0, 0.0, 0.0),
        law="paper",
        input_stamp=now_s,
    )
    return track, state, desired


def test_that_the_node_passes_covariance_and_age_to_robust_mode() -> None:
    # One node per case: the robust filter replays the commands it sent (its dead time).
    now = 1000.0

    def first(age: float, sigma: float) -> float:
        node = FilterNode(FilterNodeConfig(mode="robust"))
        return node.step(now, *_messages(now, age, sigma)).velocity_ned_mps[0]

    fresh, older, noisier = first(0.0, 0.1), first(0.3, 0.1), first(0.0, 1.0)
    assert older < fresh and noisier < fresh
    aware = FilterNode(FilterNodeConfig(mode="aware")).step(now, *_messages(now, 0.0, 0.1))
    assert fresh <= aware.velocity_ned_mps[0]  # robust is not the looser one here


def test_that_the_robust_node_brakes_beyond_max_age() -> None:
    node = FilterNode(FilterNodeConfig(mode="robust", max_age_s=0.2, track_deadline_s=0.5))
    now = 1000.0
    out = node.step(now, *_messages(now, 0.3, 0.1))
    assert out.status is WireStatus.BRAKE_STALE_INPUT
    assert node.config.mode == "robust"
