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
from dataclasses import dataclass, field

import numpy as np
from numba import njit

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


# The model's arithmetic is one set of numba-compiled scalar kernels (``_advance`` integrates
# n substeps in place); ``MulticopterModel`` only keeps their state arrays and the Python API.
# Each substep was ~60 small numpy operations (~100 µs); compiled it is well under 1 µs, which
# is what lets the lock-step evaluator run far faster than real time. ``cache=True`` keeps the
# machine code in __pycache__ so only the first import on a machine compiles (a few seconds).
# NUMBA_DISABLE_JIT=1 runs the very same functions as plain Python (for debugging).

_JIT = njit(cache=True, nogil=True)


@_JIT
def _wrap_pi(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@_JIT
def _euler_from_body_z_xyz(zx: float, zy: float, zz: float, yaw_rad: float) -> tuple[float, float]:
    """Roll and pitch of the attitude with body z axis (zx, zy, zz) and heading ``yaw_rad``.

    Same construction as PX4's ``ControlMath::bodyzToAttitude`` (yaw is ``yaw_rad`` itself).
    """
    yx, yy = -math.sin(yaw_rad), math.cos(yaw_rad)  # y_c = (yx, yy, 0)
    bx, by, bz = yy * zz, -yx * zz, yx * zy - yy * zx  # body_x = y_c x body_z
    norm = math.sqrt(bx * bx + by * by + bz * bz)
    bx, by, bz = bx / norm, by / norm, bz / norm
    body_y_z = zx * by - zy * bx  # z component of body_z x body_x
    # R columns are body axes in NED; ZYX Euler angles.
    roll = math.atan2(body_y_z, zz)
    pitch = math.asin(max(-1.0, min(1.0, -bz)))
    return roll, pitch


def _euler_from_body_z(body_z: np.ndarray, yaw_rad: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw of the attitude with body z axis ``body_z`` and heading ``yaw_rad``."""
    roll, pitch = _euler_from_body_z_xyz(
        float(body_z[0]), float(body_z[1]), float(body_z[2]), float(yaw_rad)
    )
    return roll, pitch, _wrap_pi(yaw_rad)


# State vector layout (float64): one flat array so a step is one compiled call.
_POS, _VEL, _ACC = 0, 3, 6  # NED m, m/s, m/s²
_YAW, _YAW_RATE, _THRUST = 9, 10, 11
_BODY_Z = 12  # unit thrust axis (NED, points down at hover)
_VEL_INT, _VEL_DOT_F, _VEL_PREV = 15, 18, 21  # integrator, filtered v̇, last seen velocity
_ROLL_PREV, _PITCH_PREV = 24, 25
_ROLL_RATE, _PITCH_RATE = 26, 27
_LANDED, _T_S, _IMPACT, _GUST = 28, 29, 30, 31  # _GUST: 3 components
_N_STATE = 34
# Parameter vector layout (derived once from Px4MulticopterParams and WindModel).
_KP_XY, _KP_Z, _KI_XY, _KI_Z, _KD_XY, _KD_Z = range(6)  # velocity PID gains
_TH_HOVER, _TILT_MAX, _THR_MIN, _THR_MAX, _THR_XY_MARG = range(6, 11)
_VELD_ALPHA, _YAW_P, _YAWRATE_MAX, _TILTRATE_MAX, _MOTOR_ALPHA, _ATT_TAU, _DRAG = range(11, 18)
_WIND_N, _WIND_E, _WIND_D, _GUST_A, _GUST_SCALE = range(18, 23)
_N_PARAMS = 23
_H = SUBSTEP_S


def _param_vector(p: Px4MulticopterParams, wind: WindModel) -> np.ndarray:
    h = SUBSTEP_S
    veld_alpha = h / (h + 1.0 / (2.0 * math.pi * p.MPC_VELD_LP)) if p.MPC_VELD_LP > 0 else 1.0
    gust_a = math.exp(-h / wind.gust_time_constant_s)
    v = np.zeros(_N_PARAMS)
    v[_KP_XY], v[_KP_Z] = p.MPC_XY_VEL_P_ACC, p.MPC_Z_VEL_P_ACC
    v[_KI_XY], v[_KI_Z] = p.MPC_XY_VEL_I_ACC, p.MPC_Z_VEL_I_ACC
    v[_KD_XY], v[_KD_Z] = p.MPC_XY_VEL_D_ACC, p.MPC_Z_VEL_D_ACC
    v[_TH_HOVER] = p.MPC_THR_HOVER
    v[_TILT_MAX] = math.radians(p.MPC_TILTMAX_AIR)
    v[_THR_MIN], v[_THR_MAX], v[_THR_XY_MARG] = p.MPC_THR_MIN, p.MPC_THR_MAX, p.MPC_THR_XY_MARG
    v[_VELD_ALPHA] = veld_alpha
    v[_YAW_P] = p.MC_YAW_P
    v[_YAWRATE_MAX] = math.radians(p.MC_YAWRATE_MAX)
    v[_TILTRATE_MAX] = math.radians(p.MC_PITCHRATE_MAX)
    v[_MOTOR_ALPHA] = 1.0 - math.exp(-h / p.SIH_T_TAU)
    v[_ATT_TAU] = p.attitude_time_constant_s
    v[_DRAG] = p.drag_per_s
    v[_WIND_N], v[_WIND_E], v[_WIND_D] = wind.mean_ned_mps
    v[_GUST_A] = gust_a
    v[_GUST_SCALE] = wind.gust_std_mps * math.sqrt(1.0 - gust_a * gust_a)
    return v


@_JIT
def _velocity_control(
    s: np.ndarray,
    q: np.ndarray,
    sp_x: float,
    sp_y: float,
    sp_z: float,
    meas_x: float,
    meas_y: float,
    meas_z: float,
) -> tuple[float, float, float]:
    """One PX4 velocity-control update; returns the thrust setpoint (NED, normalised)."""
    th = q[_TH_HOVER]
    err_x, err_y, err_z = sp_x - meas_x, sp_y - meas_y, sp_z - meas_z
    acc_x = q[_KP_XY] * err_x + s[_VEL_INT] - q[_KD_XY] * s[_VEL_DOT_F]
    acc_y = q[_KP_XY] * err_y + s[_VEL_INT + 1] - q[_KD_XY] * s[_VEL_DOT_F + 1]
    acc_z = q[_KP_Z] * err_z + s[_VEL_INT + 2] - q[_KD_Z] * s[_VEL_DOT_F + 2]

    # _accelerationControl: attitude from the xy acceleration, gravity assumed vertical.
    bx, by, bz = -acc_x, -acc_y, G_MPS2
    norm = math.sqrt(bx * bx + by * by + bz * bz)
    bx, by, bz = bx / norm, by / norm, bz / norm
    tilt_max = q[_TILT_MAX]
    if bz < math.cos(tilt_max):
        hn = math.hypot(bx, by)
        bx, by, bz = bx / hn * math.sin(tilt_max), by / hn * math.sin(tilt_max), math.cos(tilt_max)
    collective = (acc_z * th / G_MPS2 - th) / bz
    collective = min(collective, -q[_THR_MIN])
    tx, ty, tz = bx * collective, by * collective, bz * collective

    # Vertical anti-windup: stop integrating into a thrust limit.
    if (tz >= -q[_THR_MIN] and err_z >= 0.0) or (tz <= -q[_THR_MAX] and err_z <= 0.0):
        err_z = 0.0

    # Vertical priority with a horizontal margin, then saturate xy.
    thr_xy_norm = math.hypot(tx, ty)
    thr_max_sq = q[_THR_MAX] ** 2
    allocated_xy = min(thr_xy_norm, q[_THR_XY_MARG])
    tz = max(tz, -math.sqrt(thr_max_sq - allocated_xy**2))
    thr_max_xy = math.sqrt(max(thr_max_sq - tz**2, 0.0))
    if thr_xy_norm > thr_max_xy:
        tx *= thr_max_xy / thr_xy_norm
        ty *= thr_max_xy / thr_xy_norm

    # Tracking anti-windup horizontally (Rundqwist), as PX4.
    px, py = tx * (G_MPS2 / th), ty * (G_MPS2 / th)
    if acc_x * acc_x + acc_y * acc_y > px * px + py * py:
        lim_x, lim_y = px, py
    else:
        lim_x, lim_y = acc_x, acc_y
    arw_gain = 2.0 / q[_KP_XY]
    err_x -= arw_gain * (acc_x - lim_x)
    err_y -= arw_gain * (acc_y - lim_y)
    s[_VEL_INT] += err_x * q[_KI_XY] * _H
    s[_VEL_INT + 1] += err_y * q[_KI_XY] * _H
    iz = s[_VEL_INT + 2] + err_z * q[_KI_Z] * _H
    s[_VEL_INT + 2] = math.copysign(min(abs(iz), G_MPS2), iz)
    return tx, ty, tz


@_JIT
def _attitude_step(s: np.ndarray, q: np.ndarray, cx: float, cy: float, cz: float) -> None:
    """Rotate the body z axis toward its setpoint: first-order loop with a rate limit."""
    bx, by, bz = s[_BODY_Z], s[_BODY_Z + 1], s[_BODY_Z + 2]
    cos_angle = max(-1.0, min(1.0, bx * cx + by * cy + bz * cz))
    angle = math.acos(cos_angle)
    if angle < 1e-9:
        s[_BODY_Z], s[_BODY_Z + 1], s[_BODY_Z + 2] = cx, cy, cz
        return
    rate = min(angle / q[_ATT_TAU], q[_TILTRATE_MAX])
    turn = min(rate * _H, angle)
    # Slerp on the unit sphere from b toward the setpoint by ``turn``.
    ox, oy, oz = cx - cos_angle * bx, cy - cos_angle * by, cz - cos_angle * bz
    on = math.sqrt(ox * ox + oy * oy + oz * oz)
    if on < 1e-12:  # acos of a dot a rounding step below 1: already there (0/0 otherwise)
        s[_BODY_Z], s[_BODY_Z + 1], s[_BODY_Z + 2] = cx, cy, cz
        return
    ox, oy, oz = ox / on, oy / on, oz / on
    c, sn = math.cos(turn), math.sin(turn)
    nx, ny, nz = c * bx + sn * ox, c * by + sn * oy, c * bz + sn * oz
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    s[_BODY_Z], s[_BODY_Z + 1], s[_BODY_Z + 2] = nx / nn, ny / nn, nz / nn


@_JIT
def _advance(
    s: np.ndarray,  # state (_N_STATE), updated in place
    q: np.ndarray,  # parameters (_N_PARAMS)
    counters: np.ndarray,  # int64 [substeps taken]
    vel_history: np.ndarray,  # (n_est + 1, 3) ring: velocities the controller will see
    delay_line: np.ndarray,  # (n_delay, 4) ring: [body_z_sp (3), thrust_sp] in transit
    n: int,
    sp_x: float,
    sp_y: float,
    sp_z: float,
    armed: bool,
    yaw_sp: float,  # NaN: none
    yaw_rate_sp: float,  # NaN: none
    normals: np.ndarray,  # (n, 3) standard normals for the gusts, or (0, 3) without gusts
) -> bool:
    """Integrate ``n`` substeps holding the setpoint; True if the vehicle hit the ground."""
    h = _H
    impact = False
    n_hist = vel_history.shape[0]
    n_delay = delay_line.shape[0]
    for i in range(n):
        k = counters[0]
        counters[0] = k + 1
        if normals.shape[0] > 0:
            for j in range(3):
                s[_GUST + j] = q[_GUST_A] * s[_GUST + j] + q[_GUST_SCALE] * normals[i, j]

        # PX4 differentiates the (estimated) velocity and low-pass filters it (MPC_VELD_LP);
        # the controller sees the velocity of n_est substeps ago.
        slot = k % n_hist
        for j in range(3):
            vel_history[slot, j] = s[_VEL + j]
        old = (k + 1) % n_hist
        mx, my, mz = vel_history[old, 0], vel_history[old, 1], vel_history[old, 2]
        for j, m in enumerate((mx, my, mz)):
            raw_dot = (m - s[_VEL_PREV + j]) / h
            s[_VEL_PREV + j] = m
            s[_VEL_DOT_F + j] += q[_VELD_ALPHA] * (raw_dot - s[_VEL_DOT_F + j])

        landed = s[_LANDED] != 0.0
        climb_requested = sp_z < -0.1
        if not armed or (landed and not climb_requested):
            # Motors off, or idling on the ground: no corrections, no integrator windup.
            s[_VEL_INT] = s[_VEL_INT + 1] = s[_VEL_INT + 2] = 0.0
            zx, zy, zz, thrust_sp = 0.0, 0.0, 1.0, 0.0
        else:
            cx, cy = sp_x, sp_y
            if landed:
                cx = cy = 0.0  # PX4 ignores horizontal setpoints until it has taken off
                s[_VEL_INT] = s[_VEL_INT + 1] = 0.0
            tx, ty, tz = _velocity_control(s, q, cx, cy, sp_z, mx, my, mz)
            thrust_sp = math.sqrt(tx * tx + ty * ty + tz * tz)
            zx, zy, zz = -tx / thrust_sp, -ty / thrust_sp, -tz / thrust_sp

        # Transport delay, then attitude and motor lags.
        if n_delay > 0:
            d = k % n_delay
            cmd_x, cmd_y, cmd_z = delay_line[d, 0], delay_line[d, 1], delay_line[d, 2]
            thrust_cmd = delay_line[d, 3]
            delay_line[d, 0], delay_line[d, 1], delay_line[d, 2] = zx, zy, zz
            delay_line[d, 3] = thrust_sp
        else:
            cmd_x, cmd_y, cmd_z, thrust_cmd = zx, zy, zz, thrust_sp
        if armed:
            _attitude_step(s, q, cmd_x, cmd_y, cmd_z)
        s[_THRUST] += (thrust_cmd - s[_THRUST]) * q[_MOTOR_ALPHA]

        # Yaw: P on the heading error (MC_YAW_P) plus feed-forward rate, rate-limited.
        yaw_rate = 0.0
        if armed and not landed:
            if math.isfinite(yaw_sp):
                yaw_rate = q[_YAW_P] * _wrap_pi(yaw_sp - s[_YAW])
            if math.isfinite(yaw_rate_sp):
                yaw_rate += yaw_rate_sp
            lim = q[_YAWRATE_MAX]
            yaw_rate = max(-lim, min(lim, yaw_rate))
        s[_YAW_RATE] = yaw_rate
        s[_YAW] = _wrap_pi(s[_YAW] + yaw_rate * h)

        # Translational dynamics: thrust along -body_z, gravity, drag against airspeed.
        f = s[_THRUST] * G_MPS2 / q[_TH_HOVER]
        ax = -s[_BODY_Z] * f - q[_DRAG] * (s[_VEL] - (q[_WIND_N] + s[_GUST]))
        ay = -s[_BODY_Z + 1] * f - q[_DRAG] * (s[_VEL + 1] - (q[_WIND_E] + s[_GUST + 1]))
        az = -s[_BODY_Z + 2] * f + G_MPS2 - q[_DRAG] * (s[_VEL + 2] - (q[_WIND_D] + s[_GUST + 2]))
        on_ground = s[_POS + 2] >= -_EPS
        if on_ground and az >= 0.0:
            # Resting on the ground: the normal force and friction cancel everything.
            for j in range(3):
                s[_VEL + j] = 0.0
                s[_ACC + j] = 0.0
            s[_POS + 2] = 0.0
            s[_LANDED] = 1.0
        else:
            s[_VEL] += ax * h
            s[_VEL + 1] += ay * h
            s[_VEL + 2] += az * h
            for j in range(3):
                s[_POS + j] += s[_VEL + j] * h
            s[_ACC], s[_ACC + 1], s[_ACC + 2] = ax, ay, az
            s[_LANDED] = 0.0
            if s[_POS + 2] > 0.0:
                s[_IMPACT] = s[_VEL + 2]
                impact = True
                s[_POS + 2] = 0.0
                s[_VEL] = s[_VEL + 1] = s[_VEL + 2] = 0.0
                s[_LANDED] = 1.0

        s[_T_S] += h
        roll, pitch = _euler_from_body_z_xyz(s[_BODY_Z], s[_BODY_Z + 1], s[_BODY_Z + 2], s[_YAW])
        s[_ROLL_RATE] = (roll - s[_ROLL_PREV]) / h
        s[_PITCH_RATE] = (pitch - s[_PITCH_PREV]) / h
        s[_ROLL_PREV], s[_PITCH_PREV] = roll, pitch
    return impact


_NO_GUSTS = np.zeros((0, 3))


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
