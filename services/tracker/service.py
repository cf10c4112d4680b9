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

import zenoh

from schemas import NominalLaw, PayloadError, ServiceState, SourceSelection
from services.runtime import ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.tracker.core import (
    FUSED,
    TrackerCore,
    TrackerServiceConfig,
    TrackerTrigger,
)

__all__ = ["TrackerServiceConfig", "TrackerTrigger", "main"]


def main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow service tracker", "target tracker and nominal law")
    parser.add_argument("--follower")
    parser.add_argument("--target")
    parser.add_argument("--source", help="initial localisation source")
    parser.add_argument("--law", choices=tuple(NominalLaw), help="nominal following law")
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
    core = TrackerCore(cfg, time.time())
    lock = threading.Lock()  # the core is not thread-safe: zenoh callbacks share it

    with ServiceRuntime("tracker", cfg.runtime, scope=cfg.follower) as rt:
        topics = rt.topics  # typed: the model of each key comes from its topic
        poses = rt.inbox(topics.pose(cfg.target, "*"), maxlen=4096)
        follower_box = rt.mailbox(topics.telemetry(cfg.follower))
        track_pub = rt.publisher(topics.track(cfg.follower, cfg.target))
        desired_pub = rt.publisher(topics.desired_command(cfg.follower))
        selection = topics.source_selection(cfg.follower)

        def switch(sel: SourceSelection, how: str) -> tuple[bool, str]:
            with lock:
                ok, detail = core.request_source(sel.source, sel.requested_by or how, time.time())
            rt.log.info("source selection %s: %s", sel.source, detail)
            rt.count("source.switch_ok" if ok else "source.switch_refused")
            return ok, detail

        def on_selection(sel: SourceSelection, _key: str) -> None:
            if sel.follower != cfg.follower:
                return
            _, rt.detail = switch(sel, "put")

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload
            if payload is not None:
                try:
                    sel = selection.decode(payload.to_bytes())
                except PayloadError as exc:
                    query.reply_err(f"bad SourceSelection: {exc}".encode())
                    return
                ok, detail = switch(sel, "query")
                if not ok:
                    query.reply_err(detail.encode())
                    return
            with lock:
                current = core.selection()
            query.reply(selection.key, selection.encode(current), encoding=selection.encoding)

        rt.subscribe(selection, on_selection)
        rt.queryable(selection.key, on_query)
        rt.set_state(ServiceState.OK, f"source={cfg.source} law={cfg.nominal.law}")

        clock = rt.every(cfg.rate_hz) if cfg.trigger is TrackerTrigger.CLOCK else None
        period_s = 1.0 / cfg.rate_hz
        deadline_mono = time.monotonic()
        next_detail_mono = 0.0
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
                with lock:
                    verdict = core.ingest(pose, time.time())
                rt.count(verdict.value)
                fused = fused or verdict in FUSED
            now_mono = time.monotonic()
            if clock is None:
                late_s = now_mono - deadline_mono
                if not fused and late_s < 0.0:
                    continue  # woken by a sample that changed nothing: wait for the deadline
                if late_s > period_s:  # starved for whole periods (as rt.every counts them)
                    rt.count("ticks.missed", int(late_s // period_s))
                deadline_mono = now_mono + period_s
            with lock:
                out = core.output(time.time(), follower_box.get())
            for event in out.events:
                rt.count(event)
                if event == "track.invalid":
                    rt.log.error("track estimate invalid; the tracker was reset")
            if out.track is None:
                continue
            track_pub.put(out.track)
            if now_mono >= next_detail_mono and out.age_s is not None:
                next_detail_mono = now_mono + 1.0
                rt.set_gauges({"track.age_ms": int(out.age_s * 1000)})
                rt.detail = f"source={core.active_source} age={out.age_s * 1000:.0f}ms"
            if out.desired is not None:
                desired_pub.put(out.desired)
    return 0
