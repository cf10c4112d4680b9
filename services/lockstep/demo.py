"""Lock-step demo: single-integrator follower, scripted target, paper's nominal law + CBF filter.

No I/O, no clocks: each step samples the target, computes the paper's nominal command
``u_des = gain · r`` (r = p_t − p_f), filters it with ``SafetyFilter`` and integrates
``p_f += dt · u_safe``. Scenarios follow the paper's Section VI: ``forward``, ``backward``,
``turns``.

Usage: ``python -m services.lockstep.demo [--scenario all] [--mode paper|aware|both]``; prints
one ``key=value`` line per scenario.
"""

from __future__ import annotations

import argparse
import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from schemas.models import Scenario
from services.safety_filter.cbf import FilterConfig, FilterInputs, FilterMode, SafetyFilter

_log = logging.getLogger(__name__)

SCENARIOS: tuple[Scenario, ...] = (Scenario.FORWARD, Scenario.BACKWARD, Scenario.TURNS)
TargetSource = Literal["scripted", "sim"]

_ALTITUDE_NED_M = -10.0  # both vehicles fly 10 m up (NED z down)
_START_GAP_M = 5.0  # follower starts this far behind (south of) the target


class TargetSampleLike(Protocol):
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray


class TargetTrajectory(Protocol):
    """What the demo needs from a trajectory (matches services.sim.trajectories.Trajectory)."""

    @property
    def duration_s(self) -> float: ...

    def sample(self, t_s: float) -> TargetSampleLike: ...


@dataclass(frozen=True, eq=False)
class ScriptedSample:
    t_s: float
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    acceleration_ned_mps2: np.ndarray


@dataclass(frozen=True, eq=False)
class ScriptedTarget:
    """Piecewise-constant-acceleration target: each leg ramps the velocity linearly to
    ``v_end`` over ``duration_s``. Position and velocity are continuous (exact integration)."""

    start_position_ned_m: np.ndarray
    legs: tuple[tuple[float, tuple[float, float, float]], ...]  # (duration_s, v_end_ned_mps)

    @property
    def duration_s(self) -> float:
        return float(sum(d for d, _ in self.legs))

    def sample(self, t_s: float) -> ScriptedSample:
        p = np.array(self.start_position_ned_m, dtype=float)
        v = np.zeros(3)
        t_left = max(0.0, t_s)
        for duration_s, v_end in self.legs:
            acc = (np.array(v_end, dtype=float) - v) / duration_s
            tau = min(t_left, duration_s)
            p = p + v * tau + 0.5 * acc * tau**2
            v_next = v + acc * tau
            if t_left <= duration_s:
                return ScriptedSample(t_s, p, v_next, acc)
            v = v_next
            t_left -= duration_s
        return ScriptedSample(t_s, p, v, np.zeros(3))  # after the script: coast (v ≈ 0)


def scripted_target(name: str) -> ScriptedTarget:
    """Simple targets for the paper's scenarios.

    Kept here (rather than importing ``services.sim.trajectories``) so this demo and its tests
    do not depend on that module; pass ``source="sim"`` to use it instead.
    """
    start = np.array([_START_GAP_M, 0.0, _ALTITUDE_NED_M])
    legs: tuple[tuple[float, tuple[float, float, float]], ...]
    if name == "forward":
        # Accelerate north to 3 m/s, cruise, brake hard (4 m/s²) to a stop at t = 4.5 s.
        legs = ((1.5, (3.0, 0, 0)), (2.25, (3.0, 0, 0)), (0.75, (0, 0, 0)), (5.5, (0, 0, 0)))
    elif name == "backward":
        # Hover 2 s, then fly straight at the follower (−north) at 2.5 m/s.
        legs = ((2.0, (0, 0, 0)), (1.0, (-2.5, 0, 0)), (9.0, (-2.5, 0, 0)))
    elif name == "turns":
        # 3 m/s with sharp (0.3 s, ~14 m/s²) turns, one of them back towards the follower.
        s = 3.0
        d = s / math.sqrt(2.0)
        legs = (
            (1.5, (s, 0, 0)),
            (2.0, (s, 0, 0)),
            (0.3, (0, s, 0)),
            (2.0, (0, s, 0)),
            (0.3, (-d, -d, 0)),
            (2.0, (-d, -d, 0)),
            (0.3, (s, 0, 0)),
            (2.0, (s, 0, 0)),
            (0.3, (0, -s, 0)),
            (2.0, (0, -s, 0)),
            (0.5, (0, 0, 0)),
            (2.0, (0, 0, 0)),
        )
    else:
        raise ValueError(f"unknown scenario {name!r}; expected one of {SCENARIOS}")
    return ScriptedTarget(start, legs)


