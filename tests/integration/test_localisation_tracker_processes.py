"""Localisation adapters and the tracker as real processes, fed by a truth stream from the test.

The test process plays the simulator: it publishes ``truth`` of the target (a rounded-square
path at a constant 2 m/s: straight legs and 90° right turns) and of a hovering follower, plus the
follower's ``telemetry``, at 100 Hz with ``stamp = time.time()``. Because the path is analytic,
"the truth at a sample's stamp" is evaluated exactly (it is what the adapter interpolates from
the published samples, to well under the noise of every source).

Checked end to end over zenoh: each sensing model's rate, latency and noise against its
configuration (``default_config``), the tracker's error per source, a gps→mocap switch by the
real ``safefollow source set`` CLI (error drops, no jump, refusal of a silent source), bad
payloads on ``pose/*`` (rejected, counted, harmless), and SIGTERM (exit 0 within 1 s) of every
process started.

Tolerances are statistical where the quantity is random (a few seconds of samples), stated next
to each check. The sensing models are seeded (``SEED``), so the sample stream of one seed is the
same from run to run (loss pattern, noise and latency per ``seq``); the tolerances do not rely
on that, they hold for any seed with a large margin.

Run: ``.venv/bin/pytest -q tests/integration/test_localisation_tracker_processes.py -s``
(``-s`` prints the measured figures).
"""

from __future__ import annotations

import itertools
import math
import os
import random
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from schemas import (
    Keys,
    PoseEstimate,
    ServiceState,
    ServiceStatus,
    StateSource,
    TrackState,
    VehicleState,
    decode,
    encode,
    encoding_for,
)
from services.localisation.sensing import SensingConfig, default_config
from services.localisation.service import MAX_SLEEP_S, TRUTH_EXTRAPOLATION_S, TRUTH_MAX_GAP_S
from services.tracker.kalman_model import TrackerConfig
from tests.support import REPO, Collector, ServiceProcess, wait_for

pytestmark = pytest.mark.timeout(90)

KEYS = Keys()
TARGET = "target"
FOLLOWER = "follower"
SEED = 1  # sensing seed of every localisation process (seed 1: no gps fix loss for minutes)
SPEED_MPS = 2.0  # target ground speed
TURN_RADIUS_M = 4.0  # 90° right turns: centripetal acceleration 1 m/s²
LEG_M = 4.0  # straight part of each side (2 s at 2 m/s)
ALTITUDE_M = 10.0
TRUTH_RATE_HZ = 100.0
FOLLOWER_POS_NED_M = (-8.0, -8.0, -ALTITUDE_M)

STARTUP_S = 20.0  # a python service process takes 1-3 s to start; 20 s on a loaded 2-core VM
SIGTERM_LIMIT_S = 1.0  # docs/architecture.md: SIGTERM stops a service within 1 s


# ---- the target's path -----------------------------------------------------------------------


