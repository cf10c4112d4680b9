"""``safefollow service tracker``: where the target is *now*, and the nominal following command.

Takes every ``pose/<source>`` of the target (each at its own stamp: late and out-of-order
samples are handled by the Kalman core) and, as soon as one is fused, predicts to the present
and publishes ``track/<target>`` and, from the track and the follower's telemetry,
``cmd/desired``: the sample's latency is the hop plus this work, not a loop period. Without
new samples a predicted track still goes out every ``1/rate_hz`` (a deadline, not a clock).

Runtime source switching (``config/<follower>/localisation``, docs/architecture.md):

- a zenoh *put* of a :class:`SourceSelection` on the key requests a switch;
- a zenoh *query* on the key replies with the current selection; a query that carries a
  ``SourceSelection`` payload is a switch request that replies with the outcome (this is what
  ``safefollow source set`` uses, so it can print a refusal);
- a switch to a source that has published nothing for ``source_live_s`` is refused with a
  clear message. If the active source goes silent later the track ages and the safety filter
  brakes: hiding that is not the tracker's job.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from enum import StrEnum

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas import PayloadError, ServiceState, SourceSelection, TrackState, VelocityCommand
from schemas.keys import check_chunk
from schemas.models import as_vec3
from services.runtime import RuntimeSettings, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.service import MAX_FUTURE_STAMP_S  # the one bound for every mailbox
from services.tracker.kalman import TrackerConfig, TrackEstimate, UpdateOutcome, VehicleTracker
from services.tracker.nominal import NominalConfig, nominal_command

# Older than this is no measurement of *now* (the Kalman history is 2 s anyway).
MAX_PAST_STAMP_S = 10.0


class TrackerTrigger(StrEnum):
    """What makes the tracker publish ``track`` and ``cmd/desired``."""

    MEASUREMENT = "measurement"  # each fused sample at once; ``rate_hz`` is only a deadline
    CLOCK = "clock"  # a fixed-rate loop (the design before issue 15; the e2e bench's floor)


# What a sample did that changes the estimate, so is worth publishing at once.
FUSED_OUTCOMES = frozenset(
    {UpdateOutcome.INITIALISED, UpdateOutcome.ACCEPTED, UpdateOutcome.SWITCHED, UpdateOutcome.RESET}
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


def covariance_is_psd(cov: np.ndarray) -> bool:
    """A usable measurement covariance: no negative eigenvalue (beyond rounding).

    An indefinite one gives a negative Mahalanobis distance along its negative direction, so a
    far-off sample would pass the gate and pull the estimate the wrong way.
    """
    return bool(np.linalg.eigvalsh(cov)[0] >= -1e-9 * max(1.0, float(np.trace(cov))))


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


class SourceSwitch:
    """Which source is active, which are live, and the switch decisions (thread-safe)."""

    def __init__(
        self, tracker: VehicleTracker, initial: str, live_s: float, tracker_lock: threading.Lock
    ) -> None:
        self._tracker = tracker
        self._tracker_lock = tracker_lock
        self._lock = threading.Lock()
        self.active = initial
        self._heard_mono: dict[str, float] = {}
        self._live_s = live_s
        self.last_change_stamp = time.time()
        self.requested_by = "config"

    def rebind(self, tracker: VehicleTracker) -> None:
        self._tracker = tracker

    def heard(self, source: str) -> None:
        with self._lock:
            self._heard_mono[source] = time.monotonic()

    def live_sources(self) -> list[str]:
        now = time.monotonic()
        with self._lock:
            return sorted(s for s, t in self._heard_mono.items() if now - t <= self._live_s)

    def request(self, source: str, requested_by: str) -> tuple[bool, str]:
        live = self.live_sources()
        with self._lock:
            if source == self.active:
                return True, f"already using {source}"
            if source not in live:
                return False, (
                    f"refused: source {source!r} is not publishing "
                    f"(live: {', '.join(live) or 'none'})"
                )
            with self._tracker_lock:
                self._tracker.switch_source(source, time.time())
            self.active = source
            self.last_change_stamp = time.time()
            self.requested_by = requested_by
            return True, f"switched to {source}"

    def selection(self, follower: str) -> SourceSelection:
        with self._lock:
            return SourceSelection(
                stamp=self.last_change_stamp,
                follower=follower,
                source=self.active,
                requested_by=self.requested_by[:128],
            )


def main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow service tracker", "target tracker and nominal law")
    parser.add_argument("--follower")
    parser.add_argument("--target")
    parser.add_argument("--source", help="initial localisation source")
    parser.add_argument("--law", choices=["paper", "follow"], help="nominal following law")
    parser.add_argument("--rate", type=float, help="output rate (Hz)")
    args = parser.parse_args(list(argv))
    overrides = runtime_overrides(args)
    for attr in ("follower", "target", "source"):
        if getattr(args, attr):
            overrides[attr] = getattr(args, attr)
    if args.rate:
        overrides["rate_hz"] = args.rate
    if args.law:
        overrides["nominal"] = {"law": args.law}
    cfg = load_config(TrackerServiceConfig, args.config, section="tracker", overrides=overrides)
    kalman_cfg = cfg.kalman.model_copy(update={"initial_source": cfg.source})
    tracker = VehicleTracker(kalman_cfg, vehicle=cfg.target)
    lock = threading.Lock()  # the Kalman core is not thread-safe: callbacks only queue
    switch = SourceSwitch(tracker, cfg.source, cfg.source_live_s, lock)

    with ServiceRuntime("tracker", cfg.runtime, scope=cfg.follower) as rt:
        topics = rt.topics  # typed: the model of each key comes from its topic
        poses = rt.inbox(topics.pose(cfg.target, "*"), maxlen=4096)
        follower_box = rt.mailbox(topics.telemetry(cfg.follower))
        track_pub = rt.publisher(topics.track(cfg.follower, cfg.target))
        desired_pub = rt.publisher(topics.desired_command(cfg.follower))
        selection = topics.source_selection(cfg.follower)

        def on_selection(sel: SourceSelection, _key: str) -> None:
            if sel.follower != cfg.follower:
                return
            ok, detail = switch.request(sel.source, sel.requested_by or "put")
            rt.log.info("source selection %s: %s", sel.source, detail)
            rt.count("source.switch_ok" if ok else "source.switch_refused")
            rt.detail = detail

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            if payload is not None:
                try:
                    sel = selection.decode(payload.to_bytes())
                except PayloadError as exc:
                    query.reply_err(f"bad SourceSelection: {exc}".encode())
                    return
                ok, detail = switch.request(sel.source, sel.requested_by or "query")
                rt.count("source.switch_ok" if ok else "source.switch_refused")
                rt.log.info("source selection %s: %s", sel.source, detail)
                if not ok:
                    query.reply_err(detail.encode())
                    return
            current = switch.selection(cfg.follower)
            query.reply(selection.key, selection.encode(current), encoding=selection.encoding)

        rt.subscribe(selection, on_selection)
        rt.queryable(selection.key, on_query)
        rt.set_state(ServiceState.OK, f"source={cfg.source} law={cfg.nominal.law}")

        clock = rt.every(cfg.rate_hz) if cfg.trigger is TrackerTrigger.CLOCK else None
        period_s = 1.0 / cfg.rate_hz
        deadline_mono = time.monotonic()
        next_detail_mono = 0.0
        seq = 0
        while not rt.stopping:
            if clock is not None:
                if next(clock, None) is None:
                    break
            else:
                # A pose wakes the loop at once; the period is only a deadline: without new
                # samples a predicted track still goes out this often (and ages visibly).
                wait_s = deadline_mono - time.monotonic()
                if wait_s > 0.0:
                    poses.ready.wait(wait_s)
                if rt.stopping:
                    break
            fused = False
            for pose in poses.drain():
                if pose.vehicle != cfg.target:  # misrouted: never fuse another vehicle
                    rt.count("rejected.vehicle")
                    continue
                cov = np.asarray(pose.covariance_ned_m2).reshape(3, 3)
                if not covariance_is_psd(cov):  # the schema checks symmetry and diagonal only
                    rt.count("rejected.covariance")
                    continue
                skew_s = pose.stamp - time.time()
                if skew_s > MAX_FUTURE_STAMP_S:  # a clock is wrong or the stamp is garbage
                    rt.count("rejected.future_stamp")
                    continue
                if -skew_s > MAX_PAST_STAMP_S:  # far older than any latency: garbage or replay
                    rt.count("rejected.old_stamp")
                    continue
                switch.heard(pose.source)
                try:
                    with lock:
                        outcome = tracker.update(
                            pose.stamp, np.asarray(pose.position_ned_m), cov, pose.source
                        )
                except Exception as exc:  # one sample must never end the tracker
                    rt.count("update.error")
                    rt.log.error("tracker update failed on %s sample: %r", pose.source, exc)
                    continue
                rt.count(f"update.{outcome.name.lower()}")
                fused = fused or outcome in FUSED_OUTCOMES
            now_mono = time.monotonic()
            if clock is None:
                late_s = now_mono - deadline_mono
                if not fused and late_s < 0.0:
                    continue  # woken by a sample that changed nothing: wait for the deadline
                if late_s > period_s:  # starved for whole periods (as rt.every counts them)
                    rt.count("ticks.missed", int(late_s // period_s))
                deadline_mono = now_mono + period_s
            seq += 1
            now = time.time()
            with lock:
                est = tracker.predict_to(now)
            if est is None:
                continue
            try:
                track = track_message(cfg, est, seq)
            except ValueError as exc:  # the estimate diverged: never publish it; start over
                rt.count("track.invalid")
                rt.log.error("track estimate invalid (%s); resetting the tracker", str(exc)[:200])
                with lock:
                    tracker = VehicleTracker(kalman_cfg, vehicle=cfg.target)
                    tracker.switch_source(switch.active, now)
                    switch.rebind(tracker)
                continue
            track_pub.put(track)
            if now_mono >= next_detail_mono:
                next_detail_mono = now_mono + 1.0
                rt.set_gauges({"track.age_ms": int(est.age_s * 1000)})
                rt.detail = f"source={switch.active} age={est.age_s * 1000:.0f}ms"
            follower = follower_box.get()
            if follower is None or now - follower.stamp > cfg.state_deadline_s:
                continue  # no nominal command without a fresh follower state
            nominal = nominal_command(
                cfg.nominal,
                np.asarray(follower.position_ned_m),
                np.asarray(follower.velocity_ned_mps),
                est.position_ned_m,
                est.velocity_ned_mps,
            )
            if not nominal.valid:
                rt.count("nominal.invalid")
                continue
            desired_pub.put(
                VelocityCommand(
                    stamp=now,
                    seq=seq,
                    follower=cfg.follower,
                    velocity_ned_mps=as_vec3(nominal.velocity_ned_mps),
                    law=cfg.nominal.law,
                    input_stamp=min(track.oldest_input_stamp, follower.stamp),
                )
            )
    return 0
