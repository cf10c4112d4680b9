"""Constant-velocity Kalman filter per vehicle with latency handling and bumpless switching.

State ``x = [p_ned_m (3), v_ned_mps (3)]``; the motion model is white-noise acceleration with
power spectral density ``accel_psd_m2ps3`` per axis.

Why constant velocity, not constant acceleration: the sources measure position only, at 10–120
Hz with metre- to millimetre-level noise. Acceleration is the second derivative of that and is
poorly observable from it; a CA filter turns position noise into a noisy acceleration that it
then extrapolates quadratically over the latency and the query horizon, so its predictions are
worse than CV's for the erratic, bounded-acceleration targets here. CV with a process noise sized
from the target's acceleration bound follows manoeuvres well enough and keeps the predicted
covariance honest (it grows with the acceleration bound and the prediction horizon).

Time: every sample is applied at its own ``stamp`` (when the position was true), not when it
arrives. The filter keeps the last ``history_s`` of accepted samples with the posterior after
each (a checkpoint). A sample older than the newest one is inserted in stamp order and the filter
is re-run from the checkpoint before it, so the result equals in-order processing. Samples older
than the window are discarded and counted. ``predict_to(t)`` extrapolates to any query time
without changing the filter.

Bias: a sample may say which part of its covariance is a slowly varying bias (a GNSS fix's
error lasts minutes). The update averages only the white rest, ``R = covariance − bias``: the
filter then tracks the biased position the samples give, and the published position covariance
adds the bias back (``P + B``), since no number of samples sharing it averages it away. Stated
all-white instead, the covariance shrinks below the bias: over-confident (docs/robust-cbf.md).

Gating: an innovation whose squared Mahalanobis distance exceeds ``gate_chi2`` is rejected and
counted; after ``reset_after_rejections`` consecutive rejections the filter re-initialises its
position at the measurement (the estimate was wrong, not the samples), so it never locks out.

Bumpless source switching (``switch_source``): make-before-break. The old source keeps
updating until the first sample of the new source (stamped at or after the request) arrives.
At that sample the internal filter is re-anchored on the new source (position = measurement,
velocity kept), and the difference between the previous *output* and the new measurement is
kept as an output offset that decays to zero along a smoothstep over
``max(switch_blend_s, 1.5·|offset|/switch_max_rate_mps)``, so the output moves at most
``switch_max_rate_mps`` (beyond the target's own motion) and converges to the new source. While
it decays, the reported position covariance includes ``offset·offsetᵀ``. The reported velocity
is the filter's, without the offset's rate: the offset is a correction, not target motion.
Only the active source's samples update the filter; others are ignored and counted.

The config, the outcomes, the estimate and the prediction maths are in ``kalman_model.py``.
"""

from __future__ import annotations

import bisect
import logging
import math

import numpy as np

from services.tracker.kalman_model import (
    _I3,
    _I6,
    PositionSample,
    TrackerConfig,
    TrackerStats,
    TrackEstimate,
    UpdateOutcome,
    _Blend,
    _empty_state,
    _Entry,
    _inv3,
    _predict,
    _reanchor,
    _State,
    covariance_is_psd,
)

log = logging.getLogger(__name__)


