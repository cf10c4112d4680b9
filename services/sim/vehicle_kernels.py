"""The follower model's arithmetic as numba-compiled scalar kernels (PX4's velocity loop,
attitude lag, SIH-like point mass); :class:`services.sim.vehicle.MulticopterModel` keeps the
state arrays and the Python API."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.sim.vehicle_params import G_MPS2, SUBSTEP_S, Px4MulticopterParams, WindModel

_EPS = 1e-9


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
