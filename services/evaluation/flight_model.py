"""How well the robust filter's flight model (A5, A6) predicts a recorded flight.

The robust certificate plans the follower from its reported state with the commands it sent,
each acting ``dead_time_s`` after it was issued, through PX4's velocity loop as
:mod:`services.safety_filter.flight_plan` models it; the true follower must stay inside the
error ball ``ρ(τ) = (e_f + δ/(K + c_d))·τ`` of that plan (docs/robust-cbf.md). Given a record
of setpoints and of the vehicle's reported and true states (``tests/px4/probe_response.py``
flies one on PX4 SITL), this replays the plan from many start times and measures the
deviation the ball has to cover, per horizon τ:

- ``estimate``: the reported position at t0 + τ against the plan (what the next tick sees);
- ``truth``: the true displacement since t0 against the planned one (what the distance to the
  target is made of; the estimate's own offset from the truth is reported apart, as
  ``estimate_offset_drift_m``).

The slope a ball linear in τ needs is ``max_τ deviation(τ)/τ`` over τ ≥ ``min_tau_s``; the
configured slope is :func:`ball_slope_mps`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.evaluation.metrics import interpolate_positions as _interp
from services.safety_filter import flight_plan
from services.safety_filter.config import FilterConfig


def ball_slope_mps(config: FilterConfig) -> float:
    """The error ball's growth the certificate uses: e_f + δ/(K + c_d), K the slowest axis."""
    k_fast = float(np.min(flight_plan._loop_modes(config)[1]))
    return config.v_follower_err_mps + config.backup_accel_err_mps2 / k_fast


@dataclass(frozen=True)
class FlightRecord:
    """One flight on a common clock (s): the setpoints in force from their issue times, and the
    vehicle's reported and true position/velocity (NED, m and m/s) at their sample times."""

    setpoint_t_s: np.ndarray  # (S,)
    setpoint_ned_mps: np.ndarray  # (S, 3)
    estimate_t_s: np.ndarray  # (E,)
    estimate_pos_ned_m: np.ndarray  # (E, 3)
    estimate_vel_ned_mps: np.ndarray  # (E, 3)
    truth_t_s: np.ndarray  # (T,)
    truth_pos_ned_m: np.ndarray  # (T, 3)
    truth_vel_ned_mps: np.ndarray  # (T, 3)

    def __post_init__(self) -> None:
        for name in ("setpoint_t_s", "estimate_t_s", "truth_t_s"):
            t = getattr(self, name)
            if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) < 0) or not np.all(np.isfinite(t)):
                raise ValueError(f"{name} must be finite, increasing, at least 2 samples")


def plan_positions(
    config: FilterConfig,
    record: FlightRecord,
    t0_s: float,
    taus_s: np.ndarray,
    p0_ned_m: np.ndarray,
    v0_ned_mps: np.ndarray,
) -> np.ndarray:
    """The planned positions at ``taus_s`` from (p0, v0) at t0: the loop in force at τ flies the
    setpoint issued last before t0 + τ − dead_time_s (flight_plan's closed form, with the
    saturated phase), the integrator starting at its steady state c_d·v0, as the filter does."""
    td = config.dead_time_s
    st, su = record.setpoint_t_s, record.setpoint_ned_mps
    # change points of the command in force over [t0, t0 + max τ], in plan time
    lo = np.searchsorted(st, t0_s - td, side="right") - 1
    hi = np.searchsorted(st, t0_s + float(taus_s[-1]) - td, side="right")
    starts = [0.0] + [float(t - (t0_s - td)) for t in st[max(lo, 0) + 1 : hi]]
    cmds = [su[max(lo, 0)]] + [su[k] for k in range(max(lo, 0) + 1, hi)]
    x, v = np.asarray(p0_ned_m, float), np.asarray(v0_ned_mps, float)
    i = config.follower_drag_per_s * v
    out = np.empty((taus_s.size, 3))
    seg_end = [*starts[1:], np.inf]
    k_tau = 0
    for s0, s1, u in zip(starts, seg_end, cmds, strict=True):
        idx = k_tau
        while idx < taus_s.size and taus_s[idx] < s1:
            idx += 1
        if idx > k_tau:
            xs, _, _ = flight_plan._flow(config, x, v, i, np.asarray(u, float),
                                         taus_s[k_tau:idx] - s0)
            out[k_tau:idx] = xs
            k_tau = idx
        if k_tau >= taus_s.size:
            break
        x1, v1, i1 = flight_plan._flow(config, x, v, i, np.asarray(u, float),
                                       np.array([s1 - s0]))
        x, v, i = x1[0], v1[0], i1[0]
    return out


