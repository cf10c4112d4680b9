"""Sensing models of the localisation sources: pure, seeded, time-injected.

A :class:`SensingModel` turns the true position of one vehicle into what a localisation source
would report about it, and when. Per sample it models, in this order:

1. **Sample clock** — the sensor measures on its own grid at ``rate_hz`` with a seeded phase
   (optionally with per-sample jitter); :meth:`SensingModel.next_sample_time_s` says when.
2. **Fix loss** (``outage_*``) — seeded periods in which the source gives no position at all
   (gps losing its fix). Continuous-time: exponential gaps between outages, exponential
   durations with a floor, plus optional scripted windows for scenarios and tests.
3. **Range limit** (``range_max_m``) — no position beyond a distance from an anchor (uips).
4. **Link loss** — a Gilbert–Elliott two-state channel (good/bad), so losses come in bursts
   like mocap occlusions. Mean sojourn times are given in seconds, so the burst statistics do
   not change with the rate.
5. **Error** — white Gaussian noise plus a first-order Gauss–Markov bias (a random walk pulled
   back to zero with time constant ``bias_tau_s``; for spans ≪ τ it behaves like a random walk
   with diffusion 2σ²/τ). The bias evolves with time, also while samples are lost.
6. **Latency** — ``latency_min_s`` + a gamma-distributed excess, so latency is never below the
   floor (never negative), its mean is exactly ``latency_mean_s`` and the tail is long like a
   real link's. By default the link is FIFO (``allow_reordering=False``): a sample is never
   delivered before one taken earlier, as on a serial or TCP link where a late packet holds up
   the next (head-of-line blocking; this can lengthen the mean latency a little when the jitter
   is comparable to the sample period). With ``allow_reordering=True`` each sample gets its own
   delay, so a later sample can overtake an earlier one (UDP over a radio link).

The :class:`Measurement` carries ``t_true_s`` (the stamp: when the position was true) and
``deliver_at_s`` (when the consumer gets it); a :class:`DelayLine` holds measurements until then.
Randomness comes from independent streams per process (clock, loss, noise, ...), derived from
``(seed, vehicle, source)``, so changing e.g. the loss model does not change the noise sequence.
The parameters and their per-source defaults are in :mod:`services.localisation.sensing_config`.
"""

from __future__ import annotations

import heapq
import logging
import math
import zlib
from collections import deque
from dataclasses import dataclass
from enum import IntFlag

import numpy as np

from services.localisation.sensing_config import (
    SOURCES,
    SensingConfig,
    SourceName,
    default_config,
)

# The config and its defaults live in sensing_config.py; importing them from here still works.
__all__ = [
    "SOURCES",
    "DelayLine",
    "DropReason",
    "Measurement",
    "Quality",
    "SensingConfig",
    "SensingModel",
    "SensingStats",
    "SourceName",
    "TruthBuffer",
    "default_config",
    "interpolate_position_ned_m",
]

log = logging.getLogger(__name__)


class Quality(IntFlag):
    """Flags on a delivered measurement."""

    NONE = 0
    DEGRADED_LINK = 1  # taken while the link was in its bad (burst) state
    REACQUIRED = 2  # first sample after a fix loss
    NEAR_RANGE_LIMIT = 4  # beyond 90 % of range_max_m


class DropReason(IntFlag):
    """Why :meth:`SensingModel.measure` returned None (see ``last_drop``)."""

    NONE = 0
    LINK = 1
    OUT_OF_RANGE = 2
    NO_FIX = 4


@dataclass(frozen=True, slots=True)
class Measurement:
    """One position sample as the consumer receives it.

    ``seq`` counts samples taken (lost ones included), so a gap in seq shows a loss.
    """

    source: str
    vehicle: str
    seq: int
    t_true_s: float  # the stamp: when the position was true
    deliver_at_s: float  # when the consumer receives it
    position_ned_m: np.ndarray  # (3,), read-only
    covariance_ned_m2: np.ndarray  # (3, 3), read-only: stated accuracy incl. bias
    bias_covariance_ned_m2: np.ndarray  # (3, 3), read-only: the bias part of it
    quality: Quality = Quality.NONE

    @property
    def latency_s(self) -> float:
        return self.deliver_at_s - self.t_true_s


@dataclass(slots=True)
class SensingStats:
    """Counters since construction."""

    samples: int = 0
    delivered: int = 0
    dropped_link: int = 0
    dropped_range: int = 0
    dropped_no_fix: int = 0