class RoundedSquare:
    """Constant-speed closed path: straight leg, 90° right turn, four times (NED, z fixed)."""

    def __init__(self, t0_s: float) -> None:
        self.t0_s = t0_s
        quarter_turn_m = 0.5 * math.pi * TURN_RADIUS_M
        self.side_m = LEG_M + quarter_turn_m
        self.perimeter_m = 4.0 * self.side_m
        # start point and heading of each side (heading from north towards east)
        self._starts: list[tuple[np.ndarray, float]] = []
        p, heading = np.zeros(2), 0.0
        for _ in range(4):
            self._starts.append((p.copy(), heading))
            end = p + LEG_M * _dir(heading)
            centre = end + TURN_RADIUS_M * _dir(heading + 0.5 * math.pi)
            heading += 0.5 * math.pi
            p = centre + TURN_RADIUS_M * _dir(heading - 0.5 * math.pi)

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) NED at Unix time ``t_s``."""
        s = (SPEED_MPS * (t_s - self.t0_s)) % self.perimeter_m
        k = min(3, int(s // self.side_m))
        u = s - k * self.side_m
        start, heading = self._starts[k]
        if u <= LEG_M:
            xy = start + u * _dir(heading)
            vxy = SPEED_MPS * _dir(heading)
        else:
            end = start + LEG_M * _dir(heading)
            centre = end + TURN_RADIUS_M * _dir(heading + 0.5 * math.pi)
            theta = (u - LEG_M) / TURN_RADIUS_M
            xy = centre + TURN_RADIUS_M * _dir(heading - 0.5 * math.pi + theta)
            vxy = SPEED_MPS * _dir(heading + theta)
        return np.array([xy[0], xy[1], -ALTITUDE_M]), np.array([vxy[0], vxy[1], 0.0])

    def positions(self, stamps: np.ndarray) -> np.ndarray:
        return np.array([self.state(float(t))[0] for t in stamps])

    def velocities(self, stamps: np.ndarray) -> np.ndarray:
        return np.array([self.state(float(t))[1] for t in stamps])


def _dir(heading: float) -> np.ndarray:
    return np.array([math.cos(heading), math.sin(heading)])


class TruthPublisher:
    """The simulator's part: truth of both vehicles and the follower's telemetry at 100 Hz."""

    def __init__(self, session: zenoh.Session) -> None:
        self.path = RoundedSquare(time.time())
        self._session = session
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="truth", daemon=True)
        self.published = 0
        self.stamps: list[float] = []  # every truth stamp published (s, unix)

    def __enter__(self) -> TruthPublisher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        s = self._session
        enc = encoding_for(VehicleState)
        pubs = {
            "target": s.declare_publisher(KEYS.truth(TARGET), encoding=enc),
            "follower": s.declare_publisher(KEYS.truth(FOLLOWER), encoding=enc),
            "telemetry": s.declare_publisher(KEYS.telemetry(FOLLOWER), encoding=enc),
        }
        period_s = 1.0 / TRUTH_RATE_HZ
        next_mono = time.monotonic()
        seq = 0
        try:
            while not self._stop.is_set():
                now = time.time()
                p, v = self.path.state(now)
                pubs["target"].put(encode(VehicleState(
                    stamp=now, seq=seq, vehicle=TARGET, source=StateSource.SIM,
                    position_ned_m=tuple(p), velocity_ned_mps=tuple(v),
                )))
                for name, source in (("follower", StateSource.SIM),
                                     ("telemetry", StateSource.AUTOPILOT)):
                    pubs[name].put(encode(VehicleState(
                        stamp=now, seq=seq, vehicle=FOLLOWER, source=source,
                        position_ned_m=FOLLOWER_POS_NED_M, velocity_ned_mps=(0.0, 0.0, 0.0),
                    )))
                seq += 1
                self.published = seq
                self.stamps.append(now)
                next_mono += period_s
                delay = next_mono - time.monotonic()
                if delay < -period_s:  # fell behind (loaded machine): do not burst
                    next_mono = time.monotonic()
                elif delay > 0:
                    self._stop.wait(delay)
        finally:
            for pub in pubs.values():
                pub.undeclare()


# ---- collectors and processes ----------------------------------------------------------------


@dataclass(frozen=True)
class Received:
    recv_s: float  # time.time() in the callback
    msg: object


def _subscribe(session: zenoh.Session, key: str, model: type) -> tuple[Collector, object]:
    col = Collector()

    def on_sample(sample: zenoh.Sample) -> None:
        recv = time.time()
        col.add(Received(recv, decode(sample.payload.to_bytes(), model)))

    return col, session.declare_subscriber(key, on_sample)


def _window(col: Collector, t_from: float, t_to: float) -> list[Received]:
    return [r for r in col.snapshot() if t_from <= r.recv_s <= t_to]


def _localisation(tmp_path: Path, endpoint: str, source: str) -> ServiceProcess:
    return ServiceProcess(
        ["service", "localisation", "--source", source, "--seed", str(SEED),
         "--vehicles", f"{TARGET},{FOLLOWER}", "--connect", endpoint,
         "--instance", f"loc-{source}"],
        tmp_path / f"localisation-{source}.log",
    )


def _tracker(tmp_path: Path, endpoint: str, source: str) -> ServiceProcess:
    return ServiceProcess(
        ["service", "tracker", "--source", source, "--connect", endpoint,
         "--instance", f"tracker-{source}"],
        tmp_path / f"tracker-{source}.log",
    )


def _wait_running(predicate: object, procs: list[ServiceProcess], what: str) -> None:
    """wait_for(predicate), failing at once with the log if a process has exited."""

    def check() -> object:
        for proc in procs:
            if proc.proc.poll() is not None:
                raise AssertionError(f"{proc.args[:4]} exited with {proc.proc.returncode} while "
                                     f"waiting for {what}:\n{proc.log_text()[-3000:]}")
        return predicate()  # type: ignore[operator]

    wait_for(check, STARTUP_S, what)


def _stop(proc: ServiceProcess) -> float:
    """SIGTERM: the process must exit 0 within SIGTERM_LIMIT_S."""
    rc, took_s = proc.terminate(timeout_s=5.0)
    assert rc == 0, f"exit code {rc}\n{proc.log_text()[-3000:]}"
    assert took_s < SIGTERM_LIMIT_S, f"SIGTERM took {took_s:.2f} s\n{proc.log_text()[-2000:]}"
    return took_s


def _cli(endpoint: str, *args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args, "--connect", endpoint],
        capture_output=True, text=True, timeout=timeout_s, cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"}, check=False,
    )


@pytest.fixture
def truth(zsession: zenoh.Session) -> Iterator[TruthPublisher]:
    with TruthPublisher(zsession) as pub:
        yield pub


# ---- figures ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SensingFigures:
    n: int
    duration_s: float
    sample_rate_hz: float  # sensor clock from seq/stamp, lost samples included
    delivered_rate_hz: float
    loss_fraction: float
    latency_mean_s: float
    latency_median_s: float
    latency_min_s: float
    hop_median_s: float  # receive - sent_at: the zenoh hop
    error_mean_ned_m: np.ndarray
    error_std_ned_m: np.ndarray
    noise_ratio: float  # pooled std of (error - mean) / configured noise std


def sensing_figures(samples: list[Received], path: RoundedSquare, cfg: SensingConfig
                    ) -> SensingFigures:
    poses: list[PoseEstimate] = [r.msg for r in samples]  # type: ignore[misc]
    stamps = np.array([p.stamp for p in poses])
    seqs = np.array([p.seq for p in poses])
    recv = np.array([r.recv_s for r in samples])
    sent = np.array([p.sent_at for p in poses])
    pos = np.array([p.position_ned_m for p in poses])
    span_s = float(stamps[-1] - stamps[0])
    taken = int(seqs[-1] - seqs[0]) + 1
    err = pos - path.positions(stamps)
    mean = err.mean(axis=0)
    std = err.std(axis=0, ddof=1)
    sigma = np.asarray(cfg.noise_std_ned_m)
    z = (err - mean) / sigma
    return SensingFigures(
        n=len(poses), duration_s=span_s,
        sample_rate_hz=(taken - 1) / span_s,
        delivered_rate_hz=(len(poses) - 1) / span_s,
        loss_fraction=1.0 - len(poses) / taken,
        latency_mean_s=float(np.mean(recv - stamps)),
        latency_median_s=float(np.median(recv - stamps)),
        latency_min_s=float(np.min(recv - stamps)),
        hop_median_s=float(np.median(recv - sent)),
        error_mean_ned_m=mean, error_std_ned_m=std,
        noise_ratio=float(np.sqrt(np.sum(z**2) / (z.size - 3))),
    )


def stalled_truth_gaps(truth_stamps: list[float]) -> list[tuple[float, float]]:
    """The gaps in the truth this test published longer than the adapter bridges."""
    t = sorted(truth_stamps)
    return [(a, b) for a, b in itertools.pairwise(t) if b - a > TRUTH_MAX_GAP_S]


def truth_skipped_slots(truth_stamps: list[float], first_s: float, last_s: float,
                        period_s: float, jitter_s: float) -> tuple[int, int]:
    """How many sensor slots between the samples at ``first_s`` and ``last_s`` fell in a truth
    gap the adapter cannot bridge (longer than TRUTH_MAX_GAP_S): those it skips, uncounted.

    The slots lie on the grid first_s + j·period, each moved by up to ``jitter_s``. A slot
    inside a gap is skipped unless it is within TRUTH_EXTRAPOLATION_S after the gap's start
    (the adapter may extrapolate to it). Returns (fewest, most) skipped slots: the counts
    with every slot's uncertainty taken against and for skipping. Counting slots, not seconds,
    matters at 10 Hz: a 0.17 s gap skips one or two slots, not 1.7.
    """
    n = round((last_s - first_s) / period_s) + 1
    grid = first_s + period_s * np.arange(n)
    fewest = most = 0
    for a, b in stalled_truth_gaps(truth_stamps):
        fewest += int(np.sum((grid > a + TRUTH_EXTRAPOLATION_S + jitter_s) & (grid < b - jitter_s)))
        most += int(np.sum((grid > a - jitter_s) & (grid < b + jitter_s)))
    return fewest, most


def loss_fraction_bounds(cfg: SensingConfig, window_s: float, n_taken: int) -> tuple[float, float]:
    """Where the lost fraction of ``n_taken`` samples over ``window_s`` falls (≈ ±3σ).

    Losses come in Gilbert–Elliott bursts: over a window T the number of bursts is about
    Poisson(T / burst_mean_good_s) and each loses Exp(burst_mean_bad_s)·loss_bad of the time,
    so the lost fraction has variance ≈ 2·bad²·loss_bad² / (good·T); plus the binomial
    loss_good term. A few seconds hold ~1 burst, hence the wide band.
    """
    p = cfg.expected_link_loss_fraction()
    var_burst = 2.0 * cfg.burst_mean_bad_s**2 * cfg.loss_bad**2 / (cfg.burst_mean_good_s * window_s)
    var_binom = p * (1.0 - p) / n_taken
    half = 3.0 * math.sqrt(var_burst + var_binom)
    return max(0.0, p - half), min(1.0, p + half)


def model_latency_median_s(cfg: SensingConfig) -> float:
    """Median of the model's latency: latency_min_s + gamma(k, θ) with the configured mean and
    std (see SensingModel), from a large seeded sample."""
    excess = cfg.latency_mean_s - cfg.latency_min_s
    if cfg.latency_std_s == 0.0:
        return cfg.latency_mean_s
    k = (excess / cfg.latency_std_s) ** 2
    theta = cfg.latency_std_s**2 / excess
    return cfg.latency_min_s + float(np.median(np.random.default_rng(0).gamma(k, theta, 200_000)))


def expected_noise_ratio(cfg: SensingConfig, window_s: float) -> float:
    """The bias is a Gauss–Markov process (τ = bias_tau_s): within a window T it drifts, which
    adds ≈ σ_b²·T/(3τ) to the variance of the error about its window mean (pooled over axes)."""
    sn = np.asarray(cfg.noise_std_ned_m)
    sb = np.asarray(cfg.bias_std_ned_m)
    extra = sb**2 * window_s / (3.0 * cfg.bias_tau_s)
    return float(np.sqrt(np.mean((sn**2 + extra) / sn**2)))


def report(title: str, **figures: object) -> None:
    parts = []
    for k, v in figures.items():
        if isinstance(v, float):
            parts.append(f"{k}={v:.4g}")
        elif isinstance(v, np.ndarray):
            parts.append(f"{k}=[{', '.join(f'{x:.4g}' for x in v)}]")
        else:
            parts.append(f"{k}={v}")
    print(f"\n[{title}] " + " ".join(parts))


# ---- 1. sensing models ------------------------------------------------------------------------

SAMPLE_WINDOW_S = {"mocap": 3.0, "gps": 4.0, "uips": 3.5}  # enough samples for each rate


def test_that_only_slots_in_truth_gaps_the_adapter_cannot_bridge_count_as_skipped() -> None:
    assert TRUTH_EXTRAPOLATION_S < 0.02 and TRUTH_MAX_GAP_S < 0.15

    def truth_100hz_without(a: float, b: float) -> list[float]:
        return [t for t in np.round(np.arange(0.0, 1.2, 0.01), 6) if not a < t < b]

    # 10 Hz slots 0.0 … 1.0. A 0.17 s gap 0.21 → 0.38 (the CI case) holds the slot at 0.3
    # only: one skipped, not 1.7.
    stall = truth_100hz_without(0.21, 0.38)
    assert truth_skipped_slots(stall, 0.0, 1.0, 0.1, 0.0) == (1, 1)
    # slots jittered by up to 0.045 s may be 0.2 … 0.4 or only 0.3
    assert truth_skipped_slots(stall, 0.0, 1.0, 0.1, 0.045) == (1, 3)
    # a slot just after the gap opens may be extrapolated to: the fewest leaves it out
    assert truth_skipped_slots(truth_100hz_without(0.095, 0.3), 0.0, 1.0, 0.1, 0.0) == (1, 2)
    # a gap the adapter bridges skips nothing; nor does one outside the samples' span
    assert truth_skipped_slots(truth_100hz_without(0.25, 0.25 + 0.09), 0.0, 1.0, 0.1, 0.0) == (0, 0)
    assert truth_skipped_slots(stall, 0.5, 1.0, 0.1, 0.0) == (0, 0)


@pytest.mark.parametrize("source", ["gps", "mocap", "uips"])
def test_that_each_localisation_process_matches_its_sensing_model(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session, truth: TruthPublisher,
    source: str,
) -> None:
    cfg = default_config(source)  # type: ignore[arg-type]
    col, sub = _subscribe(zsession, KEYS.pose("*", source), PoseEstimate)
    with _localisation(tmp_path, zenoh_endpoint, source) as loc:
        _wait_running(col.snapshot, [loc], f"a {source} pose")
        # skip the first 0.3 s (first samples: session joining) then take the window
        t_from = time.time() + 0.3
        t_to = t_from + SAMPLE_WINDOW_S[source]
        time.sleep(max(0.0, t_to - time.time()) + 0.05)
        took_s = _stop(loc)
    sub.undeclare()  # type: ignore[attr-defined]

    window = _window(col, t_from, t_to)
    target = [r for r in window if r.msg.vehicle == TARGET]  # type: ignore[attr-defined]
    follower = [r for r in window if r.msg.vehicle == FOLLOWER]  # type: ignore[attr-defined]
    assert all(r.msg.source == source for r in window)  # type: ignore[attr-defined]
    assert len(target) >= 20, f"only {len(target)} target poses"
    f = sensing_figures(target, truth.path, cfg)
    taken = round(f.sample_rate_hz * f.duration_s) + 1
    loss_lo, loss_hi = loss_fraction_bounds(cfg, f.duration_s, taken)
    ratio_expected = expected_noise_ratio(cfg, f.duration_s)
    report(f"sensing {source}", n=f.n, window_s=f.duration_s, sample_rate_hz=f.sample_rate_hz,
           delivered_rate_hz=f.delivered_rate_hz, loss=f.loss_fraction,
           loss_band=f"[{loss_lo:.3f},{loss_hi:.3f}]",
           latency_mean_ms=f.latency_mean_s * 1e3, latency_median_ms=f.latency_median_s * 1e3,
           model_median_ms=model_latency_median_s(cfg) * 1e3, latency_min_ms=f.latency_min_s * 1e3,
           hop_median_ms=f.hop_median_s * 1e3, err_mean_m=f.error_mean_ned_m,
           err_std_m=f.error_std_ned_m, noise_ratio=f.noise_ratio,
           noise_ratio_expected=ratio_expected, sigterm_s=took_s)

    # Rate. The sensor clock (seq counts lost samples too) runs at rate_hz: the samples taken
    # between the first and the last are the grid's slots, to 1 % (uips' jitter is clipped
    # to ±0.45 period, which the rounding of the slot count absorbs). The one exception is a
    # slot with no truth to sample: when the truth stream stalls for more than
    # TRUTH_MAX_GAP_S (a loaded machine), the adapter skips those slots uncounted, as it
    # should. CI measured 114.3 Hz for 120 and 9.74 for 10 that way; the slots that fell in
    # the stalls are counted here and taken out, so a real clock error still fails.
    pose_stamps = sorted(float(r.msg.stamp) for r in target)  # type: ignore[attr-defined]
    period_s = 1.0 / cfg.rate_hz
    slots = round(f.duration_s / period_s)  # grid intervals from the first to the last sample
    fewest, most = truth_skipped_slots(truth.stamps, pose_stamps[0], pose_stamps[-1], period_s,
                                       0.45 * period_s if cfg.sample_jitter_std_s > 0 else 0.0)
    taken_intervals = f.sample_rate_hz * f.duration_s
    tol = 0.01 * slots
    assert slots - most - tol <= taken_intervals <= slots - fewest + tol, (
        f"sample rate {f.sample_rate_hz:.2f} Hz: {taken_intervals:.1f} slots taken of "
        f"{slots} on the {cfg.rate_hz:g} Hz clock, {fewest}–{most} skipped in truth stalls")
    # The lost fraction of this window lies in the ~3σ band of the burst-loss model. It is
    # counted from seq, so every sample must come once and in order (a duplicate or a reorder
    # would hide a loss). The delivered rate is then the clock's less the losses by definition,
    # so it is not checked against the configured rate: the slots skipped in a truth stall
    # carry no seq (CI: a 0.17 s stall made gps deliver 2.5 % under 10 Hz x (1 - loss)).
    target_seqs = [r.msg.seq for r in target]  # type: ignore[attr-defined]
    assert all(b > a for a, b in itertools.pairwise(target_seqs)), "seq not increasing"
    assert loss_lo <= f.loss_fraction <= loss_hi, (f.loss_fraction, loss_lo, loss_hi)
    # The follower is observed by the same process at the same rate (same model, own streams).
    assert len(follower) >= 0.5 * len(target)

    # Latency (receive time − stamp, the zenoh hop included). Never below the floor: a sample
    # is published only once its delivery time has come. The median is the model's median
    # within 3 standard errors (≈ 1.25·std/√n); above it the adapter's loop may wake up to
    # MAX_SLEEP_S late and the VM's scheduler adds ~1 ms more under load. The mean can only be
    # above the configured mean (3 standard errors below for the jitter); a process starved
    # for a few hundred ms on a loaded 2-core VM delays a whole batch, which moves the mean but
    # not the median, so the mean's upper bound is loose (+20 ms) and the median is the check.
    sem_s = cfg.latency_std_s / math.sqrt(f.n)
    median_s = model_latency_median_s(cfg)
    assert f.latency_min_s >= cfg.latency_min_s - 1e-6
    assert f.latency_median_s >= median_s - 3 * 1.25 * sem_s
    assert f.latency_median_s <= median_s + 3 * 1.25 * sem_s + MAX_SLEEP_S + 0.001
    assert cfg.latency_mean_s - 3 * sem_s <= f.latency_mean_s <= cfg.latency_mean_s + 0.020
    # sent_at is when the adapter published: the hop to us is ~0.1 ms; 5 ms allows a loaded VM.
    assert 0.0 <= f.hop_median_s < 0.005

    # Noise: the spread of the error about its mean, per axis normalised by the configured
    # white-noise std and pooled over axes, is 1 (slightly more from the bias drifting within
    # the window). 4 standard errors of a std estimate (1/sqrt(2N)) plus 0.05 for the adapter's
    # truth interpolation (tens of µm on 1 mm, at 1 m/s²).
    tol = 4.0 / math.sqrt(2.0 * 3 * f.n) + 0.05
    assert abs(f.noise_ratio - ratio_expected) <= tol, (f.noise_ratio, ratio_expected, tol)
    # The mean error is the bias (std bias_std per axis) plus the noise's mean: within 4 σ per
    # axis. A stamp that is not "when true" would show as v·Δt here (2 mm per ms at 2 m/s).
    mean_sigma = np.sqrt(np.square(cfg.bias_std_ned_m)
                         + np.square(cfg.noise_std_ned_m) / f.n)
    assert np.all(np.abs(f.error_mean_ned_m) <= 4.0 * mean_sigma), (f.error_mean_ned_m,
                                                                    mean_sigma)


# ---- 2. tracker error per source --------------------------------------------------------------


@dataclass(frozen=True)
class TrackFigures:
    n: int
    rate_hz: float
    pos_rms_m: float
    pos_max_m: float
    pos_rms_debiased_m: float  # after removing the source's mean error in the window (its bias)
    vel_rms_mps: float
    vel_max_mps: float
    max_step_m: float  # largest |Δp - v_true·Δt| between consecutive tracks
    # The same two less each track's prediction allowance (aged_allowance_m): what the
    # fixed bounds are checked on.
    pos_rms_beyond_allowance_m: float
    pos_max_beyond_allowance_m: float
    max_step_beyond_allowance_m: float


# A track predicted over a gap in its samples carries the prediction's error. Such gaps come
# from this machine, not the tracker: a truth stall of a few hundred ms on a loaded VM leaves
# the adapter nothing to sample (CI saw 0.17 s). Per second of age beyond a fresh sample's,
# the velocity error (mocap ~0.15 m/s measured; 0.5 allowed) and the path's turn (≤ 1 m/s²).
AGED_VEL_ERR_MPS = 0.5
AGED_ACCEL_MPS2 = 1.0


def aged_allowance_m(age_s: np.ndarray, fresh_age_s: float) -> np.ndarray:
    """What a prediction over ``age_s − fresh_age_s`` may add to the error (0 when fresh)."""
    e = np.maximum(np.asarray(age_s, dtype=float) - fresh_age_s, 0.0)
    return AGED_VEL_ERR_MPS * e + 0.5 * AGED_ACCEL_MPS2 * e * e


def fresh_track_age_s(cfg: SensingConfig) -> float:
    """The largest measurement age of a track whose source sampled on time: two periods, the
    mean latency and 10 ms of scheduling."""
    return 2.0 / cfg.rate_hz + cfg.latency_mean_s + 0.010


def track_figures(tracks: list[Received], path: RoundedSquare, bias_ned_m: np.ndarray,
                  fresh_age_s: float = math.inf,
                  truth_gaps: Sequence[tuple[float, float]] = ()) -> TrackFigures:
    """``fresh_age_s``: the largest measurement age of a track whose source sampled on time
    (two periods and the latency). An older track gets aged_allowance_m on its bounds only if
    a stall of the truth (``truth_gaps``, seen by this test) overlaps the time since its newest
    measurement: a tracker that stops fusing by itself is not excused."""
    msgs: list[TrackState] = [r.msg for r in tracks]  # type: ignore[misc]
    stamps = np.array([m.stamp for m in msgs])
    excused = np.array([any(a < m.stamp and b > m.newest_measurement_stamp for a, b in truth_gaps)
                        for m in msgs], dtype=bool)
    ages = np.array([m.measurement_age_s for m in msgs])
    allowance = np.where(excused, aged_allowance_m(ages, fresh_age_s), 0.0)
    pos = np.array([m.position_ned_m for m in msgs])
    vel = np.array([m.velocity_ned_mps for m in msgs])
    perr = pos - path.positions(stamps)
    verr = vel - path.velocities(stamps)
    pn = np.linalg.norm(perr, axis=1)
    vn = np.linalg.norm(verr, axis=1)
    steps = np.diff(pos, axis=0) - path.velocities(stamps[:-1]) * np.diff(stamps)[:, None]
    return TrackFigures(
        n=len(msgs), rate_hz=(len(msgs) - 1) / float(stamps[-1] - stamps[0]),
        pos_rms_m=float(np.sqrt(np.mean(pn**2))), pos_max_m=float(pn.max()),
        pos_rms_debiased_m=float(np.sqrt(np.mean(np.sum((perr - bias_ned_m) ** 2, axis=1)))),
        vel_rms_mps=float(np.sqrt(np.mean(vn**2))), vel_max_mps=float(vn.max()),
        max_step_m=float(np.linalg.norm(steps, axis=1).max()),
        pos_rms_beyond_allowance_m=float(np.sqrt(np.mean(np.maximum(pn - allowance, 0.0) ** 2))),
        pos_max_beyond_allowance_m=float((pn - allowance).max()),
        # a step after a gap corrects the prediction of the track before it
        max_step_beyond_allowance_m=float(
            (np.linalg.norm(steps, axis=1) - np.maximum(allowance[:-1], allowance[1:])).max()),
    )


@dataclass(frozen=True)
class TrackBound:
    pos_rms_m: float
    pos_max_m: float
    vel_rms_mps: float


# Bounds on the tracker's error against truth at the TrackState stamp (the present), per source.
# gps: the bias cannot be estimated from gps alone, so the total error is bounded by the
#   window's measured gps bias plus one white-noise norm (|σ_n| = 1.22 m), and the error after
#   removing that bias by |σ_n| (the filter must do better than one raw sample); measured
#   ~1.4 m total / ~0.7 m debiased / ~0.9 m/s.
# mocap: 1 cm rms is the error an uncompensated 5 ms latency would give at 2 m/s, so meeting it
#   shows the prediction to the present; measured ~3 mm rms, ~11 mm max, ~0.15 m/s.
# uips: 16 Hz with ~2 cm noise; between samples the filter extrapolates ≤ 62 ms + 15 ms with
#   its velocity error; measured ~5 cm rms, ~12 cm max, ~0.4 m/s. Bounds ≈ 2.5x the measured.
TRACK_BOUNDS = {
    "gps": TrackBound(pos_rms_m=math.nan, pos_max_m=math.nan, vel_rms_mps=2.0),
    "mocap": TrackBound(pos_rms_m=0.010, pos_max_m=0.03, vel_rms_mps=0.4),
    "uips": TrackBound(pos_rms_m=0.12, pos_max_m=0.3, vel_rms_mps=1.0),
}

TRACK_SETTLE_S = 1.5  # from the first track: the filter converges (velocity from 5 m/s std)
TRACK_WINDOW_S = 3.5


@pytest.mark.parametrize("source", ["gps", "mocap", "uips"])
def test_that_the_tracker_follows_the_moving_target_with_each_source(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session, truth: TruthPublisher,
    source: str,
) -> None:
    cfg = default_config(source)  # type: ignore[arg-type]
    poses, sub_p = _subscribe(zsession, KEYS.pose(TARGET, source), PoseEstimate)
    tracks, sub_t = _subscribe(zsession, KEYS.track(FOLLOWER, TARGET), TrackState)
    with _localisation(tmp_path, zenoh_endpoint, source) as loc, \
            _tracker(tmp_path, zenoh_endpoint, source) as trk:
        _wait_running(tracks.snapshot, [loc, trk], "a TrackState")
        t_from = time.time() + TRACK_SETTLE_S
        t_to = t_from + TRACK_WINDOW_S
        time.sleep(max(0.0, t_to - time.time()) + 0.05)
        took_trk = _stop(trk)
        took_loc = _stop(loc)
    sub_p.undeclare()  # type: ignore[attr-defined]
    sub_t.undeclare()  # type: ignore[attr-defined]

    window = _window(tracks, t_from, t_to)
    assert all(r.msg.source == source for r in window)  # type: ignore[attr-defined]
    raw = sensing_figures(_window(poses, t_from - 1.0, t_to), truth.path, cfg)
    f = track_figures(window, truth.path, raw.error_mean_ned_m,
                      fresh_age_s=fresh_track_age_s(cfg),
                      truth_gaps=stalled_truth_gaps(truth.stamps))
    report(f"tracker {source}", n=f.n, rate_hz=f.rate_hz, pos_rms_m=f.pos_rms_m,
           pos_max_m=f.pos_max_m, pos_max_beyond_allowance_m=f.pos_max_beyond_allowance_m,
           pos_rms_debiased_m=f.pos_rms_debiased_m,
           vel_rms_mps=f.vel_rms_mps, vel_max_mps=f.vel_max_mps, max_step_m=f.max_step_m,
           source_bias_m=raw.error_mean_ned_m, sigterm_s=(took_trk, took_loc))

    # A track per fused sample, and the 50 Hz deadline between samples: at least 50 Hz, at most
    # 50 Hz plus the source's rate; 5 % covers a missed deadline or two on a loaded machine.
    assert 0.95 * 50.0 <= f.rate_hz <= 1.05 * (50.0 + cfg.rate_hz)
    b = TRACK_BOUNDS[source]
    if source == "gps":
        noise_norm_m = float(np.linalg.norm(cfg.noise_std_ned_m))
        assert f.pos_rms_debiased_m <= noise_norm_m
        assert f.pos_rms_m <= float(np.linalg.norm(raw.error_mean_ned_m)) + noise_norm_m
    else:
        assert f.pos_rms_beyond_allowance_m <= b.pos_rms_m
        assert f.pos_max_beyond_allowance_m <= b.pos_max_m
    assert f.vel_rms_mps <= b.vel_rms_mps


# ---- 3. switching gps -> mocap at runtime -----------------------------------------------------


def _errors(tracks: list[Received], path: RoundedSquare) -> np.ndarray:
    stamps = np.array([r.msg.stamp for r in tracks])  # type: ignore[attr-defined]
    pos = np.array([r.msg.position_ned_m for r in tracks])  # type: ignore[attr-defined]
    return np.linalg.norm(pos - path.positions(stamps), axis=1)


def _latest_status(statuses: Collector, service: str) -> ServiceStatus | None:
    found = [r.msg for r in statuses.snapshot() if r.msg.service == service]  # type: ignore[attr-defined]
    return found[-1] if found else None


def test_that_switching_from_gps_to_mocap_lowers_the_error_without_a_jump(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session, truth: TruthPublisher,
) -> None:
    kcfg = TrackerConfig()
    mocap = default_config("mocap")
    tracks, sub_t = _subscribe(zsession, KEYS.track(FOLLOWER, TARGET), TrackState)
    mocap_poses, sub_m = _subscribe(zsession, KEYS.pose(TARGET, "mocap"), PoseEstimate)
    gps_poses, sub_g = _subscribe(zsession, KEYS.pose(TARGET, "gps"), PoseEstimate)
    statuses, sub_s = _subscribe(zsession, KEYS.status(FOLLOWER, "tracker"), ServiceStatus)
    with _localisation(tmp_path, zenoh_endpoint, "gps") as loc_gps, \
            _localisation(tmp_path, zenoh_endpoint, "mocap") as loc_mocap, \
            _tracker(tmp_path, zenoh_endpoint, "gps") as trk:
        _wait_running(lambda: tracks.snapshot() and mocap_poses.snapshot(),
                      [loc_gps, loc_mocap, trk], "a TrackState and a mocap pose")
        time.sleep(TRACK_SETTLE_S + 1.5)  # converge on gps, then 1.5 s of gps-based track

        got = _cli(zenoh_endpoint, "source", "get", FOLLOWER)
        assert got.returncode == 0, got.stderr
        assert got.stdout.strip() == f"{FOLLOWER}\tgps"

        t_request = time.time()
        before = _window(tracks, t_request - 1.5, t_request)
        err_before = _errors(before, truth.path)
        assert all(r.msg.source == "gps" for r in before)  # type: ignore[attr-defined]
        switched = _cli(zenoh_endpoint, "source", "set", FOLLOWER, "mocap")
        t_reply = time.time()
        assert switched.returncode == 0, switched.stderr
        assert switched.stdout.strip() == f"{FOLLOWER}\tmocap", switched.stdout

        # The switch offset (≈ the gps error) decays over max(switch_blend_s,
        # 1.5·|offset|/switch_max_rate_mps); wait for that (+1 s: 3 σ of the gps error), then
        # take 0.5 s of the settled mocap track.
        offset_m = float(err_before.max())
        blend_s = max(kcfg.switch_blend_s, 1.5 * offset_m / kcfg.switch_max_rate_mps)
        t_settled = t_reply + blend_s + 1.0
        time.sleep(max(0.0, t_settled + 0.5 - time.time()) + 0.05)
        after = _window(tracks, t_settled, t_settled + 0.5)
        err_after = _errors(after, truth.path)

        got = _cli(zenoh_endpoint, "source", "get", FOLLOWER)
        assert got.returncode == 0, got.stderr
        assert got.stdout.strip() == f"{FOLLOWER}\tmocap"

        # uips is not running: refused, exit code non-zero, reason on stderr, nothing changed
        refused = _cli(zenoh_endpoint, "source", "set", FOLLOWER, "uips")
        assert refused.returncode != 0
        assert "refused" in refused.stderr and "'uips' is not publishing" in refused.stderr, \
            refused.stderr
        assert "mocap" in refused.stderr  # it lists the live sources
        assert refused.stdout == ""
        got = _cli(zenoh_endpoint, "source", "get", FOLLOWER)
        assert got.returncode == 0 and got.stdout.strip() == f"{FOLLOWER}\tmocap", got
        time.sleep(0.3)
        assert all(r.msg.source == "mocap"  # type: ignore[attr-defined]
                   for r in _window(tracks, time.time() - 0.3, time.time()))
        status = wait_for(
            lambda: (s := _latest_status(statuses, "tracker")) is not None
            and s.counters.get("source.switch_refused", 0) >= 1 and s,
            3.0, "a tracker status counting the refusal",
        )
        assert status.counters.get("source.switch_ok", 0) == 1, status.counters
        took = [_stop(trk), _stop(loc_mocap), _stop(loc_gps)]
    for sub in (sub_t, sub_m, sub_g, sub_s):
        sub.undeclare()  # type: ignore[attr-defined]

    # Steps between consecutive tracks, from the last gps-based track on. Each is bounded by
    # the target's motion (speed·dt), the new source's noise (3σ per axis, as a norm), the
    # switch offset's own motion (at most switch_max_rate_mps·dt, the smoothstep's peak rate)
    # and a margin MARGIN_M = 8 cm for what the estimate itself may add in one tick: the
    # velocity kept from the gps filter at the re-anchoring (~1 m/s error here) acts until
    # mocap corrects it, over ≤ ~0.05 s of prediction (≤ 5 cm), and on this loaded 2-core VM
    # a starved tracker or adapter sometimes predicts from a mocap sample 50-100 ms old with
    # the filter's velocity error (~0.3 m/s), measured up to 4.4 cm in a tick. Both are far
    # below what a switch without blending would show (the gps bias, ~1 m).
    # Make-before-break: gps keeps updating until the first mocap sample is applied, so the
    # tick of the switch may also apply one last gps sample. Only when this test saw a gps
    # sample arrive during that tick (±2 ms for the two receivers' clocks of arrival) does
    # that one step get the largest step the gps track made by itself before the switch on top.
    MARGIN_M = 0.08
    everything = tracks.snapshot()
    i_last_gps = max(i for i, r in enumerate(everything) if r.msg.source == "gps")  # type: ignore[attr-defined]
    # up to the end of the settled window: the later CLI calls load the CPU and are not part
    # of the switch
    seg = [r for r in everything[i_last_gps:] if r.recv_s <= t_settled + 0.5]
    st = np.array([r.msg.stamp for r in seg])  # type: ignore[attr-defined]
    p = np.array([r.msg.position_ned_m for r in seg])  # type: ignore[attr-defined]
    dt = np.diff(st)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    noise_m = 3.0 * float(np.linalg.norm(mocap.noise_std_ned_m))
    bound = SPEED_MPS * dt + noise_m + kcfg.switch_max_rate_mps * dt + MARGIN_M
    pre = np.array([r.msg.position_ned_m for r in before])  # type: ignore[attr-defined]
    pre_steps = np.linalg.norm(np.diff(pre, axis=0), axis=1)
    gps_in_switch_tick = any(st[0] - 0.002 <= r.recv_s <= st[1] + 0.002
                             for r in gps_poses.snapshot())
    if gps_in_switch_tick:
        bound[0] += float(pre_steps.max())
    worst = int(np.argmax(step - bound))
    report("switch gps->mocap", err_before_mean_m=float(err_before.mean()),
           err_after_mean_m=float(err_after.mean()), err_after_max_m=float(err_after.max()),
           blend_s=blend_s, transition_step_m=float(step[0]), max_step_after_m=float(step.max()),
           worst_step_minus_bound_m=float(step[worst] - bound[worst]),
           max_excess_m=float((step - SPEED_MPS * dt).max()),
           max_gps_step_before_m=float(pre_steps.max()), gps_in_switch_tick=gps_in_switch_tick,
           sigterm_s=took)
    assert np.all(step <= bound), (worst, step[worst], bound[worst], dt[worst])
    # The error drops to the mocap track's (test 2 bound) and well below the gps track's.
    # (less the prediction allowance of a track aged by a truth stall, as test 2)
    after_f = track_figures(after, truth.path, np.zeros(3), fresh_age_s=fresh_track_age_s(mocap),
                            truth_gaps=stalled_truth_gaps(truth.stamps))
    assert after_f.pos_max_beyond_allowance_m < TRACK_BOUNDS["mocap"].pos_max_m
    assert err_after.mean() < 0.2 * err_before.mean()


# ---- 4. bad payloads on pose/* ----------------------------------------------------------------


def _pose_data(path: RoundedSquare, **changes: object) -> dict[str, object]:
    now = time.time() - 0.005
    p, _ = path.state(now)
    cov = default_config("mocap").stated_covariance_ned_m2().reshape(9)
    data: dict[str, object] = {
        "stamp": now, "seq": 0, "vehicle": TARGET, "source": "mocap",
        "position_ned_m": [float(x) for x in p], "covariance_ned_m2": [float(x) for x in cov],
        "velocity_ned_mps": None, "sent_at": now,
    }
    data.update(changes)
    return data


def _envelope(schema: str, data: dict[str, object]) -> bytes:
    return msgpack.packb({"schema": schema, "data": data}, use_bin_type=True)


def test_that_bad_pose_payloads_are_rejected_and_counted_without_disturbing_the_tracker(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session, truth: TruthPublisher,
) -> None:
    pose_enc = encoding_for(PoseEstimate)
    pose_id = PoseEstimate.schema_id()
    junk = b"\xc1" + random.Random(7).randbytes(63)  # 0xc1 is never valid msgpack
    far_m = np.array([1000.0, 0.0, 0.0])

    def outlier() -> bytes:
        p = np.array(_pose_data(truth.path)["position_ned_m"]) + far_m
        return _envelope(pose_id, _pose_data(truth.path, position_ned_m=[float(x) for x in p]))

    def indefinite() -> bytes:
        # symmetric, non-negative diagonal (passes the schema) but not a covariance: eigenvalue
        # -1 m² along (1, -1, 0); 5 m off in that direction its Mahalanobis distance is < 0
        p = np.array(_pose_data(truth.path)["position_ned_m"]) + np.array([5.0, -5.0, 0.0])
        cov = [1e-6, 1.0, 0.0, 1.0, 1e-6, 0.0, 0.0, 0.0, 1e-6]
        return _envelope(pose_id, _pose_data(truth.path, position_ned_m=[float(x) for x in p],
                                             covariance_ned_m2=cov))

    def follower_pose() -> bytes:  # a pose of another vehicle on the target's key
        return _envelope(pose_id, _pose_data(truth.path, vehicle=FOLLOWER,
                                             position_ned_m=list(FOLLOWER_POS_NED_M)))

    # (name, payload factory, encoding, the counter it must be counted under, fails decoding)
    bad: list[tuple[str, object, str | None, str, bool]] = [
        ("random bytes", lambda: junk, pose_enc, "rejected.not_msgpack", True),
        ("random bytes, no encoding", lambda: junk, None, "rejected.wrong_schema", True),
        ("VehicleState on pose", lambda: encode(VehicleState(
            stamp=time.time(), vehicle=TARGET, source=StateSource.SIM,
            position_ned_m=(0.0, 0.0, 0.0), velocity_ned_mps=(0.0, 0.0, 0.0))),
         encoding_for(VehicleState), "rejected.wrong_schema", True),
        ("VehicleState schema id, pose encoding",
         lambda: _envelope(VehicleState.schema_id(), _pose_data(truth.path)), pose_enc,
         "rejected.wrong_schema", True),
        ("NaN position", lambda: _envelope(pose_id, _pose_data(
            truth.path, position_ned_m=[math.nan, 0.0, 0.0])), pose_enc, "rejected.invalid", True),
        ("8-element covariance", lambda: _envelope(pose_id, _pose_data(
            truth.path, covariance_ned_m2=[1e-6] * 8)), pose_enc, "rejected.invalid", True),
        # these decode; the tracker rejects them
        ("outlier 1 km away", outlier, pose_enc, "update.rejected", False),  # the Kalman gate
        ("indefinite covariance", indefinite, pose_enc, "rejected.covariance", False),
        ("another vehicle's pose", follower_pose, pose_enc, "rejected.vehicle", False),
    ]
    repeats = 3  # of each; outliers 3 < reset_after_rejections, each followed by good samples
    assert repeats < TrackerConfig().reset_after_rejections
    expected: dict[str, int] = {}
    for _name, _make, _enc, counter, _decode_fails in bad:
        expected[counter] = expected.get(counter, 0) + repeats
    n_undecodable = repeats * sum(1 for *_, decode_fails in bad if decode_fails)

    tracks, sub_t = _subscribe(zsession, KEYS.track(FOLLOWER, TARGET), TrackState)
    statuses, sub_s = _subscribe(zsession, KEYS.status(FOLLOWER, "tracker"), ServiceStatus)
    evil = {k: zsession.declare_publisher(KEYS.pose(TARGET, k)) for k in ("mocap", "evil")}
    with _localisation(tmp_path, zenoh_endpoint, "mocap") as loc, \
            _tracker(tmp_path, zenoh_endpoint, "mocap") as trk:
        _wait_running(tracks.snapshot, [loc, trk], "a TrackState")
        time.sleep(TRACK_SETTLE_S)
        n_status = len(statuses.snapshot())
        base = wait_for(lambda: len(statuses.snapshot()) > n_status
                        and _latest_status(statuses, "tracker"), 3.0, "a tracker status")
        t_from = time.time()
        for i in range(repeats):
            for _name, make, enc, _counter, decode_fails in bad:
                # alternate the key of what fails decoding: pose/mocap (the active source) and
                # pose/evil (another source, also subscribed)
                key = "evil" if (i % 2 == 1 and decode_fails) else "mocap"
                payload = make()  # type: ignore[operator]
                if enc is None:
                    evil[key].put(payload)
                else:
                    evil[key].put(payload, encoding=enc)
                time.sleep(0.05)  # ~6 good mocap samples between two bad ones
        t_to = time.time() + 0.5
        time.sleep(0.5)

        def delta(s: ServiceStatus, name: str) -> int:
            return s.counters.get(name, 0) - base.counters.get(name, 0)

        def counted() -> ServiceStatus | None:  # a status made after the last bad payload
            s = _latest_status(statuses, "tracker")
            return s if s is not None and s.stamp > t_to else None

        final = wait_for(counted, 3.0, "a tracker status after the bad payloads")
        alive_after = trk.proc.poll() is None
        log = trk.log_text()
        took = [_stop(trk), _stop(loc)]
    for pub in evil.values():
        pub.undeclare()
    sub_t.undeclare()  # type: ignore[attr-defined]
    sub_s.undeclare()  # type: ignore[attr-defined]

    window = _window(tracks, t_from, t_to)
    f = track_figures(window, truth.path, np.zeros(3),
                      fresh_age_s=fresh_track_age_s(default_config("mocap")),
                      truth_gaps=stalled_truth_gaps(truth.stamps))
    counters = {k: delta(final, k) for k in sorted(final.counters)
                if k.startswith(("rejected.", "rx.PoseEstimate", "update."))}
    report("bad payloads", counters=counters, tracks=f.n, rate_hz=f.rate_hz,
           pos_max_m=f.pos_max_m, max_step_m=f.max_step_m,
           beyond_allowance_m=(f.pos_max_beyond_allowance_m, f.max_step_beyond_allowance_m),
           sigterm_s=took)
    assert alive_after
    assert final.state is ServiceState.OK
    # every bad payload counted once, under its reason; the decoded ones were not used
    assert delta(final, "rx.PoseEstimate.rejected") == n_undecodable
    for counter, n in expected.items():
        assert delta(final, counter) == n, (counter, counters)
    # none reset the filter (a good sample came between two gate rejections)
    assert delta(final, "update.reset") == 0
    # every decoded pose went through the filter, except the ones rejected before it; rx.*.ok
    # counts on arrival, update.* when the tracker next drains (at once, or by the 50 Hz
    # deadline), so each of the two statuses (base and final) may hold a few mocap samples
    # received, not drained: ≤ 3 at 120 Hz on time, up to ~8 when the tracker's main thread lags
    # ~65 ms on a loaded machine. A pose lost between arrival and the filter would show as
    # many more over the ~250 of the window.
    outcomes = {k: n for k, n in counters.items() if k.startswith("update.") and n}
    assert set(outcomes) <= {"update.accepted", "update.rejected"}, outcomes
    undrained = (delta(final, "rx.PoseEstimate.ok") - sum(outcomes.values())
                 - expected["rejected.covariance"] - expected["rejected.vehicle"])
    assert -8 <= undrained <= 8, counters
    assert "rejected payload" in log  # logged (rate-limited) too
    # The tracker kept publishing (a track per fused mocap sample, the 50 Hz deadline between
    # them; 5 %: a missed deadline on a loaded machine), and its estimate stayed within the
    # mocap bounds of test 2 throughout: no jump.
    assert 0.95 * 50.0 <= f.rate_hz <= 1.05 * (50.0 + default_config("mocap").rate_hz)
    assert f.pos_max_beyond_allowance_m <= TRACK_BOUNDS["mocap"].pos_max_m
    assert f.max_step_beyond_allowance_m <= TRACK_BOUNDS["mocap"].pos_max_m


# ---- safefollow source without a tracker, and with bad names ----------------------------------


def test_that_safefollow_source_fails_clearly_without_a_tracker_or_with_a_bad_name(
    zenoh_endpoint: str,
) -> None:
    alone = _cli(zenoh_endpoint, "source", "get", FOLLOWER, "--timeout", "1")
    assert alone.returncode == 1
    assert "no tracker answered" in alone.stderr and alone.stdout == ""
    for args in (("set", FOLLOWER, "bad name"), ("get", "bad name"), ("get", "config")):
        bad = _cli(zenoh_endpoint, "source", *args, "--timeout", "1")
        assert bad.returncode == 2, (args, bad.stderr)  # a usage error: one line, no traceback
        assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        assert "Traceback" not in bad.stderr
