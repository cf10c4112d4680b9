"""The flight-model envelope (services.evaluation.flight_model) on flights whose truth is known:
a vehicle that is the model needs almost no ball, a disturbed one needs the disturbance's
ball, and the dead time that fits best is the vehicle's own."""

from __future__ import annotations

import numpy as np
import pytest

from services.evaluation import flight_model
from services.safety_filter.config import FilterConfig

pytestmark = pytest.mark.fast

# The loop without drag and integrator: its plan starts from the vehicle's exact state, so a
# vehicle that is the model deviates from it only by interpolation (with them, the plan's
# assumed steady integrator is itself a model error: see the last test).
CFG = FilterConfig(mode="robust", follower_drag_per_s=0.0, follower_integral_per_s2=0.0,
                   follower_integral_z_per_s2=0.0)
DT_S = 1e-3


def _fly(delay_s: float, disturbance_mps2: float = 0.0, seed: int = 0,
         cfg: FilterConfig = CFG) -> tuple:
    """The A5 loop stepped in 1 ms steps (written out here, independently of flight_plan), with
    setpoints every 0.2–1 s (≤ 3 m/s a horizontal axis) acting ``delay_s`` after their issue, and
    a constant unmodelled acceleration along north."""
    rng = np.random.default_rng(seed)
    t_cmd = np.cumsum(rng.uniform(0.2, 1.0, size=40))
    t_cmd = np.concatenate([[0.0], t_cmd])
    u_cmd = rng.uniform(-1.0, 1.0, size=(t_cmd.size, 3)) * np.array([3.0, 3.0, 0.8])
    n = int(t_cmd[-1] / DT_S)
    K = np.array([cfg.follower_gain_per_s] * 2 + [cfg.follower_gain_z_per_s])
    ki = np.array([cfg.follower_integral_per_s2] * 2 + [cfg.follower_integral_z_per_s2])
    cd = cfg.follower_drag_per_s
    x, v, i = np.zeros(3), np.zeros(3), np.zeros(3)
    ts, xs, vs = np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    for k in range(n):
        t = k * DT_S
        j = np.searchsorted(t_cmd, t - delay_s, side="right") - 1
        u = u_cmd[max(j, 0)] if t >= delay_s else np.zeros(3)
        demand = K * (u - v) + i
        size = float(np.linalg.norm(demand))
        if size > cfg.follower_accel_max_mps2:  # tilt-limited; the integrator frozen meanwhile
            demand *= cfg.follower_accel_max_mps2 / size
        else:
            i = i + ki * (u - v) * DT_S
        acc = demand - cd * v + np.array([disturbance_mps2, 0.0, 0.0])
        v = v + acc * DT_S
        x = x + v * DT_S
        ts[k], xs[k], vs[k] = t, x, v
    every = slice(None, None, 33)  # a 30 Hz estimate
    rec = flight_model.FlightRecord(
        setpoint_t_s=t_cmd, setpoint_ned_mps=u_cmd,
        estimate_t_s=ts[every], estimate_pos_ned_m=xs[every], estimate_vel_ned_mps=vs[every],
        truth_t_s=ts, truth_pos_ned_m=xs, truth_vel_ned_mps=vs,
    )
    return rec, (2.0, float(t_cmd[-1]) - 1.0)


def test_that_a_vehicle_that_is_the_model_needs_a_small_ball() -> None:
    rec, window = _fly(CFG.dead_time_s)
    env = flight_model.envelope(CFG, rec, window, start_step_s=0.5)
    # only the integrator's assumed steady start and the 30 Hz interpolation differ
    assert env.needed_slope_truth_mps < 0.1
    assert env.needed_slope_estimate_mps < 0.1
    # without drag the loop's fast pole is K
    assert env.ball_slope_mps == pytest.approx(
        CFG.v_follower_err_mps + CFG.backup_accel_err_mps2 / CFG.follower_gain_per_s)


def test_that_an_unmodelled_acceleration_shows_as_the_ball_it_needs() -> None:
    rec, window = _fly(CFG.dead_time_s, disturbance_mps2=1.0)
    env = flight_model.envelope(CFG, rec, window, start_step_s=0.5)
    # a constant 1 m/s² against a loop whose pole is K = 1.8/s: 0.56 m/s of velocity error
    # once settled, less before
    assert 0.3 < env.needed_slope_truth_mps < 0.6
    clean = flight_model.envelope(CFG, _fly(CFG.dead_time_s)[0], window, start_step_s=0.5)
    assert env.needed_slope_truth_mps > 3 * clean.needed_slope_truth_mps


def test_that_the_dead_time_that_fits_best_is_the_vehicles() -> None:
    rec, window = _fly(0.1)
    fit = flight_model.response_delay_s(CFG, rec, window, [0.0, 0.1, 0.2, 0.3],
                                        start_step_s=0.5)
    assert min(fit, key=fit.get) == 0.1
    assert fit[0.3] > 2 * fit[0.1]


def test_that_a_record_out_of_order_is_refused() -> None:
    rec, _ = _fly(0.1)
    with pytest.raises(ValueError, match="increasing"):
        flight_model.FlightRecord(**{**rec.__dict__, "truth_t_s": rec.truth_t_s[::-1]})


def test_that_the_plans_steady_integrator_is_a_model_error_of_its_own() -> None:
    """With PX4's integrator (k_i 0.4/s², a 7 s mode) the vehicle's integrator is rarely at the
    steady state c_d·v the plan starts from: that alone needs ~0.4 m/s of ball on these
    commands, a fifth of the default's 2.14."""
    full = FilterConfig(mode="robust")
    rec, window = _fly(full.dead_time_s, cfg=full)
    env = flight_model.envelope(full, rec, window, start_step_s=0.5)
    assert 0.2 < env.needed_slope_truth_mps < env.ball_slope_mps
