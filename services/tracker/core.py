"""The tracker's pure core: gates, source switch, Kalman fusion, track and nominal command.

One signature, as every core: state + inputs + time -> outputs. :meth:`TrackerCore.ingest`
takes one pose sample at ``now_unix_s`` and says what became of it; :meth:`TrackerCore.output`
predicts the track to ``now_unix_s`` and, given a fresh follower state, the nominal command.
No clock, no I/O: the zenoh shell (``service.py``) and the lock-step evaluator
(``services/lockstep``) drive the same object, so both run the same gates.

Not thread-safe: the shell serialises calls (its callbacks run on zenoh's threads).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas import PoseEstimate, SourceSelection, TrackState, VehicleState, VelocityCommand
from schemas.keys import check_chunk
from schemas.models import as_vec3
from services.runtime import RuntimeSettings
from services.runtime.service import MAX_FUTURE_STAMP_S  # the one bound for every mailbox
from services.tracker.kalman import VehicleTracker
from services.tracker.kalman_model import (
    TrackerConfig,
    TrackEstimate,
    UpdateOutcome,
    covariance_is_psd,
)
from services.tracker.nominal import NominalConfig, nominal_command

_log = logging.getLogger(__name__)

# Older than this is no measurement of *now* (the Kalman history is 2 s anyway).
MAX_PAST_STAMP_S = 10.0


class TrackerTrigger(StrEnum):
    """What makes the tracker publish ``track`` and ``cmd/desired``."""

    MEASUREMENT = "measurement"  # each fused sample at once; ``rate_hz`` is only a deadline
    CLOCK = "clock"  # a fixed-rate loop (the design before issue 15; the e2e bench's floor)


class PoseVerdict(StrEnum):
    """What :meth:`TrackerCore.ingest` did with a sample (the shell counts each by name)."""

    REJECTED_VEHICLE = "rejected.vehicle"  # misrouted: never fuse another vehicle
    REJECTED_COVARIANCE = "rejected.covariance"  # not PSD, or a bias not within it
    REJECTED_FUTURE_STAMP = "rejected.future_stamp"  # a clock is wrong or the stamp is garbage
    REJECTED_OLD_STAMP = "rejected.old_stamp"  # far older than any latency: garbage or replay
    UPDATE_ERROR = "update.error"  # the Kalman update raised: the sample is dropped
    INITIALISED = "update.initialised"
    ACCEPTED = "update.accepted"
    SWITCHED = "update.switched"
    REJECTED = "update.rejected"  # outside the Kalman gate
    RESET = "update.reset"
    IGNORED_SOURCE = "update.ignored_source"
    TOO_OLD = "update.too_old"  # older than the Kalman history
    DUPLICATE = "update.duplicate"
    INVALID = "update.invalid"


_BY_OUTCOME = {o: PoseVerdict(f"update.{o.value}") for o in UpdateOutcome}
# What a sample did that changes the estimate, so is worth publishing at once.
FUSED = frozenset(
    {PoseVerdict.INITIALISED, PoseVerdict.ACCEPTED, PoseVerdict.SWITCHED, PoseVerdict.RESET}
)


class TrackerServiceConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    follower: str = "follower"
    target: str = "target"
    source: str = Field("gps", description="localisation source used at start")
    rate_hz: float = Field(
        50.0,
        ge=1.0,
        le=1000.0,
        description="deadline: without a new sample a predicted track goes out this often "
        "(with trigger=clock: the loop rate)",
    )
    trigger: TrackerTrigger = TrackerTrigger.MEASUREMENT
    source_live_s: float = Field(1.0, gt=0.0, description="a source is live if heard this recently")
    state_deadline_s: float = Field(
        0.3, gt=0.0, description="oldest follower state for cmd/desired"
    )
    kalman: TrackerConfig = TrackerConfig()
    nominal: NominalConfig = NominalConfig()
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("follower", "target", "source")
    @classmethod
    def _name(cls, value: str) -> str:
        return check_chunk(value, "name")


def track_message(cfg: TrackerServiceConfig, est: TrackEstimate, seq: int) -> TrackState:
    cov = np.asarray(est.covariance, float)
    cov = 0.5 * (cov + cov.T)  # exact symmetry for the schema's check
    return TrackState(
        stamp=est.stamp_s,
        seq=seq,
        follower=cfg.follower,
        target=cfg.target,
        source=est.source,
        position_ned_m=as_vec3(est.position_ned_m),
        velocity_ned_mps=as_vec3(est.velocity_ned_mps),
        covariance=tuple(float(x) for x in cov.reshape(36)),
        newest_measurement_stamp=est.newest_measurement_stamp_s,
        measurement_age_s=max(0.0, est.age_s),
        oldest_input_stamp=est.newest_measurement_stamp_s,
    )


@dataclass(frozen=True)
class TrackerOutput:
    """One output step: the track (None before the first sample or after a divergence), the
    nominal command (None without a fresh follower state or a valid law), and what happened
    (counter names the shell counts)."""

    track: TrackState | None
    desired: VelocityCommand | None
    events: tuple[str, ...] = ()
    age_s: float | None = None


class TrackerCore:
    """Gates + source switch + Kalman fusion + nominal law, on explicit time."""

    def __init__(self, cfg: TrackerServiceConfig, now_unix_s: float) -> None:
        self.cfg = cfg
        self._kalman_cfg = cfg.kalman.model_copy(update={"initial_source": cfg.source})
        self.kalman = VehicleTracker(self._kalman_cfg, vehicle=cfg.target)
        self.active_source = cfg.source
        self._heard_unix: dict[str, float] = {}
        self.last_change_stamp = now_unix_s
        self.requested_by = "config"
        self._seq = 0

    # -- inputs -----------------------------------------------------------------------------
    def ingest(self, pose: PoseEstimate, now_unix_s: float) -> PoseVerdict:
        """Gate one sample and fuse it if it passes."""
        if pose.vehicle != self.cfg.target:
            return PoseVerdict.REJECTED_VEHICLE
        cov = np.asarray(pose.covariance_ned_m2).reshape(3, 3)
        if not covariance_is_psd(cov):  # the schema checks symmetry and diagonal only
            return PoseVerdict.REJECTED_COVARIANCE
        bias = pose.bias_covariance_ned_m2
        bias_cov = None if bias is None else np.asarray(bias).reshape(3, 3)
        if bias_cov is not None and not (
            covariance_is_psd(bias_cov) and covariance_is_psd(cov - bias_cov)
        ):  # a bias is a part of the stated accuracy, never more than all of it
            return PoseVerdict.REJECTED_COVARIANCE
        skew_s = pose.stamp - now_unix_s
        if skew_s > MAX_FUTURE_STAMP_S:
            return PoseVerdict.REJECTED_FUTURE_STAMP
        if -skew_s > MAX_PAST_STAMP_S:
            return PoseVerdict.REJECTED_OLD_STAMP
        self._heard_unix[pose.source] = now_unix_s
        try:
            outcome = self.kalman.update(
                pose.stamp, np.asarray(pose.position_ned_m), cov, pose.source,
                bias_covariance_ned_m2=bias_cov,
            )
        except Exception:  # one sample must never end the tracker
            _log.exception("tracker update failed on a %s sample", pose.source)
            return PoseVerdict.UPDATE_ERROR
        return _BY_OUTCOME[outcome]

    def live_sources(self, now_unix_s: float) -> list[str]:
        live_s = self.cfg.source_live_s
        return sorted(s for s, t in self._heard_unix.items() if now_unix_s - t <= live_s)

    def request_source(
        self, source: str, requested_by: str, now_unix_s: float
    ) -> tuple[bool, str]:
        """Switch to ``source`` if it is live; the reason either way."""
        if source == self.active_source:
            return True, f"already using {source}"
        live = self.live_sources(now_unix_s)
        if source not in live:
            return False, (
                f"refused: source {source!r} is not publishing (live: {', '.join(live) or 'none'})"
            )
        self.kalman.switch_source(source, now_unix_s)
        self.active_source = source
        self.last_change_stamp = now_unix_s
        self.requested_by = requested_by
        return True, f"switched to {source}"

    def selection(self) -> SourceSelection:
        return SourceSelection(
            stamp=self.last_change_stamp,
            follower=self.cfg.follower,
            source=self.active_source,
            requested_by=self.requested_by[:128],
        )

    # -- outputs ----------------------------------------------------------------------------
    def output(self, now_unix_s: float, follower: VehicleState | None) -> TrackerOutput:
        """The track predicted to ``now_unix_s`` and the nominal command from it."""
        self._seq += 1
        est = self.kalman.predict_to(now_unix_s)
        if est is None:
            return TrackerOutput(None, None)
        try:
            track = track_message(self.cfg, est, self._seq)
        except ValueError:  # the estimate diverged: never publish it; start over
            self.kalman = VehicleTracker(self._kalman_cfg, vehicle=self.cfg.target)
            self.kalman.switch_source(self.active_source, now_unix_s)
            return TrackerOutput(None, None, ("track.invalid",))
        if follower is None or now_unix_s - follower.stamp > self.cfg.state_deadline_s:
            return TrackerOutput(track, None, age_s=est.age_s)  # no fresh follower state
        nominal = nominal_command(
            self.cfg.nominal,
            np.asarray(follower.position_ned_m),
            np.asarray(follower.velocity_ned_mps),
            est.position_ned_m,
            est.velocity_ned_mps,
            est.covariance,
        )
        if not nominal.valid:
            return TrackerOutput(track, None, ("nominal.invalid",), est.age_s)
        desired = VelocityCommand(
            stamp=now_unix_s,
            seq=self._seq,
            follower=self.cfg.follower,
            velocity_ned_mps=as_vec3(nominal.velocity_ned_mps),
            law=self.cfg.nominal.law,
            input_stamp=min(track.oldest_input_stamp, follower.stamp),
        )
        return TrackerOutput(track, desired, age_s=est.age_s)
