"""Follower multicopter: PX4's multicopter velocity loop flying a SIH-like quadrotor.

The model answers a velocity setpoint the way PX4 v1.15's ``mc_pos_control`` does in offboard
velocity mode, flying a point-mass quadrotor like PX4's SIH (1 kg, linear drag 1 N/(m/s)).

Controller (after ``PositionControl::_velocityControl`` / ``_accelerationControl``):

* velocity setpoint clamped to ``MPC_XY_VEL_MAX`` (norm) and ``MPC_Z_VEL_MAX_UP/DN``;
* ``acc_sp = P·(v_sp - v) + ∫I·e - D·v̇`` per axis; ``v̇`` is the velocity derivative low-pass
  filtered at ``MPC_VELD_LP`` (PX4 differentiates the estimated velocity, not the error);
* hover-thrust feed-forward: ``T = (a_z·Th/g - Th)/cos(tilt)``, thrust direction from
  ``(-a_x, -a_y, g)`` limited to ``MPC_TILTMAX_AIR``; collective thrust in
  ``[MPC_THR_MIN, MPC_THR_MAX]`` with vertical priority and ``MPC_THR_XY_MARG`` kept for xy;
* horizontal tracking anti-windup (gain ``2/P``), vertical conditional integration, ``|∫z| ≤ g``.

Vehicle: the thrust direction follows the commanded one through a first-order attitude loop
(``attitude_time_constant_s``) with a tilt-rate limit (``MC_PITCHRATE_MAX``); collective thrust
follows through the SIH motor lag (``SIH_T_TAU``); commands reach the vehicle after
``control_delay_s`` and the controller acts on a velocity ``estimator_delay_s`` old (lumped
latency of EKF, uORB, loop rates and the rate/rotor loops). Linear drag acts on airspeed
(``drag_per_s``·(v - wind)). Ground at z = 0 (NED: z cannot exceed 0).

Calibration (``python -m services.sim.vehicle_calibration`` prints it) against PX4 v1.15.4
SITL + SIH, 0 → 2 m/s north step from hover. Tuned: ``attitude_time_constant_s`` = 0.05 s,
``control_delay_s`` = 0.085 s, ``estimator_delay_s`` = 0.10 s; every MPC_/MC_/SIH value is the
PX4 default (drag 1/s, D = 0.2 kept). Model vs SITL: 10 % at 0.194 s (0.18-0.22), 50 % at
0.499 s (0.48-0.52), peak 3.17 m/s² at 0.265 s (3.1-3.3 at ~0.27), 90 % at 7.6 s (4.6-4.7:
not reachable with these gains and drag; the slow pole's share of the step is k/(P+k) ≈ 36 %,
which puts 90 % near 8 s), braking from 9.8 m/s peaks at 13.2 m/s² (~12), a 15 m/s command
peaks at 8.2 m/s² at 45° tilt (6-7) and is drag-limited to 9.8 m/s (SIH likewise).

Known simplifications: the EKF is perfect for control (the controller sees true velocity;
``estimate()`` adds the reported bias only); no rotor dynamics beyond a first-order lag, no
body-rate/inertia model, no thrust curve (``THR_MDL_FAC`` = 0), no hover-thrust estimator
(the true hover thrust equals ``MPC_THR_HOVER``), no take-off ramp (``MPC_TKO_RAMP_T``) or
spool-up, no ground effect, ground contact is inelastic with full friction.

Files: parameters in :mod:`services.sim.vehicle_params`, the numba kernels in
:mod:`services.sim.vehicle_kernels`, the step-response calibration in
:mod:`services.sim.vehicle_calibration`; this module is the Python API.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from services.sim.vehicle_kernels import (
    _ACC,
    _BODY_Z,
    _EPS,
    _GUST,
    _IMPACT,
    _LANDED,
    _N_STATE,
    _NO_GUSTS,
    _PITCH_PREV,
    _PITCH_RATE,
    _POS,
    _ROLL_PREV,
    _ROLL_RATE,
    _T_S,
    _THRUST,
    _VEL,
    _YAW,
    _YAW_RATE,
    _advance,
    _param_vector,
    _wrap_pi,
)
from services.sim.vehicle_params import SUBSTEP_S, Px4MulticopterParams, WindModel

__all__ = [
    "MulticopterModel",
    "Px4MulticopterParams",
    "VehicleEstimate",
    "VehicleTruth",
    "WindModel",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class VehicleTruth:
    """Ground truth of the follower (NED, SI units)."""

    t_s: float
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    acceleration_ned_mps2: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_radps: float  # Euler-angle rates (≈ body rates at small tilt)
    pitchspeed_radps: float
    yawspeed_radps: float
    landed: bool
    armed: bool
    thrust_normalized: float  # collective thrust, 0..1 as PX4 normalises it
    wind_ned_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class VehicleEstimate:
    """What PX4's EKF reports in LOCAL_POSITION_NED (and ATTITUDE yaw)."""

    t_s: float
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    yaw_rad: float

