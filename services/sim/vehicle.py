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

Calibration (``python -m services.sim.vehicle`` prints it) against PX4 v1.15.4 SITL + SIH,
0 → 2 m/s north step from hover. Tuned: ``attitude_time_constant_s`` = 0.05 s,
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
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

logger = logging.getLogger(__name__)

G_MPS2 = 9.80665  # PX4 CONSTANTS_ONE_G
SUBSTEP_S = 0.0025  # fixed integration step: results do not depend on the caller's dt
_EPS = 1e-9


@dataclass(frozen=True)
class Px4MulticopterParams:
    """PX4 parameters (PX4 names, PX4 v1.15 defaults) plus the simulated airframe."""

    MPC_XY_VEL_P_ACC: float = 1.8
    MPC_XY_VEL_I_ACC: float = 0.4
    MPC_XY_VEL_D_ACC: float = 0.2
    MPC_Z_VEL_P_ACC: float = 4.0
    MPC_Z_VEL_I_ACC: float = 2.0
    MPC_Z_VEL_D_ACC: float = 0.0
    MPC_XY_VEL_MAX: float = 12.0  # m/s
    MPC_Z_VEL_MAX_UP: float = 3.0  # m/s
    MPC_Z_VEL_MAX_DN: float = 1.5  # m/s
    MPC_TILTMAX_AIR: float = 45.0  # deg
    MPC_THR_HOVER: float = 0.5  # normalised; the model's true hover thrust
    MPC_THR_MIN: float = 0.12
    MPC_THR_MAX: float = 1.0
    MPC_THR_XY_MARG: float = 0.3
    MPC_VELD_LP: float = 5.0  # Hz, low-pass on the velocity derivative for the D term
    MC_YAW_P: float = 2.8  # 1/s
    MC_YAWRATE_MAX: float = 200.0  # deg/s
    MC_PITCHRATE_MAX: float = 220.0  # deg/s, used as the tilt-rate limit (roll is the same)
    SIH_T_TAU: float = 0.05  # s, motor (collective thrust) time constant
    mass_kg: float = 1.0  # SIH_MASS
    drag_per_s: float = 1.0  # SIH_KDV / SIH_MASS: linear drag against airspeed
    # Calibrated (see module docstring): attitude loop lag and the two loop latencies.
    attitude_time_constant_s: float = 0.05  # thrust-direction lag (attitude + rate loops)
    control_delay_s: float = 0.085  # setpoint -> thrust/attitude command latency
    estimator_delay_s: float = 0.10  # age of the velocity the controller acts on
    # What LOCAL_POSITION_NED reports: velocity with a slowly varying bias in this range.
    ekf_velocity_bias_min_mps: float = 0.3
    ekf_velocity_bias_max_mps: float = 0.6

    def __post_init__(self) -> None:
        if not 0.0 < self.MPC_THR_HOVER < self.MPC_THR_MAX <= 1.0:
            raise ValueError("need 0 < MPC_THR_HOVER < MPC_THR_MAX <= 1")
        if not 0.0 < self.MPC_TILTMAX_AIR < 90.0:
            raise ValueError("MPC_TILTMAX_AIR must be in (0, 90) deg")
        if self.attitude_time_constant_s <= 0.0 or self.SIH_T_TAU <= 0.0:
            raise ValueError("time constants must be positive")
        if self.control_delay_s < 0.0 or self.drag_per_s < 0.0:
            raise ValueError("control_delay_s and drag_per_s must be >= 0")
        if not 0.0 <= self.ekf_velocity_bias_min_mps <= self.ekf_velocity_bias_max_mps:
            raise ValueError("need 0 <= ekf_velocity_bias_min_mps <= ekf_velocity_bias_max_mps")


@dataclass(frozen=True)
class WindModel:
    """Wind in NED: a constant plus first-order Gauss-Markov gusts per axis (zero by default)."""

    mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0  # stationary standard deviation of each gust component
    gust_time_constant_s: float = 2.0

    def __post_init__(self) -> None:
        if self.gust_std_mps < 0.0 or self.gust_time_constant_s <= 0.0:
            raise ValueError("gust_std_mps must be >= 0 and gust_time_constant_s > 0")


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


