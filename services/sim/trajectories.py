"""Target-drone trajectories: pure, seeded, sampled at any time (NED, metres, seconds).

Every scenario is physically possible: velocity is continuous everywhere, acceleration and jerk
are bounded, and each trajectory states the bounds it respects (``bounds``); the unit tests
check them numerically. Before ``t = 0`` the target holds its start state and after
``duration_s`` its final state (every built-in scenario starts and ends at rest; a recording
that starts or ends mid-flight holds that state).

Geometry: altitude 10 m (z = -10); the follower starts at (0, 0, -10) and the target 5 m north
of it at (5, 0, -10).

* ``forward``: accelerates north to 4 m/s, brakes hard to a stop at 4.5 s, hovers.
* ``backward``: hovers 1.8 s, then flies straight at the follower (-north) at 2.5 m/s, stops.
* ``turns``: six legs at 3 m/s with sharp (up to 150°) turns, some heading back toward the
  follower; the velocity vector is blended through each corner (bounded acceleration).
* ``erratic``: seeded random velocity targets tracked through a jerk-limited acceleration,
  speed ≤ 4 m/s, acceleration ≤ 3 m/s², jerk ≤ 10 m/s³, altitude kept within 5-15 m.
* ``replay``: a CSV ``t_s,north_m,east_m,down_m``; without ``path`` a built-in recording (the
  ``erratic`` track sampled at 10 Hz with 2 cm noise, as a tracker would have logged it).

The scenarios' names and start geometry are in ``scenario_geometry.py``, the track file format
in ``track_file.py``.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy.interpolate import CubicSpline

# ``X as X``: re-exported, as the lock-step evaluator and the launcher reach the start geometry
# and the track files through this module.
from services.sim.scenario_geometry import ALTITUDE_M, SCENARIOS, TARGET_START_NED_M
from services.sim.scenario_geometry import FOLLOWER_START_NED_M as FOLLOWER_START_NED_M
from services.sim.scenario_geometry import (
    initial_follower_position_ned_m as initial_follower_position_ned_m,
)
from services.sim.scenario_geometry import start_distance_m as start_distance_m
from services.sim.track_file import read_track_csv
from services.sim.track_file import write_track_csv as write_track_csv

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TargetSample:
    t_s: float
    position_ned_m: np.ndarray  # shape (3,)
    velocity_ned_mps: np.ndarray
    acceleration_ned_mps2: np.ndarray


@dataclass(frozen=True)
class TrajectoryBounds:
    """Upper bounds the trajectory respects: |v|, |a| and |da/dt| (norms of the 3-vectors)."""

    speed_mps: float
    accel_mps2: float
    jerk_mps3: float


class Trajectory(Protocol):
    name: str
    duration_s: float
    bounds: TrajectoryBounds

    def sample(self, t_s: float) -> TargetSample: ...


# --------------------------------------------------------------------- blended velocity ramps


@dataclass(frozen=True)
class _Ramp:
    """Cosine blend of the velocity from ``v0`` to ``v1`` over ``[t0, t0 + length]``."""

    t0_s: float
    length_s: float
    v0_ned_mps: np.ndarray
    v1_ned_mps: np.ndarray


class RampTrajectory:
    """Piecewise-constant velocity joined by cosine blends: exact position, velocity, accel.

    A blend ``v(s) = v0 + (v1 - v0)(1 - cos πs)/2`` has continuous velocity and acceleration,
    peak acceleration ``π|Δv|/(2T)`` and peak jerk ``π²|Δv|/(2T²)``; along a blend |v| stays
    below ``max(|v0|, |v1|)`` (the blend is a convex combination), so the bounds are exact.
    """

    def __init__(
        self,
        name: str,
        start_ned_m: Sequence[float],
        ramps: Sequence[_Ramp],
        duration_s: float,
    ) -> None:
        self.name = name
        self.duration_s = float(duration_s)
        self._start = np.array(start_ned_m, dtype=float)
        self._ramps = sorted(ramps, key=lambda r: r.t0_s)
        prev_end = 0.0
        prev_v = np.zeros(3)
        for r in self._ramps:
            if r.t0_s < prev_end - 1e-9 or r.length_s <= 0.0:
                raise ValueError(f"{name}: ramps overlap or have no length")
            if not np.allclose(r.v0_ned_mps, prev_v):
                raise ValueError(f"{name}: ramp at {r.t0_s} s does not start at the held velocity")
            prev_end, prev_v = r.t0_s + r.length_s, r.v1_ned_mps
        if prev_end > self.duration_s + 1e-9 or np.linalg.norm(prev_v) > 1e-12:
            raise ValueError(f"{name}: must end at rest before duration_s")
        # Position at the start of each ramp, for exact sampling.
        self._ramp_t0 = [r.t0_s for r in self._ramps]
        self._p_at_ramp: list[np.ndarray] = []
        p, t, v = self._start.copy(), 0.0, np.zeros(3)
        for r in self._ramps:
            p = p + v * (r.t0_s - t)
            self._p_at_ramp.append(p.copy())
            dv = r.v1_ned_mps - r.v0_ned_mps
            p = p + r.v0_ned_mps * r.length_s + 0.5 * dv * r.length_s
            t, v = r.t0_s + r.length_s, r.v1_ned_mps
        self._p_after_last = p
        self._t_after_last = t
        dvs = [float(np.linalg.norm(r.v1_ned_mps - r.v0_ned_mps)) for r in self._ramps]
        self.bounds = TrajectoryBounds(
            speed_mps=max([float(np.linalg.norm(r.v1_ned_mps)) for r in self._ramps] + [0.0]),
            accel_mps2=max(
                [math.pi * dv / (2.0 * r.length_s) for dv, r in zip(dvs, self._ramps, strict=True)]
                + [0.0]
            ),
            jerk_mps3=max(
                [
                    math.pi**2 * dv / (2.0 * r.length_s**2)
                    for dv, r in zip(dvs, self._ramps, strict=True)
                ]
                + [0.0]
            ),
        )

    def sample(self, t_s: float) -> TargetSample:
        t = min(max(float(t_s), 0.0), self.duration_s)
        i = bisect.bisect_right(self._ramp_t0, t) - 1
        if i < 0:
            return TargetSample(float(t_s), self._start.copy(), np.zeros(3), np.zeros(3))
        r = self._ramps[i]
        dt = t - r.t0_s
        if dt >= r.length_s:
            # Holding r.v1 after the ramp (until the next one starts).
            p_end = (
                self._p_at_ramp[i]
                + r.v0_ned_mps * r.length_s
                + 0.5 * (r.v1_ned_mps - r.v0_ned_mps) * r.length_s
            )
            pos = p_end + r.v1_ned_mps * (dt - r.length_s)
            return TargetSample(float(t_s), pos, r.v1_ned_mps.copy(), np.zeros(3))
        dv = r.v1_ned_mps - r.v0_ned_mps
        s = dt / r.length_s
        w = math.pi / r.length_s
        vel = r.v0_ned_mps + dv * 0.5 * (1.0 - math.cos(math.pi * s))
        acc = dv * 0.5 * w * math.sin(math.pi * s)
        pos = self._p_at_ramp[i] + r.v0_ned_mps * dt + 0.5 * dv * (dt - math.sin(math.pi * s) / w)
        return TargetSample(float(t_s), pos, vel, acc)


def _ramps_through(
    keyframes: Sequence[tuple[float, float, Sequence[float]]],
) -> list[_Ramp]:
    """Ramps from keyframes ``(t_start_s, blend_length_s, velocity_after_ned_mps)``."""
    ramps: list[_Ramp] = []
    v_prev = np.zeros(3)
    for t0, length, v in keyframes:
        v1 = np.array(v, dtype=float)
        ramps.append(_Ramp(float(t0), float(length), v_prev, v1))
        v_prev = v1
    return ramps


# Every built-in scenario stays inside the robust filter's default target bounds (4 m/s,
# 3.5 m/s², 10 m/s³), so that the product's own runs are inside what it claims to be safe for.
# (A cosine blend of Δv over T s peaks at π|Δv|/(2T) m/s² and π²|Δv|/(2T²) m/s³.)
_FORWARD_ACCEL_S = 2.0  # 4 m/s in 2 s: 3.14 m/s², 4.9 m/s³
_FORWARD_BRAKE_S = 1.85  # 4 m/s to rest in 1.85 s: 3.40 m/s², 5.8 m/s³ (harder than speeding up)
_BACKWARD_RAMP_S = 1.2  # 2.5 m/s in 1.2 s: 3.27 m/s², 8.6 m/s³


def _forward(*, cruise_speed_mps: float = 4.0, stop_time_s: float = 4.5) -> RampTrajectory:
    # Accelerate from 0.5 s, cruise briefly, brake hard to rest at ``stop_time_s``.
    if stop_time_s < 0.5 + _FORWARD_ACCEL_S + _FORWARD_BRAKE_S:
        raise ValueError(
            f"forward: stop_time_s must be >= {0.5 + _FORWARD_ACCEL_S + _FORWARD_BRAKE_S} s"
        )
    v = (cruise_speed_mps, 0.0, 0.0)
    keys = [
        (0.5, _FORWARD_ACCEL_S, v),
        (stop_time_s - _FORWARD_BRAKE_S, _FORWARD_BRAKE_S, (0.0, 0.0, 0.0)),
    ]
    return RampTrajectory("forward", TARGET_START_NED_M, _ramps_through(keys), 12.0)


def _backward(
    *, speed_mps: float = 2.5, hover_s: float = 1.8, run_s: float = 7.2
) -> RampTrajectory:
    # Hover, then fly at the follower's start (-north), straight through it, then stop.
    v = (-speed_mps, 0.0, 0.0)
    keys = [
        (hover_s, _BACKWARD_RAMP_S, v),
        (hover_s + run_s, _BACKWARD_RAMP_S, (0.0, 0.0, 0.0)),
    ]
    return RampTrajectory("backward", TARGET_START_NED_M, _ramps_through(keys), 15.0)


# Heading (deg from north) and length (s) of each straight leg of ``turns``.
_TURNS_LEGS: tuple[tuple[float, float], ...] = (
    (0.0, 2.5),  # away from the follower
    (90.0, 1.5),  # sharp right
    (210.0, 2.0),  # 120° turn, back toward the follower
    (300.0, 1.5),
    (60.0, 1.5),  # 120° turn
    (210.0, 1.5),  # 150° reversal, back toward the follower
)


def _turns(*, speed_mps: float = 3.0, corner_s: float = 2.7) -> RampTrajectory:
    # The 150° reversal changes velocity by 5.8 m/s: over 2.7 s that is 3.37 m/s², 3.9 m/s³.
    t = 1.0
    keys: list[tuple[float, float, tuple[float, float, float]]] = []
    for heading_deg, leg_s in _TURNS_LEGS:
        h = math.radians(heading_deg)
        keys.append((t, corner_s, (speed_mps * math.cos(h), speed_mps * math.sin(h), 0.0)))
        t += corner_s + leg_s
    keys.append((t, corner_s, (0.0, 0.0, 0.0)))
    return RampTrajectory("turns", TARGET_START_NED_M, _ramps_through(keys), t + corner_s + 2.0)


# --------------------------------------------------------------------- grid trajectories


class GridTrajectory:
    """Piecewise-linear acceleration on a uniform grid, integrated exactly.

    Within a cell, acceleration is linear, velocity quadratic, position cubic, so the three
    are consistent and continuous at any t, and |jerk| is the per-cell slope of acceleration.
    """

    def __init__(
        self,
        name: str,
        dt_s: float,
        position_ned_m: np.ndarray,
        velocity_ned_mps: np.ndarray,
        acceleration_ned_mps2: np.ndarray,
        bounds: TrajectoryBounds,
    ) -> None:
        self.name = name
        self.bounds = bounds
        self._dt = float(dt_s)
        self._p = position_ned_m
        self._v = velocity_ned_mps
        self._a = acceleration_ned_mps2
        self.duration_s = self._dt * (len(self._a) - 1)

    def sample(self, t_s: float) -> TargetSample:
        if t_s <= 0.0:
            return TargetSample(float(t_s), self._p[0].copy(), self._v[0].copy(), self._a[0].copy())
        if t_s >= self.duration_s:
            return TargetSample(
                float(t_s), self._p[-1].copy(), self._v[-1].copy(), self._a[-1].copy()
            )
        k = min(int(t_s / self._dt), len(self._a) - 2)
        tau = t_s - k * self._dt
        a0 = self._a[k]
        jerk = (self._a[k + 1] - a0) / self._dt
        acc = a0 + jerk * tau
        vel = self._v[k] + a0 * tau + 0.5 * jerk * tau**2
        pos = self._p[k] + self._v[k] * tau + 0.5 * a0 * tau**2 + jerk * tau**3 / 6.0
        return TargetSample(float(t_s), pos, vel, acc)


def _clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(x))
    return x if n <= limit else x * (limit / n)


def _erratic(
    *,
    seed: int = 0,
    duration_s: float = 30.0,
    max_speed_mps: float = 4.0,
    max_accel_mps2: float = 3.0,
    max_jerk_mps3: float = 10.0,
    altitude_band_m: tuple[float, float] = (5.0, 15.0),
    dt_s: float = 0.01,
) -> GridTrajectory:
    """Non-cooperative random motion within stated bounds, deterministic for a seed.

    Random velocity targets (new every 0.4-1.5 s, any heading, 20-95 % of the speed bound)
    are tracked by a stiff velocity loop; the resulting acceleration command is clipped to 90 %
    of the acceleration bound and reached under the jerk bound. Near the speed bound the
    command loses its speeding-up part; soft walls keep the altitude inside the band and the
    target within 30 m of its start. The last 4 s bring it to rest.
    """
    if min(duration_s, max_speed_mps, max_accel_mps2, max_jerk_mps3) <= 0.0:
        raise ValueError("erratic: duration and bounds must be positive")
    lo_alt, hi_alt = altitude_band_m
    if not 0.0 <= lo_alt < ALTITUDE_M < hi_alt:
        raise ValueError("erratic: altitude band must contain 10 m")
    rng = np.random.default_rng(seed)
    n = round(duration_s / dt_s) + 1
    start = np.array(TARGET_START_NED_M)
    a_cmd_max = 0.9 * max_accel_mps2
    da_max = max_jerk_mps3 * dt_s
    k_vel = 2.0  # 1/s, velocity loop toward the random target
    tau_acc_s = 0.12  # acceleration follows its command with this lag (jerk-limited)
    wall_alt_lo = -(lo_alt + 2.0)  # z beyond which the wall pushes back (NED: z = -altitude)
    wall_alt_hi = -(hi_alt - 2.0)
    stop_from = n - round(4.0 / dt_s)

    acc = np.zeros((n, 3))
    vel = np.zeros((n, 3))
    pos = np.zeros((n, 3))
    pos[0] = start
    p, v, a = start.copy(), np.zeros(3), np.zeros(3)
    v_target = np.zeros(3)
    next_change_s = 0.0
    for k in range(n - 1):
        t = k * dt_s
        if t >= next_change_s:
            heading = rng.uniform(-math.pi, math.pi)
            speed = rng.uniform(0.2, 0.95) * max_speed_mps
            vz = rng.uniform(-1.0, 1.0)
            v_target = np.array([speed * math.cos(heading), speed * math.sin(heading), vz])
            next_change_s = t + rng.uniform(0.4, 1.5)
        vt = v_target.copy()
        # Soft walls: altitude band and a 30 m leash around the start.
        if p[2] > wall_alt_lo:
            vt[2] -= 1.5 * (p[2] - wall_alt_lo)
        elif p[2] < wall_alt_hi:
            vt[2] += 1.5 * (wall_alt_hi - p[2])
        off = p[:2] - start[:2]
        dist = float(np.linalg.norm(off))
        if dist > 30.0:
            vt[:2] -= (dist - 30.0) * off / dist
        vt[2] = min(max(vt[2], -1.5), 1.5)
        vt = _clip_norm(vt, 0.95 * max_speed_mps)
        if k >= stop_from:
            vt = np.zeros(3)
        a_cmd = _clip_norm(k_vel * (vt - v), a_cmd_max)
        speed_now = float(np.linalg.norm(v))
        if speed_now > 0.9 * max_speed_mps:
            # Do not speed up further; brake in proportion to the excess.
            u = v / speed_now
            along = float(a_cmd @ u)
            excess = (speed_now - 0.9 * max_speed_mps) / (0.1 * max_speed_mps)
            a_cmd = a_cmd - max(along, 0.0) * u - min(excess, 1.0) * a_cmd_max * 0.5 * u
            a_cmd = _clip_norm(a_cmd, a_cmd_max)
        step = (a_cmd - a) * min(1.0, dt_s / tau_acc_s)
        a_next = a + _clip_norm(step, da_max)  # stays between a and a_cmd: |a| ≤ a_cmd_max
        if k == n - 2:
            a_next = np.zeros(3)  # end with zero acceleration (the stop phase makes it tiny)
        v_next = v + 0.5 * (a + a_next) * dt_s
        p = p + v * dt_s + (2.0 * a + a_next) * dt_s**2 / 6.0
        v, a = v_next, a_next
        pos[k + 1], vel[k + 1], acc[k + 1] = p, v, a
    bounds = TrajectoryBounds(max_speed_mps, max_accel_mps2, max_jerk_mps3)
    traj = GridTrajectory("erratic", dt_s, pos, vel, acc, bounds)
    _check_grid_bounds(traj, vel, acc, dt_s)
    alt = -pos[:, 2]
    if alt.min() < lo_alt or alt.max() > hi_alt:
        raise RuntimeError(
            f"erratic(seed={seed}) left the altitude band: {alt.min():.2f}-{alt.max():.2f} m"
        )
    return traj


def _check_grid_bounds(traj: GridTrajectory, vel: np.ndarray, acc: np.ndarray, dt_s: float) -> None:
    # The speed bound is enforced by construction only approximately: verify it here, so a
    # trajectory that states its bounds always respects them.
    b = traj.bounds
    speed = float(np.linalg.norm(vel, axis=1).max())
    accel = float(np.linalg.norm(acc, axis=1).max())
    jerk = float((np.linalg.norm(np.diff(acc, axis=0), axis=1) / dt_s).max(initial=0.0))
    if speed > b.speed_mps or accel > b.accel_mps2 or jerk > b.jerk_mps3 * (1 + 1e-9):
        raise RuntimeError(
            f"{traj.name}: bounds violated (speed {speed:.3f}, accel {accel:.3f}, jerk {jerk:.3f})"
        )


# --------------------------------------------------------------------- replay


class SplineTrajectory:
    """A cubic spline through (smoothed) positions: velocity and acceleration are its exact
    derivatives, so velocity is continuous, acceleration continuous and jerk bounded.
    """

    def __init__(self, name: str, t_s: np.ndarray, position_ned_m: np.ndarray) -> None:
        self.name = name
        self._t0 = float(t_s[0])
        self._spline = CubicSpline(t_s - self._t0, position_ned_m, axis=0)
        self.duration_s = float(t_s[-1] - t_s[0])
        # Bounds from a dense evaluation (jerk is piecewise constant, so its knots suffice).
        dense = np.linspace(0.0, self.duration_s, max(2, round(self.duration_s / 0.001)) + 1)
        speed = np.linalg.norm(self._spline(dense, 1), axis=1).max()
        accel = np.linalg.norm(self._spline(dense, 2), axis=1).max()
        jerk = np.linalg.norm(self._spline.c[0] * 6.0, axis=-1).max()
        margin = 1.001  # the dense grid can miss a maximum by a hair
        self.bounds = TrajectoryBounds(
            float(speed) * margin, float(accel) * margin, float(jerk) * margin
        )

    def sample(self, t_s: float) -> TargetSample:
        # Outside the recording: its first / last state, held.
        t = min(max(float(t_s), 0.0), self.duration_s)
        return TargetSample(float(t_s), self._spline(t), self._spline(t, 1), self._spline(t, 2))




def _smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average (edge-padded) along axis 0."""
    if window <= 1:
        return x.copy()
    pad = window // 2
    xp = np.pad(x, ((pad, pad), (0, 0)), mode="edge")
    kernel = np.ones(window) / window
    return np.stack([np.convolve(xp[:, i], kernel, mode="valid")[: len(x)] for i in range(3)], 1)


