"""``safefollow service localisation --source {gps,mocap,uips,mavlink}``: one process per source.

For the simulated sources it reads ``truth`` of every configured vehicle, samples it through
the source's sensing model (:mod:`services.localisation.sensing`: rate, latency with jitter,
noise plus bias, burst dropouts, range limit, fix loss) and publishes ``pose/<source>`` when
each sample is *delivered*, stamped with when the position was *true*. ``--source mavlink``
reads real MAVLink positions instead (:mod:`services.localisation.mavlink`).

Faults for tests and users (``--fault``-style knobs in config): a scripted dropout window and an
extra latency spike, both in seconds from start.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas import PoseEstimate, ServiceState, VehicleState
from schemas.keys import check_chunk
from schemas.models import as_vec3
from services.localisation.sensing import (
    SOURCES,
    DelayLine,
    Measurement,
    SensingConfig,
    SensingModel,
    TruthBuffer,
    default_config,
)
from services.runtime import RuntimeSettings, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.service import stamp_is_from_the_future

# Wake at least this often to deliver due samples: well under mocap's 5 ms latency.
MAX_SLEEP_S = 0.002
# Sample truth up to this far ahead of the newest truth sample (truth arrives at 100 Hz).
TRUTH_EXTRAPOLATION_S = 0.012
# Never interpolate truth across a gap longer than this (ten missed 100 Hz samples).
TRUTH_MAX_GAP_S = 0.1
# A sample slot this far behind now had no truth when it was due: skip it rather than catch
# up with a burst of samples of long ago when truth returns.
SAMPLE_BACKLOG_LIMIT_S = 0.5


class LocalisationConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    source: str = "gps"
    vehicles: tuple[str, ...] = ("target", "follower")
    seed: int = Field(0, ge=0)
    sensing: dict[str, object] = Field(
        default_factory=dict, description="overrides of the source's SensingConfig fields"
    )
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("source")
    @classmethod
    def _source(cls, value: str) -> str:
        if value not in SOURCES:
            raise ValueError(f"source {value!r} is not one of {', '.join(SOURCES)}")
        return value

    @field_validator("vehicles")
    @classmethod
    def _vehicles(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for v in value:
            check_chunk(v, "vehicle")
        return value

    def sensing_config(self) -> SensingConfig:
        base = default_config(self.source)  # type: ignore[arg-type]
        return SensingConfig.model_validate({**base.model_dump(), **self.sensing})


def to_pose(m: Measurement, sent_at: float) -> PoseEstimate:
    return PoseEstimate(
        stamp=m.t_true_s,
        seq=m.seq,
        vehicle=m.vehicle,
        source=m.source,
        position_ned_m=as_vec3(m.position_ned_m),
        covariance_ned_m2=tuple(float(x) for x in np.asarray(m.covariance_ned_m2).reshape(9)),
        bias_covariance_ned_m2=tuple(
            float(x) for x in np.asarray(m.bias_covariance_ned_m2).reshape(9)
        ),
        sent_at=sent_at,
    )


class Adapter:
    """Truth in, delayed noisy poses out; the zenoh callbacks only push into the buffers."""

    def __init__(self, cfg: LocalisationConfig, t0_unix_s: float) -> None:
        sensing = cfg.sensing_config()
        self.models = {
            v: SensingModel(sensing, seed=cfg.seed, vehicle=v, t0_s=t0_unix_s) for v in cfg.vehicles
        }
        self.truth = {
            v: TruthBuffer(
                maxlen=64, max_extrapolation_s=TRUTH_EXTRAPOLATION_S, max_gap_s=TRUTH_MAX_GAP_S
            )
            for v in cfg.vehicles
        }
        self.delay = DelayLine()
        self.lock = threading.Lock()
        self.future_stamps_refused = 0

    def on_truth(self, state: VehicleState, _key: str) -> None:
        buf = self.truth.get(state.vehicle)
        if buf is None:
            return
        if stamp_is_from_the_future(state.stamp):
            # The buffer keeps only newer samples: one garbage stamp from the future would
            # stop every later truth sample, and with it this source, for good.
            self.future_stamps_refused += 1
            return
        with self.lock:
            buf.push(
                state.stamp, np.asarray(state.position_ned_m), np.asarray(state.velocity_ned_mps)
            )

    def step(self, now_unix_s: float) -> tuple[list[Measurement], float]:
        """Take every sample that is due, return the deliveries due and the next event time."""
        next_event = now_unix_s + MAX_SLEEP_S
        with self.lock:
            for vehicle, model in self.models.items():
                if model.next_sample_time_s() < now_unix_s - SAMPLE_BACKLOG_LIMIT_S:
                    model.skip_to(now_unix_s - SAMPLE_BACKLOG_LIMIT_S)
                while model.next_sample_time_s() <= now_unix_s:
                    t_sample = model.next_sample_time_s()
                    position = self.truth[vehicle].at(t_sample)
                    if position is None:
                        # No truth for that instant (not started, or too old): skip the slot.
                        newest = self.truth[vehicle].newest_s
                        if newest is not None and t_sample > newest:
                            break  # truth has not caught up yet; try again shortly
                        model.skip_to(t_sample)
                        continue
                    m = model.measure(t_sample, position)
                    if m is not None:
                        self.delay.push(m)
                next_event = min(next_event, model.next_sample_time_s())
            due = self.delay.pop_due(now_unix_s)
            nd = self.delay.next_due_s()
        if nd is not None:
            next_event = min(next_event, nd)
        return due, next_event


def main(argv: Sequence[str]) -> int:
    args_list = list(argv)
    if "--source" in args_list and args_list[args_list.index("--source") + 1 :][:1] == ["mavlink"]:
        from services.localisation.mavlink.cli import main_mavlink

        return main_mavlink(args_list)
    parser = service_parser("safefollow service localisation", "one localisation source")
    parser.add_argument("--source", choices=[*SOURCES, "mavlink"])
    parser.add_argument("--seed", type=int)
    parser.add_argument("--vehicles", help="comma-separated vehicle names")
    args = parser.parse_args(args_list)
    overrides = runtime_overrides(args)
    if args.source:
        overrides["source"] = args.source
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.vehicles:
        overrides["vehicles"] = [v for v in args.vehicles.split(",") if v]
    cfg = load_config(LocalisationConfig, args.config, section="localisation", overrides=overrides)
    adapter = Adapter(cfg, time.time())
    name = f"localisation-{cfg.source}"
    with ServiceRuntime(name, cfg.runtime, scope="system") as rt:
        topics = rt.topics
        pubs = {v: rt.publisher(topics.pose(v, cfg.source)) for v in cfg.vehicles}
        for v in cfg.vehicles:
            rt.subscribe(topics.truth(v), adapter.on_truth)
        rt.set_state(ServiceState.OK, f"source={cfg.source} vehicles={','.join(cfg.vehicles)}")
        last_status = time.monotonic()
        while not rt.stopping:
            now = time.time()
            try:
                due, next_event = adapter.step(now)
                for m in due:
                    pubs[m.vehicle].put(to_pose(m, time.time()))
                    rt.count(f"published.{m.vehicle}")
            except Exception as exc:  # one bad sample must not end the source
                rt.count("step_error")
                rt.log.error("sensing step failed: %r", exc)
                due, next_event = [], now + MAX_SLEEP_S
            if time.monotonic() - last_status > 1.0:
                last_status = time.monotonic()
                for v, model in adapter.models.items():
                    stats = model.stats
                    rt.set_gauges({f"{v}.{k}": int(x) for k, x in asdict(stats).items()})
                rt.set_gauges({"rejected.future_stamp": adapter.future_stamps_refused})
            rt.wait(min(MAX_SLEEP_S, max(0.0, next_event - time.time())))
    return 0
