"""Calibration of the follower model against PX4 v1.15.4 SITL + SIH (figures in
:mod:`services.sim.vehicle`'s docstring): ``python -m services.sim.vehicle_calibration``."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from services.sim.vehicle import MulticopterModel
from services.sim.vehicle_params import SUBSTEP_S, Px4MulticopterParams

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class StepResponseFigures:
    """0 → v north step from hover, as measured on PX4 SITL."""

    t10_s: float
    t50_s: float
    t90_s: float
    peak_accel_mps2: float
    t_peak_accel_s: float


def _crossing_time(t: np.ndarray, y: np.ndarray, level: float) -> float:
    idx = np.flatnonzero(y >= level)
    if idx.size == 0:
        return math.inf
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    # Linear interpolation between samples.
    return float(t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (y[i] - y[i - 1]))


def simulate_step(
    velocity_setpoint_ned_mps: tuple[float, float, float],
    duration_s: float,
    *,
    params: Px4MulticopterParams | None = None,
    initial_velocity_ned_mps: tuple[float, float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hover at 50 m (settled at an optional initial velocity), then hold a velocity step.

    Returns times (s, from the step), velocities (N, 3) and accelerations (N, 3).
    """
    model = MulticopterModel(params, initial_position_ned_m=(0.0, 0.0, -50.0))
    v0 = np.zeros(3) if initial_velocity_ned_mps is None else np.array(initial_velocity_ned_mps)
    model.step(30.0 if initial_velocity_ned_mps is not None else 1.0, v0, armed=True)
    t0 = model.state.t_s
    n = round(duration_s / SUBSTEP_S)
    ts = np.empty(n)
    vs = np.empty((n, 3))
    acs = np.empty((n, 3))
    sp = np.array(velocity_setpoint_ned_mps, dtype=float)
    for i in range(n):
        model.step(SUBSTEP_S, sp, armed=True)
        s = model.state
        ts[i] = s.t_s - t0
        vs[i] = s.velocity_ned_mps
        acs[i] = s.acceleration_ned_mps2
    return ts, vs, acs


def step_response_figures(
    params: Px4MulticopterParams | None = None, step_mps: float = 2.0
) -> StepResponseFigures:
    """Rise times and peak acceleration of a 0 → ``step_mps`` north step from hover."""
    t, v, a = simulate_step((step_mps, 0.0, 0.0), 8.0, params=params)
    vx = v[:, 0]
    i_peak = int(np.argmax(a[:, 0]))
    return StepResponseFigures(
        t10_s=_crossing_time(t, vx, 0.1 * step_mps),
        t50_s=_crossing_time(t, vx, 0.5 * step_mps),
        t90_s=_crossing_time(t, vx, 0.9 * step_mps),
        peak_accel_mps2=float(a[i_peak, 0]),
        t_peak_accel_s=float(t[i_peak]),
    )


def _main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    p = Px4MulticopterParams()
    f = step_response_figures(p)
    logger.info(
        "calibrated: attitude_time_constant_s=%.3f control_delay_s=%.3f estimator_delay_s=%.3f"
        " drag_per_s=%.2f",
        p.attitude_time_constant_s,
        p.control_delay_s,
        p.estimator_delay_s,
        p.drag_per_s,
    )
    logger.info("0 -> 2 m/s north step from hover      model     PX4 SITL (SIH)")
    logger.info("  10 %% rise            [s]          %6.3f    0.18-0.22", f.t10_s)
    logger.info("  50 %% rise            [s]          %6.3f    0.48-0.52", f.t50_s)
    logger.info("  90 %% rise            [s]          %6.3f    4.6-4.7", f.t90_s)
    logger.info("  peak acceleration   [m/s^2]      %6.3f    3.1-3.3", f.peak_accel_mps2)
    logger.info("  time of peak accel  [s]          %6.3f    ~0.27", f.t_peak_accel_s)
    _, v, a = simulate_step((15.0, 0.0, 0.0), 20.0, params=p)
    s = MulticopterModel(p, initial_position_ned_m=(0.0, 0.0, -50.0))
    s.step(1.0, np.zeros(3), armed=True)
    s.step(0.5, np.array([15.0, 0.0, 0.0]), armed=True)
    tilt_deg = math.degrees(s.tilt_rad)
    logger.info(
        "  15 m/s command: peak accel %.2f m/s^2, tilt after 0.5 s %.1f deg, "
        "speed after 20 s %.2f m/s (drag-limited)",
        a[:, 0].max(),
        tilt_deg,
        v[-1, 0],
    )
    _, v, _ = simulate_step((0.0, 0.0, -5.0), 10.0, params=p)
    logger.info("  climb command 5 m/s -> %.2f m/s (MPC_Z_VEL_MAX_UP 3)", -v[-1, 2])
    _, v, _ = simulate_step((0.0, 0.0, 5.0), 10.0, params=p)
    logger.info("  descent command 5 m/s -> %.2f m/s (MPC_Z_VEL_MAX_DN 1.5)", v[-1, 2])
    _, v, a = simulate_step(
        (0.0, 0.0, 0.0), 5.0, params=p, initial_velocity_ned_mps=(10.0, 0.0, 0.0)
    )
    logger.info(
        "  braking from %.1f m/s: peak deceleration %.2f m/s^2 (PX4 ~12)", v[0, 0], -a[:, 0].min()
    )


if __name__ == "__main__":
    _main()