class MulticopterModel:
    """PX4-like multicopter answering velocity setpoints; integrate with :meth:`step`."""

    def __init__(
        self,
        params: Px4MulticopterParams | None = None,
        *,
        initial_position_ned_m: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
        initial_yaw_rad: float = 0.0,
        wind: WindModel | None = None,
        seed: int = 0,
    ) -> None:
        self.params = params if params is not None else Px4MulticopterParams()
        self.wind = wind if wind is not None else WindModel()
        p = self.params
        pos = np.array(initial_position_ned_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(pos)):
            raise ValueError("initial_position_ned_m must be finite")
        pos[2] = min(pos[2], 0.0)  # not below ground
        self._time_debt_s = 0.0
        self._armed = False
        s = np.zeros(_N_STATE)
        s[_POS : _POS + 3] = pos
        s[_YAW] = _wrap_pi(initial_yaw_rad)
        landed = pos[2] >= -_EPS
        s[_LANDED] = 1.0 if landed else 0.0
        # Start hovering when placed in the air, resting with motors off on the ground.
        s[_THRUST] = p.MPC_THR_HOVER if not landed else 0.0
        s[_BODY_Z : _BODY_Z + 3] = (0.0, 0.0, 1.0)
        self._s = s
        self._q = _param_vector(p, self.wind)
        self._counters = np.zeros(1, dtype=np.int64)
        n_est = round(p.estimator_delay_s / SUBSTEP_S)
        self._vel_history = np.zeros((n_est + 1, 3))
        n_delay = round(p.control_delay_s / SUBSTEP_S)
        self._delay_line = np.zeros((n_delay, 4))
        self._delay_line[:, 2] = 1.0  # idle: thrust axis down,
        self._delay_line[:, 3] = s[_THRUST]  # thrust as at start
        # Wind gusts and estimator bias are seeded and independent of each other.
        rng = np.random.default_rng(seed)
        self._wind_rng = np.random.default_rng(rng.integers(2**63))
        bias_rng = np.random.default_rng(rng.integers(2**63))
        self._bias_phase = bias_rng.uniform(0.0, 2.0 * math.pi, size=3)
        self._bias_period_s = bias_rng.uniform(20.0, 60.0, size=3)  # slowly varying
        self._bias_turn_sign = 1.0 if bias_rng.random() < 0.5 else -1.0
        # Zero substeps: compiles (or loads from the cache) now, not inside a caller's loop.
        _advance(
            s,
            self._q,
            self._counters,
            self._vel_history,
            self._delay_line,
            0,
            0.0,
            0.0,
            0.0,
            False,
            math.nan,
            math.nan,
            _NO_GUSTS,
        )

    # ----------------------------------------------------------------- public API

    @property
    def impact_speed_mps(self) -> float:
        """Vertical speed at the last ground contact."""
        return float(self._s[_IMPACT])

    @property
    def state(self) -> VehicleTruth:
        s = self._s
        return VehicleTruth(
            t_s=float(s[_T_S]),
            position_ned_m=s[_POS : _POS + 3].copy(),
            velocity_ned_mps=s[_VEL : _VEL + 3].copy(),
            acceleration_ned_mps2=s[_ACC : _ACC + 3].copy(),
            roll_rad=float(s[_ROLL_PREV]),
            pitch_rad=float(s[_PITCH_PREV]),
            yaw_rad=float(s[_YAW]),
            rollspeed_radps=float(s[_ROLL_RATE]),
            pitchspeed_radps=float(s[_PITCH_RATE]),
            yawspeed_radps=float(s[_YAW_RATE]),
            landed=bool(s[_LANDED]),
            armed=self._armed,
            thrust_normalized=float(s[_THRUST]),
            wind_ned_mps=self._wind_now(),
        )

    @property
    def tilt_rad(self) -> float:
        """Angle between the thrust axis and the vertical."""
        return math.acos(max(-1.0, min(1.0, float(self._s[_BODY_Z + 2]))))

    def estimate(self) -> VehicleEstimate:
        """EKF output: true position, velocity plus a slowly rotating bias of bounded size."""
        s = self._s
        t_s = float(s[_T_S])
        return VehicleEstimate(
            t_s=t_s,
            position_ned_m=s[_POS : _POS + 3].copy(),
            velocity_ned_mps=s[_VEL : _VEL + 3] + self.velocity_bias_ned_mps(t_s),
            yaw_rad=float(s[_YAW]),
        )

    def velocity_bias_ned_mps(self, t_s: float) -> np.ndarray:
        """The estimator's velocity bias at ``t_s``: magnitude within the configured range."""
        p = self.params
        lo, hi = p.ekf_velocity_bias_min_mps, p.ekf_velocity_bias_max_mps
        w = 2.0 * math.pi / self._bias_period_s
        mag = 0.5 * (lo + hi) + 0.5 * (hi - lo) * math.sin(w[0] * t_s + self._bias_phase[0])
        heading = self._bias_phase[1] + self._bias_turn_sign * w[1] * t_s
        elevation = 0.2 * math.sin(w[2] * t_s + self._bias_phase[2])  # mostly horizontal
        return mag * np.array(
            [
                math.cos(elevation) * math.cos(heading),
                math.cos(elevation) * math.sin(heading),
                math.sin(elevation),
            ]
        )

    def step(
        self,
        dt_s: float,
        velocity_setpoint_ned_mps: np.ndarray | None,
        *,
        armed: bool,
        yaw_setpoint_rad: float | None = None,
        yaw_rate_setpoint_radps: float | None = None,
    ) -> None:
        """Advance by ``dt_s`` holding the setpoint.

        ``velocity_setpoint_ned_mps``: None holds (zero velocity); a NaN component means that
        axis is not commanded and is held at zero velocity (PX4 itself rejects a velocity
        setpoint with NaN on a controlled axis; holding is the safe reading). Setpoints beyond
        the PX4 speed limits are clamped. ``armed=False``: motors off, integrators reset; on the
        ground the vehicle stays put, in the air it falls.
        """
        if not math.isfinite(dt_s) or dt_s < 0.0:
            raise ValueError(f"dt_s must be finite and >= 0, got {dt_s}")
        sp_x, sp_y, sp_z = self._limit_setpoint(velocity_setpoint_ned_mps)
        self._time_debt_s += dt_s
        n = int((self._time_debt_s + 1e-12) / SUBSTEP_S)
        self._time_debt_s = max(0.0, self._time_debt_s - n * SUBSTEP_S)
        armed = bool(armed)
        if armed != self._armed:
            logger.debug("vehicle %s at t=%.3f s", "armed" if armed else "disarmed", self._s[_T_S])
        self._armed = armed
        if n == 0:
            return
        normals = (
            self._wind_rng.standard_normal((n, 3)) if self.wind.gust_std_mps > 0.0 else _NO_GUSTS
        )
        yaw_sp = math.nan if yaw_setpoint_rad is None else float(yaw_setpoint_rad)
        yaw_rate_sp = (
            math.nan if yaw_rate_setpoint_radps is None else float(yaw_rate_setpoint_radps)
        )
        impact = _advance(
            self._s,
            self._q,
            self._counters,
            self._vel_history,
            self._delay_line,
            n,
            sp_x,
            sp_y,
            sp_z,
            armed,
            yaw_sp,
            yaw_rate_sp,
            normals,
        )
        if impact and self._s[_IMPACT] > 1.0:
            logger.warning("ground impact at %.1f m/s", self._s[_IMPACT])

    # ----------------------------------------------------------------- internals

    def _limit_setpoint(self, vel_sp: np.ndarray | None) -> tuple[float, float, float]:
        p = self.params
        if vel_sp is None:
            return 0.0, 0.0, 0.0
        v = np.asarray(vel_sp, dtype=float).reshape(3)
        x, y, z = float(v[0]), float(v[1]), float(v[2])
        if math.isinf(x) or math.isinf(y) or math.isinf(z):
            raise ValueError(f"velocity setpoint must not be infinite: {v}")
        x, y, z = (0.0 if math.isnan(c) else c for c in (x, y, z))
        speed_xy = math.hypot(x, y)
        if speed_xy > p.MPC_XY_VEL_MAX:
            x *= p.MPC_XY_VEL_MAX / speed_xy
            y *= p.MPC_XY_VEL_MAX / speed_xy
        z = min(max(z, -p.MPC_Z_VEL_MAX_UP), p.MPC_Z_VEL_MAX_DN)
        return x, y, z

    def _wind_now(self) -> np.ndarray:
        return np.asarray(self.wind.mean_ned_mps, dtype=float) + self._s[_GUST : _GUST + 3]