@dataclass(frozen=True)
class Envelope:
    """The largest deviation from the plan at each τ, over every start time."""

    taus_s: np.ndarray
    estimate_m: np.ndarray
    truth_m: np.ndarray
    starts: int
    starts_at_tau: np.ndarray  # how many starts reach each τ
    needed_slope_estimate_mps: float
    needed_slope_truth_mps: float
    ball_slope_mps: float
    estimate_offset_drift_m: float  # largest change of |estimate − truth| over one horizon
    truth_outside_ball: float  # fraction of starts whose true deviation leaves ρ(τ) somewhere


def envelope(
    config: FilterConfig,
    record: FlightRecord,
    window_s: tuple[float, float],
    *,
    start_step_s: float = 0.1,
    horizon_s: float = 3.0,
    tau_step_s: float = 0.05,
    min_tau_s: float = 0.2,
) -> Envelope:
    """Replay the plan from every ``start_step_s`` in ``window_s`` (each start's horizon inside
    it) and keep the largest deviation at each τ (see the module docstring)."""
    taus = np.arange(0.0, horizon_s + 1e-9, tau_step_s)
    t0s = np.arange(window_s[0], window_s[1] - horizon_s, start_step_s)
    if t0s.size == 0:
        raise ValueError(f"window {window_s} is shorter than the horizon {horizon_s} s")
    env_e = np.zeros(taus.size)
    env_t = np.zeros(taus.size)
    seen = np.zeros(taus.size, dtype=int)
    drift = 0.0
    outside = 0
    counted = 0
    slope_mps = ball_slope_mps(config)
    rho = slope_mps * taus
    st = record.setpoint_t_s
    for t0 in t0s:
        # The certificate's plans are: the commands in flight, the one sent now, then one
        # escape held for ever. A start counts up to when a second command issued after it
        # would act (a plan with more steps is not one the certificate makes).
        later = st[st > t0]
        t_cut = (later[1] - t0 + config.dead_time_s) if later.size > 1 else np.inf
        n = int(np.searchsorted(taus, t_cut, side="left"))
        if n < 2:
            continue
        tt = taus[:n]
        p0 = _interp(np.array([t0]), record.estimate_t_s, record.estimate_pos_ned_m)[0]
        v0 = _interp(np.array([t0]), record.estimate_t_s, record.estimate_vel_ned_mps)[0]
        plan = plan_positions(config, record, float(t0), tt, p0, v0)
        est = _interp(t0 + tt, record.estimate_t_s, record.estimate_pos_ned_m)
        tru = _interp(t0 + tt, record.truth_t_s, record.truth_pos_ned_m)
        env_e[:n] = np.maximum(env_e[:n], np.linalg.norm(est - plan, axis=1))
        dev_t = np.linalg.norm((tru - tru[0]) - (plan - plan[0]), axis=1)
        env_t[:n] = np.maximum(env_t[:n], dev_t)
        seen[:n] += 1
        counted += 1
        outside += bool(np.any(dev_t > rho[:n]))
        off = (est - tru) - (est[0] - tru[0])
        drift = max(drift, float(np.max(np.linalg.norm(off, axis=1))))
    m = (taus >= min_tau_s - 1e-12) & (seen > 0)
    return Envelope(
        taus_s=taus,
        estimate_m=env_e,
        truth_m=env_t,
        starts=int(t0s.size),
        starts_at_tau=seen,
        needed_slope_estimate_mps=float(np.max(env_e[m] / taus[m])),
        needed_slope_truth_mps=float(np.max(env_t[m] / taus[m])),
        ball_slope_mps=slope_mps,
        estimate_offset_drift_m=drift,
        truth_outside_ball=outside / max(counted, 1),
    )


def response_delay_s(
    config: FilterConfig,
    record: FlightRecord,
    window_s: tuple[float, float],
    candidates_s: Sequence[float],
    **kw: float,
) -> dict[float, float]:
    """For each candidate dead time, the ball slope the truth needs: the best-fitting dead time
    is the one that needs the least."""
    return {
        float(td): envelope(config.model_copy(update={"dead_time_s": float(td)}), record,
                            window_s, **kw).needed_slope_truth_mps
        for td in candidates_s
    }