def _stream_seed(seed: int, vehicle: str, source: str) -> np.random.SeedSequence:
    # crc32 is stable across processes (unlike hash()), so runs repeat exactly.
    return np.random.SeedSequence(
        [seed & 0xFFFFFFFF, zlib.crc32(vehicle.encode()), zlib.crc32(source.encode())]
    )


class SensingModel:
    """One source observing one vehicle. Pure: time and truth are passed in.

    Typical use (lock-step)::

        t = model.next_sample_time_s()
        m = model.measure(t, truth_at(t))   # None when lost / out of range / no fix
        if m is not None:
            delay_line.push(m)
    """

    def __init__(
        self, config: SensingConfig, *, seed: int, vehicle: str, t0_s: float = 0.0
    ) -> None:
        self.config = config
        self.vehicle = vehicle
        self.t0_s = float(t0_s)
        self.stats = SensingStats()
        self.last_drop = DropReason.NONE
        streams = _stream_seed(seed, vehicle, config.source).spawn(6)
        self._rng_clock, self._rng_latency, self._rng_noise = (
            np.random.default_rng(s) for s in streams[:3]
        )
        self._rng_bias, self._rng_link, self._rng_outage = (
            np.random.default_rng(s) for s in streams[3:]
        )

        self._period_s = config.period_s
        self._noise_std = np.asarray(config.noise_std_ned_m, dtype=float)
        self._bias_std = np.asarray(config.bias_std_ned_m, dtype=float)
        self._anchor = np.asarray(config.range_anchor_ned_m, dtype=float)
        self._cov = config.stated_covariance_ned_m2()
        self._cov.setflags(write=False)
        self._bias_cov = config.bias_covariance_ned_m2()
        self._bias_cov.setflags(write=False)
        self._p_gb, self._p_bg = config.link_transition_probabilities()
        excess_mean = config.latency_mean_s - config.latency_min_s
        if config.latency_std_s > 0.0:
            # gamma(k, θ) with mean kθ = excess_mean and std √k θ = latency_std_s
            self._gamma_k = (excess_mean / config.latency_std_s) ** 2
            self._gamma_theta = config.latency_std_s**2 / excess_mean
        else:
            self._gamma_k = 0.0
            self._gamma_theta = 0.0

        # Sensor clock: a seeded phase inside the first period.
        self._k = 0
        self._phase_s = float(self._rng_clock.uniform(0.0, self._period_s))
        self._next_t_s = self._grid_time(0)
        self._last_t_s = -math.inf
        self._last_deliver_s = -math.inf
        self._seq = 0

        self._bias = self._rng_bias.standard_normal(3) * self._bias_std
        self._bias_t_s: float | None = None
        self._link_bad = False
        self._had_fix = True
        self._outage_start_s = math.inf
        self._outage_end_s = -math.inf
        if config.outage_mean_interval_s is not None:
            self._outage_start_s = self.t0_s + float(
                self._rng_outage.exponential(config.outage_mean_interval_s)
            )
            self._outage_end_s = self._outage_start_s + self._outage_duration()

    # -- clock -------------------------------------------------------------------------------
    def _grid_time(self, k: int) -> float:
        t = self.t0_s + self._phase_s + k * self._period_s
        if self.config.sample_jitter_std_s > 0.0:
            # clipped so the sample order never changes
            j = float(self._rng_clock.standard_normal()) * self.config.sample_jitter_std_s
            t += max(-0.45 * self._period_s, min(0.45 * self._period_s, j))
        return max(t, self.t0_s)  # the sensor does not sample before it starts

    def next_sample_time_s(self) -> float:
        """When the sensor takes its next sample (on the same clock as ``t_true_s``)."""
        return self._next_t_s

    @property
    def current_bias_ned_m(self) -> np.ndarray:
        """The bias at the last sample (diagnostics and tests only: a real source hides it)."""
        return self._bias.copy()

    # -- per-sample processes ----------------------------------------------------------------
    def _outage_duration(self) -> float:
        c = self.config
        return max(
            c.outage_min_duration_s, float(self._rng_outage.exponential(c.outage_mean_duration_s))
        )

    def _in_outage(self, t_s: float) -> bool:
        c = self.config
        rel_s = t_s - self.t0_s
        for start, end in c.outage_windows_s:
            if start <= rel_s < end:
                return True
        if c.outage_mean_interval_s is None:
            return False
        # Roll the random outage schedule forward past t (the schedule depends only on time).
        while t_s >= self._outage_end_s:
            self._outage_start_s = self._outage_end_s + float(
                self._rng_outage.exponential(c.outage_mean_interval_s)
            )
            self._outage_end_s = self._outage_start_s + self._outage_duration()
        return t_s >= self._outage_start_s

    def _advance_bias(self, t_s: float) -> None:
        if self._bias_t_s is not None:
            dt = t_s - self._bias_t_s
            phi = math.exp(-dt / self.config.bias_tau_s)
            # exact discretisation of the Gauss–Markov process over dt
            self._bias *= phi
            self._bias += self._rng_bias.standard_normal(3) * (
                self._bias_std * math.sqrt(max(0.0, 1.0 - phi * phi))
            )
        self._bias_t_s = t_s

    def _link_lost(self) -> bool:
        # Transition first, then lose with the state's probability (Gilbert–Elliott).
        u_state, u_loss = self._rng_link.random(2)
        if self._link_bad:
            if u_state < self._p_bg:
                self._link_bad = False
        elif u_state < self._p_gb:
            self._link_bad = True
        p = self.config.loss_bad if self._link_bad else self.config.loss_good
        return bool(u_loss < p)

    def _latency(self) -> float:
        c = self.config
        if self._gamma_k > 0.0:
            return c.latency_min_s + float(
                self._rng_latency.gamma(self._gamma_k, self._gamma_theta)
            )
        return c.latency_mean_s

    # -- the sample ----------------------------------------------------------------------------
    def skip_to(self, t_s: float) -> None:
        """Move the sample clock past ``t_s`` without measuring (no truth for those slots,
        e.g. before the vehicle exists). The skipped slots are not counted as samples."""
        while self._next_t_s <= t_s:
            self._k += 1
            self._next_t_s = self._grid_time(self._k)

    def measure(self, t_true_s: float, true_position_ned_m: np.ndarray) -> Measurement | None:
        """Sample the truth at ``t_true_s`` (normally ``next_sample_time_s()``).

        Sample times must increase. A call at any other time is taken as a sample at that
        time and the clock moves on to the next grid point after it. Returns None when the
        sample is lost, out of range or there is no fix (``last_drop`` says which).
        """
        t_s = float(t_true_s)
        if not t_s > self._last_t_s:
            raise ValueError(f"sample times must increase: {t_s} after {self._last_t_s}")
        p_true = np.asarray(true_position_ned_m, dtype=float)
        if p_true.shape != (3,) or not np.all(np.isfinite(p_true)):
            raise ValueError(f"true position must be a finite 3-vector, got {p_true!r}")
        self._last_t_s = t_s
        while self._next_t_s <= t_s:
            self._k += 1
            self._next_t_s = self._grid_time(self._k)

        seq = self._seq
        self._seq += 1
        self.stats.samples += 1
        self._advance_bias(t_s)
        link_lost = self._link_lost()  # the channel evolves every sample, lost or not

        quality = Quality.NONE
        if self._in_outage(t_s):
            self._had_fix = False
            return self._drop(DropReason.NO_FIX)
        if not self._had_fix:
            self._had_fix = True
            quality |= Quality.REACQUIRED
            if self.config.bias_reset_on_reacquire:
                self._bias = self._rng_bias.standard_normal(3) * self._bias_std
        if self.config.range_max_m is not None:
            rng_m = float(np.linalg.norm(p_true - self._anchor))
            if rng_m > self.config.range_max_m:
                return self._drop(DropReason.OUT_OF_RANGE)
            if rng_m > 0.9 * self.config.range_max_m:
                quality |= Quality.NEAR_RANGE_LIMIT
        if link_lost:
            return self._drop(DropReason.LINK)
        if self._link_bad:
            quality |= Quality.DEGRADED_LINK

        pos = p_true + self._bias + self._rng_noise.standard_normal(3) * self._noise_std
        pos.setflags(write=False)
        deliver_s = t_s + self._latency()
        if not self.config.allow_reordering:
            deliver_s = max(deliver_s, self._last_deliver_s)
        self._last_deliver_s = max(self._last_deliver_s, deliver_s)
        self.stats.delivered += 1
        self.last_drop = DropReason.NONE
        return Measurement(
            source=self.config.source,
            vehicle=self.vehicle,
            seq=seq,
            t_true_s=t_s,
            deliver_at_s=deliver_s,
            position_ned_m=pos,
            covariance_ned_m2=self._cov,
            bias_covariance_ned_m2=self._bias_cov,
            quality=quality,
        )

    def _drop(self, reason: DropReason) -> None:
        self.last_drop = reason
        if reason is DropReason.LINK:
            self.stats.dropped_link += 1
        elif reason is DropReason.OUT_OF_RANGE:
            self.stats.dropped_range += 1
        else:
            self.stats.dropped_no_fix += 1
        return None