def _target_and_start(
    scenario: str, source: TargetSource, seed: int
) -> tuple[TargetTrajectory, np.ndarray]:
    if source == "scripted":
        target = scripted_target(scenario)
        follower = np.array(target.start_position_ned_m, dtype=float)
        follower[0] -= _START_GAP_M
        return target, follower
    if source == "sim":
        from services.sim import trajectories  # optional; written by another part of the project

        traj = trajectories.make_trajectory(scenario, seed=seed)
        start = np.asarray(trajectories.initial_follower_position_ned_m(scenario), dtype=float)
        return traj, start
    raise ValueError(f"unknown target source {source!r}; expected 'scripted' or 'sim'")


@dataclass(frozen=True, eq=False)
class DemoResult:
    scenario: str
    mode: str
    alpha_per_s: float
    d_min_m: float
    min_distance_m: float
    mean_distance_m: float
    final_distance_m: float
    steps: int
    status_counts: dict[str, int]
    max_solve_time_us: float
    times_s: np.ndarray = field(repr=False)
    distances_m: np.ndarray = field(repr=False)
    follower_positions_ned_m: np.ndarray = field(repr=False)
    target_positions_ned_m: np.ndarray = field(repr=False)

    def line(self) -> str:
        return (
            f"scenario={self.scenario} mode={self.mode} "
            f"min_distance={self.min_distance_m:.3f} mean_distance={self.mean_distance_m:.3f}"
        )


def run_demo(
    scenario: str,
    mode: FilterMode = "paper",
    alpha: float = 1.0,
    *,
    d_min_m: float = 3.0,
    gain_per_s: float = 1.0,
    dt_s: float = 0.02,
    source: TargetSource = "scripted",
    seed: int = 0,
    config: FilterConfig | None = None,
) -> DemoResult:
    """Run one scenario in lock-step; ``config`` (if given) overrides mode/alpha/d_min."""
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    if config is None:
        config = FilterConfig(mode=mode, alpha_per_s=alpha, d_min_m=d_min_m)
    target, p_f = _target_and_start(scenario, source, seed)
    safety = SafetyFilter(config)
    steps = round(target.duration_s / dt_s)
    times = np.arange(steps + 1) * dt_s
    follower_log = np.empty((steps + 1, 3))
    target_log = np.empty((steps + 1, 3))
    statuses: Counter[str] = Counter()
    max_solve_us = 0.0
    for k, t_s in enumerate(times):
        sample = target.sample(float(t_s))
        p_t = np.asarray(sample.position_ned_m, dtype=float)
        follower_log[k] = p_f
        target_log[k] = p_t
        if k == steps:
            break
        u_des = gain_per_s * (p_t - p_f)  # the paper's nominal law
        result = safety.filter(
            FilterInputs(
                follower_position_ned_m=p_f,
                target_position_ned_m=p_t,
                target_velocity_ned_mps=np.asarray(sample.velocity_ned_mps, dtype=float),
                u_des_ned_mps=u_des,
            )
        )
        statuses[result.status.value] += 1
        max_solve_us = max(max_solve_us, result.solve_time_us)
        p_f = p_f + dt_s * result.u_safe_ned_mps  # single integrator: the command is achieved
    distances = np.linalg.norm(target_log - follower_log, axis=1)
    return DemoResult(
        scenario=scenario,
        mode=config.mode,
        alpha_per_s=config.alpha_per_s,
        d_min_m=config.d_min_m,
        min_distance_m=float(distances.min()),
        mean_distance_m=float(distances.mean()),
        final_distance_m=float(distances[-1]),
        steps=steps,
        status_counts=dict(statuses),
        max_solve_time_us=max_solve_us,
        times_s=times,
        distances_m=distances,
        follower_positions_ned_m=follower_log,
        target_positions_ned_m=target_log,
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="safefollow demo-lockstep", description=__doc__.split("\n")[0])
    p.add_argument("--scenario", choices=(*SCENARIOS, "all"), default="all")
    p.add_argument("--mode", choices=("paper", "aware", "both"), default="paper")
    p.add_argument("--alpha", type=float, default=1.0, help="CBF decay rate α (1/s)")
    p.add_argument("--d-min", type=float, default=3.0, help="minimum distance (m)")
    p.add_argument("--gain", type=float, default=1.0, help="nominal law gain (1/s)")
    p.add_argument("--dt", type=float, default=0.02, help="step (s)")
    p.add_argument("--source", choices=("scripted", "sim"), default="scripted")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    scenarios = SCENARIOS if args.scenario == "all" else (args.scenario,)
    modes: tuple[FilterMode, ...] = ("paper", "aware") if args.mode == "both" else (args.mode,)
    for mode in modes:
        for scenario in scenarios:
            try:
                result = run_demo(
                    scenario,
                    mode,
                    args.alpha,
                    d_min_m=args.d_min,
                    gain_per_s=args.gain,
                    dt_s=args.dt,
                    source=args.source,
                    seed=args.seed,
                )
            except (ValueError, ImportError, AttributeError) as exc:
                _log.error("demo %s/%s failed: %s", scenario, mode, exc)
                return 1
            print(result.line())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