def _replay_from_arrays(
    t_s: np.ndarray, pos_ned_m: np.ndarray, *, smoothing_s: float = 0.3, name: str = "replay"
) -> SplineTrajectory:
    # Resample on a uniform grid so the smoothing window is a fixed time span.
    t = t_s - t_s[0]
    dt = max(min(float(np.median(np.diff(t))), 0.05), 0.005)
    grid = np.arange(0.0, t[-1] + 0.5 * dt, dt)
    grid[-1] = min(grid[-1], t[-1])
    pos = np.stack([np.interp(grid, t, pos_ned_m[:, i]) for i in range(3)], 1)
    window = max(1, round(smoothing_s / dt)) | 1  # odd, centred
    return SplineTrajectory(name, grid, _smooth(pos, window))


def _builtin_recording(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``erratic`` track as a tracker would have logged it: 10 Hz, 2 cm noise."""
    src = _erratic(seed=seed, duration_s=30.0)
    rng = np.random.default_rng(seed + 7919)
    t = np.arange(0.0, src.duration_s + 1e-9, 0.1)
    pos = np.array([src.sample(float(x)).position_ned_m for x in t])
    return t, pos + rng.normal(0.0, 0.02, pos.shape)


def _replay(
    *, seed: int = 0, path: str | Path | None = None, smoothing_s: float = 0.3
) -> SplineTrajectory:
    if path is None:
        t, pos = _builtin_recording(seed)
    else:
        t, pos = read_track_csv(path)
        logger.info("replay: %d samples over %.1f s from %s", len(t), t[-1] - t[0], path)
    return _replay_from_arrays(t, pos, smoothing_s=smoothing_s)


# --------------------------------------------------------------------- public factory

_BUILDERS: dict[str, Callable[..., Trajectory]] = {
    "forward": lambda seed, **kw: _forward(**kw),
    "backward": lambda seed, **kw: _backward(**kw),
    "turns": lambda seed, **kw: _turns(**kw),
    "erratic": lambda seed, **kw: _erratic(seed=seed, **kw),
    "replay": lambda seed, **kw: _replay(seed=seed, **kw),
}


def make_trajectory(name: str, *, seed: int = 0, **params: Any) -> Trajectory:
    """Build scenario ``name``; ``params`` are the scenario's keyword options (TypeError if not)."""
    try:
        builder = _BUILDERS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}") from None
    return builder(seed, **params)
