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
from services.safety_filter.cbf import (
    FilterConfig,
    FilterInputs,
    FilterStatus,
    Obstacle,
    SafetyFilter,
    constraint_rows,
    robust_terms,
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


@settings(max_examples=150, deadline=None)
@given(vec, vec, vel, vel, vel, st.floats(0.0, 3.0), st.floats(0.0, 0.5))
def test_that_robust_rows_are_finite_and_never_looser_than_aware(
    pf: np.ndarray,
    pt: np.ndarray,
    vt: np.ndarray,
    vf: np.ndarray,
    u: np.ndarray,
    sigma: float,
    age: float,
) -> None:
    inputs = _robust_inputs(pf, pt, vt, vf, u, sigma, age)
    robust = constraint_rows(FilterConfig(mode="robust"), inputs)
    aware = constraint_rows(FilterConfig(mode="aware"), inputs)
    for r in robust:
        assert np.all(np.isfinite(r.a)) and math.isfinite(r.b)
    assert robust[0].name == aware[0].name == "cbf:target"
    np.testing.assert_allclose(robust[0].a, aware[0].a)
    assert robust[0].b <= aware[0].b + 1e-12


@settings(max_examples=150, deadline=None)
@given(vec, vec, vel, vel, vel, st.floats(0.0, 2.0), vec, vel)
def test_that_returned_commands_satisfy_every_row(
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
    barrier_ok = all(r.slack(res.u_safe_ned_mps) >= -1e-6 for r in rows if r.kind == "barrier")
    if res.status in (FilterStatus.UNCHANGED, FilterStatus.FILTERED):
        assert all(r.slack(res.u_safe_ned_mps) >= -1e-6 for r in rows)
    else:
        assert res.status in (FilterStatus.RETREAT_INFEASIBLE, FilterStatus.RETREAT_COINCIDENT)
    if res.barrier_satisfied:  # a claim of safety must be true
        assert barrier_ok


def test_that_an_infeasible_robust_qp_reports_the_best_retreat() -> None:
    # Target 3.5 m ahead closing at 6 m/s while the follower still flies at it at 4 m/s.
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
    u = res.u_safe_ned_mps
    assert np.all(np.isfinite(u))
    assert u[0] < -cfg.v_xy_max_mps  # beyond the limits: safety wins over their shape
    assert res.barrier_satisfied
    for r in constraint_rows(cfg, inputs):
        if r.kind == "barrier":  # target and floor both hold
            assert r.slack(u) >= -1e-6


def test_that_robust_mode_needs_the_follower_velocity() -> None:
    inputs = FilterInputs(np.zeros(3), np.array([10.0, 0, 0]), np.zeros(3), np.zeros(3))
    res = SafetyFilter(FilterConfig(mode="robust")).filter(inputs)
    assert res.status is FilterStatus.RETREAT_BAD_INPUT


def test_that_the_margins_grow_with_age_and_sigma() -> None:
    cfg = FilterConfig(mode="robust")
    pf, vf = np.zeros(3), np.zeros(3)
    pt, vt = np.array([10.0, 0, 0]), np.zeros(3)
    base = robust_terms(cfg, pf, vf, pt, vt, np.zeros((6, 6)), 0.0, 3.0)[1]
    old = robust_terms(cfg, pf, vf, pt, vt, np.zeros((6, 6)), 0.3, 3.0)[1]
    noisy = robust_terms(cfg, pf, vf, pt, vt, np.eye(6), 0.0, 3.0)[1]
    assert old.h_m < base.h_m and noisy.h_m < base.h_m
    assert old.b_brake_mps < base.b_brake_mps and noisy.b_brake_mps < base.b_brake_mps


def _messages(
    now_s: float, age_s: float, sigma_m: float
) -> tuple[TrackState, VehicleState, VelocityCommand]:
    cov = np.diag([sigma_m**2] * 3 + [0.25] * 3).reshape(-1)
    track = TrackState(
        stamp=now_s,
        follower="f",
        target="t",
        source="gps",
        position_ned_m=(6.0, 0.0, -10.0),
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
    node = FilterNode(FilterNodeConfig(mode="robust"))
    now = 1000.0
    fresh = node.step(now, *_messages(now, 0.0, 0.1)).velocity_ned_mps[0]
    older = node.step(now, *_messages(now, 0.3, 0.1)).velocity_ned_mps[0]
    noisier = node.step(now, *_messages(now, 0.0, 1.0)).velocity_ned_mps[0]
    assert older < fresh and noisier < fresh
    aware = FilterNode(FilterNodeConfig(mode="aware")).step(now, *_messages(now, 0.0, 0.1))
    assert fresh < aware.velocity_ned_mps[0]  # robust is the stricter one


def test_that_the_robust_node_brakes_beyond_max_age() -> None:
    node = FilterNode(FilterNodeConfig(mode="robust", max_age_s=0.2, track_deadline_s=0.5))
    now = 1000.0
    out = node.step(now, *_messages(now, 0.3, 0.1))
    assert out.status is WireStatus.BRAKE_STALE_INPUT
    assert node.config.mode == "robust"
