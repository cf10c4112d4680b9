"""``safefollow service safety-filter``: the CBF-QP on every new track, the only source of
cmd/safe.

Thin shell around :class:`services.safety_filter.node.FilterNode`: mailboxes for the latest
track, follower telemetry, nominal command and the bridge's take-off climb (the nominal while
it is asked for), one warm solver object for the life of the process. Event-driven by default
(``filter.trigger = "track"``): a new track runs the filter at once, with the nominal the
tracker computed from it, and ``rate_hz`` is only the deadline (a command at least this often,
braking on stale inputs). ``trigger = "clock"`` is the fixed-rate loop.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas import (
    FilterStatus,
    ServiceState,
    StateSource,
    TrackState,
    VehicleState,
    VelocityCommand,
)
from schemas.keys import check_chunk
from services.runtime import RuntimeSettings, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.channels import Mailbox
from services.runtime.stats import LatencyStats
from services.safety_filter.command import safe_command
from services.safety_filter.config import (
    FilterConfig,
    FilterTrigger,
    add_safety_arguments,
    safety_overrides,
)
from services.safety_filter.node import FilterNode, choose_nominal


class SafetyFilterServiceConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    follower: str = "follower"
    target: str = "target"
    # Woken by a track, wait this long at most for the nominal the tracker computes from it
    # (it is published right after the track); without it the newest nominal is used.
    desired_wait_s: float = Field(0.002, ge=0.0, le=0.05, allow_inf_nan=False)
    filter: FilterConfig = FilterConfig()
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("follower", "target")
    @classmethod
    def _name(cls, value: str) -> str:
        return check_chunk(value, "vehicle")


def build_config(
    argv: Sequence[str], env: Mapping[str, str] | None = None
) -> SafetyFilterServiceConfig:
    """Defaults < config file < environment < command line (services/runtime/config.py)."""
    parser = service_parser("safefollow service safety-filter", "CBF-QP safety filter")
    parser.add_argument("--follower")
    parser.add_argument("--target")
    parser.add_argument("--rate", type=float, help="tick rate (Hz)")
    add_safety_arguments(parser)
    args = parser.parse_args(list(argv))
    overrides = runtime_overrides(args)
    for attr in ("follower", "target"):
        if getattr(args, attr):
            overrides[attr] = getattr(args, attr)
    filt = safety_overrides(args)
    if args.rate is not None:
        filt["rate_hz"] = args.rate
    if filt:
        overrides["filter"] = filt
    return load_config(
        SafetyFilterServiceConfig,
        args.config or None,
        section="safety_filter",
        env=env,
        overrides=overrides,
    )


def warm_up(config: FilterConfig, now_unix_s: float) -> None:
    """Run a throwaway filter on a closing target once, before the service is up: the first
    robust tick loads the compiled certificate and sets up piqp (0.8 s idle, seconds on a busy
    machine), and a flight must not wait for it with no command."""
    node = FilterNode(config)
    eye = tuple(0.01 * float(i == j) for i in range(6) for j in range(6))
    track = TrackState(stamp=now_unix_s, follower="follower", target="target", source="mocap",
                       position_ned_m=(5.0, 0.0, -10.0), velocity_ned_mps=(-2.0, 0.0, 0.0),
                       covariance=eye, newest_measurement_stamp=now_unix_s,
                       measurement_age_s=0.0, oldest_input_stamp=now_unix_s)
    state = VehicleState(stamp=now_unix_s, vehicle="follower", source=StateSource.AUTOPILOT,
                         position_ned_m=(0.0, 0.0, -10.0), velocity_ned_mps=(0.0, 0.0, 0.0))
    desired = VelocityCommand(stamp=now_unix_s, follower="follower",
                              velocity_ned_mps=(2.0, 0.0, 0.0), law="follow",
                              input_stamp=now_unix_s)
    for k in range(2):
        node.step(now_unix_s + 0.02 * k, track, state, desired)


def wait_for_nominal(
    track: TrackState | None, desired_box: Mailbox[VelocityCommand], wait_s: float
) -> None:
    """Wait up to ``wait_s`` for the nominal the tracker computes from ``track`` (same seq,
    published right after it), so that a track-triggered step does not use the previous one."""
    if track is None:
        return
    deadline_mono_s = time.monotonic() + wait_s
    while True:
        desired_box.changed.clear()  # cleared before the check: a put after it wakes the wait
        desired = desired_box.get()
        left_s = deadline_mono_s - time.monotonic()
        if (desired is not None and desired.seq >= track.seq) or left_s <= 0.0:
            return
        desired_box.changed.wait(left_s)


def main(argv: Sequence[str]) -> int:
    cfg = build_config(argv)
    warm_up(cfg.filter, time.time())
    node = FilterNode(cfg.filter)
    with ServiceRuntime("safety-filter", cfg.runtime, scope=cfg.follower) as rt:
        rt.raise_priority()
        topics = rt.topics  # typed: each mailbox holds, and the publisher takes, one model
        track_box = rt.mailbox(topics.track(cfg.follower, cfg.target))
        state_box = rt.mailbox(topics.telemetry(cfg.follower))
        desired_box = rt.mailbox(topics.desired_command(cfg.follower))
        # The bridge's take-off climb: filtered like the tracker's command while it is asked for.
        takeoff_box = rt.mailbox(topics.takeoff_request(cfg.follower), authenticated=True)
        # The autopilot's own limits, as the bridge read them back: the filter plans with them.
        params_box = rt.mailbox(topics.autopilot_params(cfg.follower))
        params_seen: Mapping[str, float] | None = None
        out = rt.publisher(topics.safe_command(cfg.follower), signed=True)
        solve_us = LatencyStats()
        # Every status says which parameters the filter is using (runs record these).
        rt.status_fields["filter_parameters"] = node.parameters()
        rt.set_state(ServiceState.OK, f"mode={cfg.filter.mode} d_min={cfg.filter.d_min_m}")
        track_triggered = cfg.filter.trigger is FilterTrigger.TRACK
        ticks = (
            rt.triggered(track_box.changed, cfg.filter.rate_hz)
            if track_triggered
            else rt.every(cfg.filter.rate_hz)
        )
        for seq, _tick in enumerate(ticks, start=1):
            if track_triggered:
                wait_for_nominal(track_box.get(), desired_box, cfg.desired_wait_s)
            now = time.time()
            params = params_box.get()
            # The bridge re-reads them every second: plan with (and log) new values only.
            if params is not None and params.values != params_seen:
                params_seen = params.values
                refused = node.follow_autopilot(params.values)
                rt.status_fields["filter_parameters"] = node.parameters()
                rt.log.info("limits from the autopilot: xy %.2f up %.2f down %.2f m/s%s",
                            node.config.v_xy_max_mps, node.config.v_z_up_max_mps,
                            node.config.v_z_dn_max_mps,
                            f"; kept configured: {refused}" if refused else "")
            try:
                nominal = choose_nominal(desired_box.get(), takeoff_box.get(), now,
                                         cfg.filter.desired_deadline_s)
                result = node.step(now, track_box.get(), state_box.get(), nominal)
            except Exception as exc:  # never an unfiltered command: brake and report
                rt.count("step_error")
                rt.log.error("filter step failed: %r; braking", exc)
                result = node.brake_output(now)
            out.put(safe_command(result, stamp=now, seq=seq, follower=cfg.follower,
                                 mode=cfg.filter.mode, valid_for_s=cfg.filter.valid_for_s))
            if result.target_out_of_bounds:
                rt.count("target_out_of_bounds")
            rt.count(f"status.{result.status.value}")
            if result.solve_time_us > 0:
                solve_us.add(result.solve_time_us * 1e-6)
            if result.status is FilterStatus.BRAKE_STALE_INPUT:
                rt.set_state(
                    ServiceState.DEGRADED, "braking: stale " + ",".join(result.stale_inputs)
                )
            else:
                rt.set_state(ServiceState.OK, f"mode={cfg.filter.mode}")
            if seq % 10 == 0:
                rt.status_fields["filter_parameters"] = node.parameters()
            if seq % 50 == 0:
                rt.set_gauges({f"qp_solve_{k}_us": v for k, v in solve_us.summary_us().items()})
    return 0