def _wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def _euler_from_body_z(body_z: np.ndarray, yaw_rad: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw of the attitude with body z axis ``body_z`` and heading ``yaw_rad``.

    Same construction as PX4's ``ControlMath::bodyzToAttitude``.
    """
    # Cross products written out on floats: np.cross on 3-vectors costs ~10x more and this
    # runs every 2.5 ms substep (it was a third of the lock-step sweep's time).
    zx, zy, zz = float(body_z[0]), float(body_z[1]), float(body_z[2])
    yx, yy = -math.sin(yaw_rad), math.cos(yaw_rad)  # y_c = (yx, yy, 0)
    bx, by, bz = yy * zz, -yx * zz, yx * zy - yy * zx  # body_x = y_c x body_z
    norm = math.sqrt(bx * bx + by * by + bz * bz)
    bx, by, bz = bx / norm, by / norm, bz / norm
    body_y_z = zx * by - zy * bx  # z component of body_z x body_x
    # R columns are body axes in NED; ZYX Euler angles.
    roll = math.atan2(body_y_z, zz)
    pitch = math.asin(max(-1.0, min(1.0, -bz)))
    yaw = math.atan2(by, bx)
    return roll, pitch, yaw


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
        self._t_s = 0.0
        self._time_debt_s = 0.0
        self._pos = pos
        self._vel = np.zeros(3)
        self._acc = np.zeros(3)
        self._yaw = _wrap_pi(initial_yaw_rad)
        self._yaw_rate = 0.0
        self._landed = pos[2] >= -_EPS
        self._armed = False
        airborne = not self._landed
        # Start hovering when placed in the air, resting with motors off on the ground.
        self._thrust = p.MPC_THR_HOVER if airborne else 0.0
        self._body_z = np.array([0.0, 0.0, 1.0])
        self._vel_int = np.zeros(3)
        self._vel_dot_f = np.zeros(3)
        self._vel_prev = np.zeros(3)
        self._euler_prev = (0.0, 0.0, self._yaw)
        self._euler_rates = (0.0, 0.0, 0.0)
        n_est = round(p.estimator_delay_s / SUBSTEP_S)
        self._vel_history: deque[np.ndarray] = deque([np.zeros(3)] * (n_est + 1), maxlen=n_est + 1)
        n_delay = round(p.control_delay_s / SUBSTEP_S)
        idle = (np.array([0.0, 0.0, 1.0]), self._thrust)
        self._delay_line: deque[tuple[np.ndarray, float]] = deque(
            [idle] * n_delay, maxlen=n_delay + 1
        )
        # Wind gusts and estimator bias are seeded and independent of each other.
        rng = np.random.default_rng(seed)
        self._wind_rng = np.random.default_rng(rng.integers(2**63))
        self._gust = np.zeros(3)
        bias_rng = np.random.default_rng(rng.integers(2**63))
        self._bias_phase = bias_rng.uniform(0.0, 2.0 * math.pi, size=3)
        self._bias_period_s = bias_rng.uniform(20.0, 60.0, size=3)  # slowly varying
        self._bias_turn_sign = 1.0 if bias_rng.random() < 0.5 else -1.0
        self.impact_speed_mps = 0.0  # vertical speed at the last ground contact

    # ----------------------------------------------------------------- public API

    @property
    def state(self) -> VehicleTruth:
        roll, pitch, _ = _euler_from_body_z(self._body_z, self._yaw)
        return VehicleTruth(
            t_s=self._t_s,
            position_ned_m=self._pos.copy(),
            velocity_ned_mps=self._vel.copy(),
            acceleration_ned_mps2=self._acc.copy(),
            roll_rad=roll,
            pitch_rad=pitch,
            yaw_rad=self._yaw,
            rollspeed_radps=self._euler_rates[0],
            pitchspeed_radps=self._euler_rates[1],
            yawspeed_radps=self._yaw_rate,
            landed=self._landed,
            armed=self._armed,
            thrust_normalized=self._thrust,
            wind_ned_mps=self._wind_now(),
        )

    def estimate(self) -> VehicleEstimate:
        """EKF output: true position, velocity plus a slowly rotating bias of bounded size."""
        return VehicleEstimate(
            t_s=self._t_s,
            position_ned_m=self._pos.copy(),
            velocity_ned_mps=self._vel + self.velocity_bias_ned_mps(self._t_s),
            yaw_rad=self._yaw,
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
        vel_sp = self._limit_setpoint(velocity_setpoint_ned_mps)
        self._time_debt_s += dt_s
        n = int((self._time_debt_s + 1e-12) / SUBSTEP_S)
        self._time_debt_s = max(0.0, self._time_debt_s - n * SUBSTEP_S)
        if armed != self._armed:
            logger.debug("vehicle %s at t=%.3f s", "armed" if armed else "disarmed", self._t_s)
        self._armed = armed
        for _ in range(n):
            self._substep(vel_sp, armed, yaw_setpoint_rad, yaw_rate_setpoint_radps)

    # ----------------------------------------------------------------- internals

    def _limit_setpoint(self, vel_sp: np.ndarray | None) -> np.ndarray:
        p = self.params
        if vel_sp is None:
            return np.zeros(3)
        v = np.array(vel_sp, dtype=float).reshape(3)
        if np.any(np.isinf(v)):
            raise ValueError(f"velocity setpoint must not be infinite: {v}")
        v = np.where(np.isnan(v), 0.0, v)
        speed_xy = math.hypot(v[0], v[1])
        if speed_xy > p.MPC_XY_VEL_MAX:
            v[:2] *= p.MPC_XY_VEL_MAX / speed_xy
        v[2] = min(max(v[2], -p.MPC_Z_VEL_MAX_UP), p.MPC_Z_VEL_MAX_DN)
        return v

    def _wind_now(self) -> np.ndarray:
        return np.asarray(self.wind.mean_ned_mps, dtype=float) + self._gust

    def _update_gust(self, h: float) -> None:
        w = self.wind
        if w.gust_std_mps <= 0.0:
            return
        a = math.exp(-h / w.gust_time_constant_s)
        self._gust = a * self._gust + w.gust_std_mps * math.sqrt(1.0 - a * a) * (
            self._wind_rng.standard_normal(3)
        )

    def _velocity_control(self, vel_sp: np.ndarray, h: float) -> np.ndarray:
        """One PX4 velocity-control update; returns the thrust setpoint (NED, normalised)."""
        p = self.params
        kp = np.array([p.MPC_XY_VEL_P_ACC, p.MPC_XY_VEL_P_ACC, p.MPC_Z_VEL_P_ACC])
        ki = np.array([p.MPC_XY_VEL_I_ACC, p.MPC_XY_VEL_I_ACC, p.MPC_Z_VEL_I_ACC])
        kd = np.array([p.MPC_XY_VEL_D_ACC, p.MPC_XY_VEL_D_ACC, p.MPC_Z_VEL_D_ACC])
        th = p.MPC_THR_HOVER
        vel_err = vel_sp - self._vel_meas
        acc_sp = kp * vel_err + self._vel_int - kd * self._vel_dot_f

        # _accelerationControl: attitude from the xy acceleration, gravity assumed vertical.
        body_z = np.array([-acc_sp[0], -acc_sp[1], G_MPS2])
        body_z /= np.linalg.norm(body_z)
        tilt_max = math.radians(p.MPC_TILTMAX_AIR)
        if body_z[2] < math.cos(tilt_max):
            hn = math.hypot(body_z[0], body_z[1])
            body_z = np.array(
                [
                    body_z[0] / hn * math.sin(tilt_max),
                    body_z[1] / hn * math.sin(tilt_max),
                    math.cos(tilt_max),
                ]
            )
        collective = (acc_sp[2] * th / G_MPS2 - th) / body_z[2]
        collective = min(collective, -p.MPC_THR_MIN)
        thr_sp = body_z * collective

        # Vertical anti-windup: stop integrating into a thrust limit.
        if (thr_sp[2] >= -p.MPC_THR_MIN and vel_err[2] >= 0.0) or (
            thr_sp[2] <= -p.MPC_THR_MAX and vel_err[2] <= 0.0
        ):
            vel_err[2] = 0.0

        # Vertical priority with a horizontal margin, then saturate xy.
        thr_xy_norm = math.hypot(thr_sp[0], thr_sp[1])
        thr_max_sq = p.MPC_THR_MAX**2
        allocated_xy = min(thr_xy_norm, p.MPC_THR_XY_MARG)
        thr_sp[2] = max(thr_sp[2], -math.sqrt(thr_max_sq - allocated_xy**2))
        thr_max_xy = math.sqrt(max(thr_max_sq - thr_sp[2] ** 2, 0.0))
        if thr_xy_norm > thr_max_xy:
            thr_sp[:2] *= thr_max_xy / thr_xy_norm

        # Tracking anti-windup horizontally (Rundqwist), as PX4.
        acc_xy_produced = thr_sp[:2] * (G_MPS2 / th)
        acc_xy = acc_sp[:2]
        acc_limited_xy = (
            acc_xy_produced if acc_xy @ acc_xy > acc_xy_produced @ acc_xy_produced else acc_xy
        )
        arw_gain = 2.0 / p.MPC_XY_VEL_P_ACC
        vel_err[:2] = vel_err[:2] - arw_gain * (acc_xy - acc_limited_xy)
        self._vel_int += vel_err * ki * h
        self._vel_int[2] = math.copysign(min(abs(self._vel_int[2]), G_MPS2), self._vel_int[2])
        return thr_sp

    def _attitude_step(self, body_z_sp: np.ndarray, h: float) -> None:
        """Rotate the body z axis toward its setpoint: first-order loop with a rate limit."""
        p = self.params
        b = self._body_z
        cos_angle = max(-1.0, min(1.0, float(b @ body_z_sp)))
        angle = math.acos(cos_angle)
        if angle < 1e-9:
            self._body_z = body_z_sp.copy()
            return
        rate = min(angle / p.attitude_time_constant_s, math.radians(p.MC_PITCHRATE_MAX))
        turn = min(rate * h, angle)
        # Slerp on the unit sphere from b toward body_z_sp by ``turn``.
        ortho = body_z_sp - cos_angle * b
        ortho /= np.linalg.norm(ortho)
        self._body_z = math.cos(turn) * b + math.sin(turn) * ortho
        self._body_z /= np.linalg.norm(self._body_z)

    def _substep(
        self,
        vel_sp: np.ndarray,
        armed: bool,
        yaw_sp: float | None,
        yaw_rate_sp: float | None,
    ) -> None:
        p = self.params
        h = SUBSTEP_S
        self._update_gust(h)

        # PX4 differentiates the (estimated) velocity and low-pass filters it (MPC_VELD_LP).
        self._vel_history.append(self._vel.copy())
        self._vel_meas = self._vel_history[0]
        raw_dot = (self._vel_meas - self._vel_prev) / h
        self._vel_prev = self._vel_meas.copy()
        alpha = h / (h + 1.0 / (2.0 * math.pi * p.MPC_VELD_LP)) if p.MPC_VELD_LP > 0 else 1.0
        self._vel_dot_f += alpha * (raw_dot - self._vel_dot_f)

        climb_requested = vel_sp[2] < -0.1
        if not armed or (self._landed and not climb_requested):
            # Motors off, or idling on the ground: no corrections, no integrator windup.
            self._vel_int[:] = 0.0
            body_z_sp = np.array([0.0, 0.0, 1.0])
            thrust_sp = 0.0
        else:
            sp = vel_sp.copy()
            if self._landed:
                sp[:2] = 0.0  # PX4 ignores horizontal setpoints until it has taken off
                self._vel_int[:2] = 0.0
            thr_sp = self._velocity_control(sp, h)
            thrust_sp = float(np.linalg.norm(thr_sp))
            body_z_sp = -thr_sp / thrust_sp

        # Transport delay, then attitude and motor lags.
        self._delay_line.append((body_z_sp, thrust_sp))
        body_z_cmd, thrust_cmd = self._delay_line.popleft()
        if armed:
            self._attitude_step(body_z_cmd, h)
        self._thrust += (thrust_cmd - self._thrust) * (1.0 - math.exp(-h / p.SIH_T_TAU))

        # Yaw: P on the heading error (MC_YAW_P) plus feed-forward rate, rate-limited.
        yaw_rate = 0.0
        if armed and not self._landed:
            if yaw_sp is not None and math.isfinite(yaw_sp):
                yaw_rate = p.MC_YAW_P * _wrap_pi(yaw_sp - self._yaw)
            if yaw_rate_sp is not None and math.isfinite(yaw_rate_sp):
                yaw_rate += yaw_rate_sp
            lim = math.radians(p.MC_YAWRATE_MAX)
            yaw_rate = max(-lim, min(lim, yaw_rate))
        self._yaw_rate = yaw_rate
        self._yaw = _wrap_pi(self._yaw + yaw_rate * h)

        # Translational dynamics: thrust along -body_z, gravity, drag against airspeed.
        specific_thrust = -self._body_z * (self._thrust * G_MPS2 / p.MPC_THR_HOVER)
        acc = specific_thrust + np.array([0.0, 0.0, G_MPS2])
        acc -= p.drag_per_s * (self._vel - self._wind_now())
        on_ground = self._pos[2] >= -_EPS
        if on_ground and acc[2] >= 0.0:
            # Resting on the ground: the normal force and friction cancel everything.
            self._vel[:] = 0.0
            self._acc = np.zeros(3)
            self._pos[2] = 0.0
            self._landed = True
        else:
            self._vel += acc * h
            self._pos += self._vel * h
            self._acc = acc
            self._landed = False
            if self._pos[2] > 0.0:
                self.impact_speed_mps = float(self._vel[2])
                if self.impact_speed_mps > 1.0:
                    logger.warning("ground impact at %.1f m/s", self.impact_speed_mps)
                self._pos[2] = 0.0
                self._vel[:] = 0.0
                self._landed = True

        self._t_s += h
        roll, pitch, _ = _euler_from_body_z(self._body_z, self._yaw)
        self._euler_rates = (
            (roll - self._euler_prev[0]) / h,
            (pitch - self._euler_prev[1]) / h,
            yaw_rate,
        )
        self._euler_prev = (roll, pitch, self._yaw)


# --------------------------------------------------------------------- calibration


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
    tilt_deg = math.degrees(math.acos(min(1.0, s._body_z[2])))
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