class DelayLine:
    """Holds measurements until their delivery time.

    ``pop_due(now_s)`` returns every measurement with ``deliver_at_s <= now_s`` in delivery
    order (ties in push order).
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Measurement]] = []
        self._count = 0

    def push(self, m: Measurement) -> None:
        heapq.heappush(self._heap, (m.deliver_at_s, self._count, m))
        self._count += 1

    def pop_due(self, now_s: float) -> list[Measurement]:
        out: list[Measurement] = []
        heap = self._heap
        while heap and heap[0][0] <= now_s:
            out.append(heapq.heappop(heap)[2])
        return out

    def next_due_s(self) -> float | None:
        """Delivery time of the next measurement, None if empty (for event schedulers)."""
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)


def interpolate_position_ned_m(
    t_s: float,
    t0_s: float,
    p0_ned_m: np.ndarray,
    t1_s: float,
    p1_ned_m: np.ndarray,
    v0_ned_mps: np.ndarray | None = None,
    v1_ned_mps: np.ndarray | None = None,
) -> np.ndarray:
    """Truth position at ``t_s`` between two truth samples.

    Cubic Hermite when both velocities are given (exact for constant acceleration, and the
    truth stream carries velocity), else linear. ``t_s`` outside [t0, t1] extrapolates.
    """
    dt = t1_s - t0_s
    if dt <= 0.0:
        return np.array(p1_ned_m, dtype=float)
    s = (t_s - t0_s) / dt
    p0 = np.asarray(p0_ned_m, dtype=float)
    p1 = np.asarray(p1_ned_m, dtype=float)
    if v0_ned_mps is None or v1_ned_mps is None:
        return p0 + s * (p1 - p0)
    s2 = s * s
    s3 = s2 * s
    h00 = 2 * s3 - 3 * s2 + 1
    h10 = s3 - 2 * s2 + s
    h01 = -2 * s3 + 3 * s2
    h11 = s3 - s2
    return (
        h00 * p0
        + (h10 * dt) * np.asarray(v0_ned_mps, dtype=float)
        + h01 * p1
        + (h11 * dt) * np.asarray(v1_ned_mps, dtype=float)
    )


class TruthBuffer:
    """The last few truth samples of one vehicle, to read the truth at a sensor's sample time.

    ``at(t_s)`` interpolates between the samples around ``t_s``; after the newest sample it
    extrapolates with the newest velocity for at most ``max_extrapolation_s`` (else None), so a
    120 Hz sensor can run off a 100 Hz truth stream without waiting for the next sample.
    """

    def __init__(
        self, maxlen: int = 64, max_extrapolation_s: float = 0.0, max_gap_s: float = math.inf
    ) -> None:
        self._buf: deque[tuple[float, np.ndarray, np.ndarray | None]] = deque(maxlen=maxlen)
        self.max_extrapolation_s = max_extrapolation_s
        # No interpolation across a longer gap in the truth: it would invent the motion.
        self.max_gap_s = max_gap_s

    def push(
        self, t_s: float, position_ned_m: np.ndarray, velocity_ned_mps: np.ndarray | None = None
    ) -> None:
        if self._buf and t_s <= self._buf[-1][0]:
            log.debug("truth sample at %.6f not newer than %.6f: ignored", t_s, self._buf[-1][0])
            return
        p = np.asarray(position_ned_m, dtype=float)
        v = None if velocity_ned_mps is None else np.asarray(velocity_ned_mps, dtype=float)
        self._buf.append((t_s, p, v))

    @property
    def newest_s(self) -> float | None:
        return self._buf[-1][0] if self._buf else None

    def at(self, t_s: float) -> np.ndarray | None:
        buf = self._buf
        if not buf or t_s < buf[0][0]:
            return None
        t_new, p_new, v_new = buf[-1]
        if t_s >= t_new:
            dt = t_s - t_new
            if dt == 0.0 or v_new is None:
                return p_new.copy() if dt == 0.0 else None
            return p_new + dt * v_new if dt <= self.max_extrapolation_s else None
        # newest-first scan: sensors ask for times near the head
        for i in range(len(buf) - 1, 0, -1):
            t0, p0, v0 = buf[i - 1]
            if t0 <= t_s:
                t1, p1, v1 = buf[i]
                if t1 - t0 > self.max_gap_s:
                    return None
                return interpolate_position_ned_m(t_s, t0, p0, t1, p1, v0, v1)
        return buf[0][1].copy()