class VehicleTracker:
    """The tracker of one vehicle. Feed samples with ``update``/``add``, read ``predict_to``."""

    def __init__(self, config: TrackerConfig | None = None, *, vehicle: str = "") -> None:
        self.config = config or TrackerConfig()
        self.vehicle = vehicle
        self.stats = TrackerStats()
        self._base = _empty_state()  # state before the first history entry
        self._cur = _empty_state()
        self._entries: list[_Entry] = []
        self._stamps: list[float] = []
        # (start stamp, source): which source is active from which stamp on
        self._segments: list[tuple[float, str]] = [(-math.inf, self.config.initial_source)]
        self._pending: tuple[str, float] | None = None
        self._blend: _Blend | None = None

    # -- source selection --------------------------------------------------------------------
    @property
    def active_source(self) -> str:
        return self._segments[-1][1]

    @property
    def pending_source(self) -> str | None:
        return None if self._pending is None else self._pending[0]

    def switch_source(self, new_source: str, t_s: float) -> None:
        """Start using ``new_source`` for samples stamped at or after ``t_s``.

        The old source stays in use until the first new-source sample arrives (make before
        break); the change is then blended so the output does not jump.
        """
        if new_source == self.active_source:
            self._pending = None
            return
        if not self._cur.initialised:
            self._segments = [(-math.inf, new_source)]
            self._pending = None
            return
        self._pending = (new_source, float(t_s))
        log.info("%s: switch to %s requested at %.3f", self.vehicle, new_source, t_s)

    def _source_at(self, stamp_s: float) -> str:
        for start_s, source in reversed(self._segments):
            if start_s <= stamp_s:
                return source
        return self._segments[0][1]

    # -- samples ---------------------------------------------------------------------------
    def add(self, m: PositionSample) -> UpdateOutcome:
        """``update`` from a sample object (e.g. a sensing ``Measurement``)."""
        return self.update(m.t_true_s, m.position_ned_m, m.covariance_ned_m2, m.source,
                           bias_covariance_ned_m2=getattr(m, "bias_covariance_ned_m2", None))

    def update(
        self,
        stamp_s: float,
        position_ned_m: np.ndarray,
        covariance_ned_m2: np.ndarray,
        source: str,
        *,
        bias_covariance_ned_m2: np.ndarray | None = None,
    ) -> UpdateOutcome:
        """Apply one position sample at its stamp (when it was true). Returns its outcome.

        ``bias_covariance_ned_m2``: the part of the covariance that is a slowly varying bias
        (INVALID unless within the covariance). The update averages only the white rest; the
        bias is added back to the output, since the next samples carry the same one."""
        outcome = self._update(
            float(stamp_s), position_ned_m, covariance_ned_m2, source, bias_covariance_ned_m2
        )
        self.stats.counts[outcome] += 1
        if outcome in (UpdateOutcome.REJECTED, UpdateOutcome.RESET):
            log.debug("%s: sample at %.3f from %s %s", self.vehicle, stamp_s, source, outcome.value)
        return outcome

    def _update(
        self, stamp_s: float, position: np.ndarray, cov: np.ndarray, source: str,
        bias_cov: np.ndarray | None,
    ) -> UpdateOutcome:
        z = np.array(position, dtype=float)
        R = np.array(cov, dtype=float)
        B = np.zeros((3, 3)) if bias_cov is None else np.array(bias_cov, dtype=float)
        # a sum is finite only if every element is (overflow counts as invalid too)
        if (
            z.shape != (3,) or R.shape != (3, 3) or B.shape != (3, 3)
            or not math.isfinite(stamp_s)
            or not math.isfinite(float(z.sum() + R.sum() + B.sum()))
            or R[0, 0] < 0.0 or R[1, 1] < 0.0 or R[2, 2] < 0.0
        ):  # fmt: skip
            return UpdateOutcome.INVALID
        R = 0.5 * (R + R.T)
        if bias_cov is not None:
            B = 0.5 * (B + B.T)
            # the bias is a part of the stated accuracy: PSD, and no larger than all of it
            if not (covariance_is_psd(B) and covariance_is_psd(R - B)):
                return UpdateOutcome.INVALID
            R = R - B
        floor = self.config.min_measurement_std_m**2
        for k in range(3):
            if R[k, k] < floor:
                R[k, k] = floor

        if self._cur.initialised and stamp_s < self._base.t_s:
            return UpdateOutcome.TOO_OLD
        i_lo = bisect.bisect_left(self._stamps, stamp_s)
        i = bisect.bisect_right(self._stamps, stamp_s)
        if any(self._entries[k].source == source for k in range(i_lo, i)):
            return UpdateOutcome.DUPLICATE

        switching = False
        pending = self._pending
        if pending is not None and source == pending[0] and stamp_s >= pending[1]:
            switching = True
        elif self._source_at(stamp_s) != source:
            return UpdateOutcome.IGNORED_SOURCE

        entry = _Entry(stamp_s, source, z, R, B, switch=switching)
        if switching:
            self._pending = None
            # Samples of the old source stamped after the switch no longer belong.
            keep = [k for k, e in enumerate(self._entries) if e.stamp_s <= stamp_s]
            if len(keep) != len(self._entries):
                self._entries = [self._entries[k] for k in keep]
                self._stamps = [self._stamps[k] for k in keep]
                i = len(self._entries)
            prior = self._state_before(i)
            self._segments.append((stamp_s, source))
            if not prior.initialised:  # nothing before it to blend from: plain start
                entry.switch = False
            else:
                out_prior = self._predict_output(prior, stamp_s, use_blend=True)[0]
                offset0 = out_prior - z
                dist_m = float(np.linalg.norm(offset0))
                duration = max(
                    self.config.switch_blend_s, 1.5 * dist_m / self.config.switch_max_rate_mps
                )
                self._blend = _Blend(stamp_s, offset0, duration)
                log.info(
                    "%s: switched to %s at %.3f, offset %.3f m over %.2f s",
                    self.vehicle, source, stamp_s, dist_m, duration,
                )  # fmt: skip

        self._entries.insert(i, entry)
        self._stamps.insert(i, stamp_s)
        if i < len(self._entries) - 1:
            self.stats.replays += 1
        outcome = self._replay_from(i)
        self._prune()
        return outcome

    def _state_before(self, i: int) -> _State:
        if i == 0:
            return self._base
        post = self._entries[i - 1].post
        assert post is not None
        return post

    def _replay_from(self, i: int) -> UpdateOutcome:
        """Re-run the filter from entry i on; returns the outcome of entry i."""
        st = self._state_before(i).copy()
        first = UpdateOutcome.ACCEPTED
        for k in range(i, len(self._entries)):
            e = self._entries[k]
            res = self._step(st, e)
            if k == i:
                first = res
            else:
                self.stats.replayed_steps += 1
            e.post = st.copy()
        self._cur = st
        return first

    def _prune(self) -> None:
        if not self._entries:
            return
        cutoff = self._stamps[-1] - self.config.history_s
        n = bisect.bisect_left(self._stamps, cutoff)
        if n == 0:
            return
        post = self._entries[n - 1].post
        assert post is not None
        self._base = post
        del self._entries[:n]
        del self._stamps[:n]
        # keep the segment in force at the base time and every later one
        j = 0
        while j + 1 < len(self._segments) and self._segments[j + 1][0] <= self._base.t_s:
            j += 1
        if j:
            del self._segments[:j]

    # -- filter math ---------------------------------------------------------------------------
    def _q(self, t_s: float) -> float:
        """Process noise while predicting to ``t_s``: the tuning of the source active then."""
        return self.config.accel_psd_for(self._source_at(t_s))

    def _predict_inplace(self, st: _State, t_s: float) -> None:
        dt = t_s - st.t_s
        if dt != 0.0:
            x, P = _predict(st.x, st.P, dt, self._q(t_s))
            st.x, st.P = x, P
        st.t_s = t_s

    def _step(self, st: _State, e: _Entry) -> UpdateOutcome:
        cfg = self.config
        if not st.initialised:
            st.x = np.concatenate([e.z, np.zeros(3)])
            st.P = np.zeros((6, 6))
            st.P[:3, :3] = e.R
            st.P[3:, 3:] = _I3 * cfg.init_velocity_std_mps**2
            st.B = e.B
            st.t_s = e.stamp_s
            st.newest_meas_s = e.stamp_s
            st.rejects = 0
            st.initialised = True
            return UpdateOutcome.INITIALISED
        self._predict_inplace(st, e.stamp_s)
        if e.switch:
            _reanchor(st, e, None)
            return UpdateOutcome.SWITCHED
        y = e.z - st.x[:3]
        S = st.P[:3, :3] + e.R
        S_inv = _inv3(S)
        d2 = float(y @ S_inv @ y)
        if d2 > cfg.gate_chi2:
            st.rejects += 1
            if st.rejects >= cfg.reset_after_rejections:
                _reanchor(st, e, cfg.init_velocity_std_mps**2)
                return UpdateOutcome.RESET
            return UpdateOutcome.REJECTED
        K = st.P[:, :3] @ S_inv
        st.x = st.x + K @ y
        IKH = _I6.copy()
        IKH[:, :3] -= K
        P = IKH @ st.P @ IKH.T + K @ e.R @ K.T  # Joseph form: stays PSD with mm-level R
        st.P = 0.5 * (P + P.T)
        st.B = e.B
        st.rejects = 0
        st.newest_meas_s = e.stamp_s
        return UpdateOutcome.ACCEPTED

    # -- output ----------------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        return self._cur.initialised

    def _predict_output(
        self, st: _State, t_s: float, *, use_blend: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        dt = t_s - st.t_s
        x, P = (
            _predict(st.x, st.P, dt, self._q(t_s)) if dt != 0.0 else (st.x.copy(), st.P.copy())
        )
        # The filter tracks the biased position the samples give; the truth is a bias away.
        P[:3, :3] += st.B
        offset = np.zeros(3)
        b = self._blend
        # the offset belongs to states on the new source, i.e. at or after the switch
        if use_blend and b is not None and st.t_s >= b.start_s:
            offset = b.offset_at(t_s)
            x[:3] += offset
            P[:3, :3] += np.outer(offset, offset)
        return x[:3], x[3:], P, offset

    def predict_to(self, t_s: float) -> TrackEstimate | None:
        """The estimate at ``t_s`` (any time), without changing the filter. None before data.

        For ``t_s`` before the newest sample it predicts from the checkpoint at or before
        ``t_s`` (filtered, not smoothed); before the whole window, from the oldest state kept.
        """
        if not self._cur.initialised:
            return None
        t_s = float(t_s)
        if t_s >= self._cur.t_s:
            st = self._cur
        else:
            k = bisect.bisect_right(self._stamps, t_s)
            if k > 0:
                post = self._entries[k - 1].post
                assert post is not None
                st = post
            else:
                st = self._base if self._base.initialised else self._cur_first()
        pos, vel, P, offset = self._predict_output(st, t_s, use_blend=True)
        return TrackEstimate(
            position_ned_m=pos,
            velocity_ned_mps=vel,
            covariance=P,
            stamp_s=t_s,
            newest_measurement_stamp_s=st.newest_meas_s,
            age_s=t_s - st.newest_meas_s,
            source=self._source_at(st.t_s),
            switch_offset_ned_m=offset,
        )

    def _cur_first(self) -> _State:
        post = self._entries[0].post
        assert post is not None
        return post
