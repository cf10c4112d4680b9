"""``safefollow run`` and ``safefollow up``.

``run`` launches the stack from ``deploy/compose.yaml`` as local processes (its own zenoh router
and MAVLink ports, so runs do not collide), records every message under the prefix to MCAP,
waits while the bridge arms, takes off and follows and the target flies its trajectory, asks
the bridge to land, tears down, then computes ``metrics.json`` from the recording (truth, never
a service's claim) and writes the report (PNGs + HTML).

Every way a run ends — success, a failed bridge, a timeout, Ctrl-C/SIGTERM, an exception, a
dead bridge — goes through :class:`LandOnExit`: it asks the bridge to land (or, with the bridge
dead, sends MAV_CMD_NAV_LAND to the autopilot itself), waits for landed and disarmed within
``LAND_DEADLINE_S`` and records which :class:`LandingOutcome` it got in ``metrics.json``.

This module launches, flies and tears down; the command lines are in ``args.py``, what the run
watches in ``live.py``, the landing in ``landing.py``, the metrics and report in ``scoring.py``.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from schemas import BridgePhase
from schemas.keys import Keys
from services.run.args import (
    SOURCES,
    add_stack_arguments,
    build_parser,
    resolve_stack_arguments,
    stack_variables,
)
from services.run.faults import FaultContext, FaultScheduler, FaultSpec, FaultSpecError
from services.run.landing import LandingOutcome, LandOnExit, take_over_bridge
from services.run.launcher import DEFAULT_COMPOSE, Launcher, load_stack, stack_environment
from services.run.live import LiveView, _bridge_phase, _subscribe_view
from services.run.recorder import McapRecorder
from services.run.scoring import analyse
from services.runtime.args import _Parser
from services.runtime.auth import CommandSigner, load_key, write_key
from services.runtime.signals import SignalWatcher, stop_on_signals
from services.runtime.zenoh_config import build_zenoh_config, loopback_peer
from services.view.core import ViewConfig

# How long after the trajectory ends the follower keeps being scored (it settles behind it).
SETTLE_S = 2.0
# After the last fault ends, keep flying this long so recovery can be measured.
FAULT_RECOVERY_S = 6.0


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fly(args: argparse.Namespace, out_dir: Path) -> dict[str, Any]:
    """Launch, fly, record, tear down. Returns run facts for the metrics."""
    zenoh_port = free_port()
    bridge_port = free_port(socket.SOCK_DGRAM)
    sim_port = free_port(socket.SOCK_DGRAM)
    prefix = args.prefix
    env = {
        **stack_variables(args),
        "SOURCE": args.source,
        "SEED": str(args.seed),
        "LAW": args.law,
        "ZENOH_PORT": str(zenoh_port),
        "MAVLINK_PORT": str(bridge_port),
        "MAVLINK_SIM_PORT": str(sim_port),
        "PREFIX": prefix,
        "FILTER_RATE": str(args.filter_rate) if args.filter_rate is not None else "",
        "FILTER_TRIGGER": args.filter_trigger or "",
        "AUTOPILOT": args.autopilot or f"udpin:0.0.0.0:{bridge_port}",
        "FOLLOWER_AUTOPILOT": "external" if args.autopilot else "internal",
        "FOLLOWER_STATE": args.autopilot_state,
    }
    # A fresh command key per run, outside the repository: only the filter's commands steer.
    key_file = out_dir / "keys" / "command.key"
    if not key_file.exists():
        write_key(key_file)
    signer = CommandSigner(load_key(key_file))
    specs = load_stack(Path(args.compose), stack_environment(env))
    only = {
        "router",
        "sim",
        f"localisation-{args.source}",
        "tracker",
        "safety-filter",
        "mavlink-bridge",
        "view",  # only with COMPOSE_PROFILES=view (off by default): Foxglove while it flies
    }
    log_file = (out_dir / "services.log").open("w")
    sink = sys.stderr if args.verbose else log_file
    launcher = Launcher(
        specs,
        zenoh_endpoint=f"tcp/127.0.0.1:{zenoh_port}",
        prefix=prefix,
        log_sink=sink,
        log_dir=out_dir / "logs",
        only=only,
        extra_env={"SAFEFOLLOW__RUNTIME__COMMAND_KEY_FILE": str(key_file.resolve())},
    )
    keys = Keys(prefix)
    view = LiveView()
    facts: dict[str, Any] = {
        "ports": {"zenoh": zenoh_port, "mavlink_bridge": bridge_port, "mavlink_sim": sim_port}
    }
    stop = threading.Event()
    abort = threading.Event()  # a second signal: stop waiting for the landing too

    signals = SignalWatcher(lambda _sig: (abort if stop.is_set() else stop).set())
    signals.__enter__()
    # The run's own session (recorder, live view, faults) is a peer: it opens before the router
    # is up and waits for it; the services are the router's clients, so it reaches them there.
    try:
        session = zenoh.open(build_zenoh_config(loopback_peer(f"tcp/127.0.0.1:{zenoh_port}")))
    except BaseException:  # nothing started yet: give the signals and the log back
        signals.__exit__(None, None, None)
        log_file.close()
        raise
    recorder = None
    subs: list[Any] = []
    scheduler = FaultScheduler(FaultContext(session, keys, [], launcher.signal), [])
    t_start = time.monotonic()
    facts["start_unix"] = time.time()
    closed: list[bool] = []

    def close_faults() -> None:
        if not closed:
            closed.append(True)
            scheduler.close()
            facts["faults"] = scheduler.summary()

    landing = LandOnExit(
        session,
        keys,
        signer,
        view,
        "safefollow run",
        skip_if_ok=not args.land,
        autopilot_url=env["AUTOPILOT"],
        bridge_running=lambda: launcher.pid("mavlink-bridge") is not None,
        take_over=lambda: take_over_bridge(launcher),
        before=close_faults,
        abort=abort,
    )
    try:
        with landing:
            subs = _subscribe_view(session, keys, "follower", "target", view)
            launcher.start()
            recorder = McapRecorder(
                out_dir / "recording.mcap", session, keys.everything(),
                ViewConfig(prefix=prefix, d_min_m=args.filter.d_min_m),
            )
            services = [s.alive_name for s in launcher.specs if s.alive_name]
            scheduler = FaultScheduler(
                FaultContext(session, keys, services, launcher.signal), args.faults
            )
            deadline = t_start + args.timeout
            last_print = 0.0
            while not stop.is_set():
                now = time.monotonic()
                with view.lock:
                    finished_at = view.finished_unix
                    phase, mode, d, dmin = (
                        _bridge_phase(view),
                        view.target_mode,
                        view.distance(),
                        view.min_distance,
                    )
                if now - last_print >= 1.0 and not args.quiet:
                    last_print = now
                    dist = f"{d:5.2f} m" if d is not None else "  -   "
                    mins = f"{dmin:5.2f} m" if np.isfinite(dmin) else "  -  "
                    with view.lock:
                        why = view.bridge_detail[:70]
                    waiting = phase in (BridgePhase.PRESTREAM, BridgePhase.ARMING,
                                        BridgePhase.TAKEOFF)
                    extra = f" {why}" if waiting else ""
                    print(
                        f"\r[{now - t_start:5.1f} s] bridge={phase or '?':<10} target={mode:<9} "
                        f"distance={dist} min={mins}{extra}\x1b[K",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )
                with view.lock:
                    flying_since = view.first_flying_unix
                if flying_since is not None:
                    scheduler.start(now - (time.time() - flying_since))
                faults_done = flying_since is None or (
                    time.time() > flying_since + scheduler.last_end_s() + FAULT_RECOVERY_S
                    if args.faults
                    else True
                )
                if finished_at is not None and time.time() > finished_at + SETTLE_S and faults_done:
                    break
                if phase is BridgePhase.FAILED:
                    facts["error"] = f"bridge failed: {view.bridge_detail}"
                    break
                if now > deadline:
                    with view.lock:
                        why = view.bridge_detail
                    facts["error"] = (
                        f"timed out after {args.timeout} s (bridge {phase or '?'}: {why}; "
                        f"target {mode})"
                    )
                    break
                stop.wait(0.1)
            if stop.is_set() and "error" not in facts:
                facts["error"] = "interrupted by a signal"
            facts["follow_end_unix"] = time.time()
            landing.error = facts.get("error")
        facts.setdefault("follow_end_unix", time.time())
        facts["landing"] = landing.report()
        facts["landed"] = landing.outcome in (LandingOutcome.LANDED, LandingOutcome.NOT_FLYING)
        with view.lock:
            facts["statuses"] = {k: v.model_dump(mode="json") for k, v in view.statuses.items()}
            facts["first_flying_unix"] = view.first_flying_unix
            facts["finished_unix"] = view.finished_unix
    finally:
        if not args.quiet:
            print(file=sys.stderr)
        for sub in subs:
            sub.undeclare()
        if recorder is not None:
            recorder.close()
            facts["recorded"] = dict(recorder.counts)
        facts["exit_codes"] = launcher.stop()
        facts["launcher_events"] = launcher.events
        session.close()
        log_file.close()
        signals.__exit__(None, None, None)
    facts["wall_s"] = time.monotonic() - t_start
    return facts

def run_main(argv: Sequence[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(list(argv))
    resolve_stack_arguments(parser, args)
    try:
        args.faults = [FaultSpec.parse(text) for text in args.fault]
    except FaultSpecError as exc:
        parser.error(str(exc))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    facts = fly(args, out_dir)
    metrics = analyse(out_dir, args, facts)
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    print(
        f"scenario={args.scenario} source={args.source} mode={metrics['config']['mode']} "
        f"d_min={fmt(metrics['config']['d_min_m'])} "
        f"min_distance={fmt(metrics['min_distance'])} "
        f"mean_distance={fmt(metrics['mean_distance'])} "
        f"violation_time_s={fmt(metrics['violation_time_s'])} "
        f"e2e_p50_ms={fmt(metrics['e2e_latency_ms']['p50'])} out={out_dir}"
    )
    if facts.get("error"):
        print(f"safefollow run: {facts['error']}", file=sys.stderr)
        return 1
    return 0


def up_main(argv: Sequence[str]) -> int:
    p = _Parser(prog="safefollow up", description="start the stack as local processes")
    add_stack_arguments(p)
    p.add_argument("--source", choices=SOURCES, default="gps")
    p.add_argument("--compose", default=str(DEFAULT_COMPOSE))
    p.add_argument("--zenoh-port", type=int, default=7461)
    p.add_argument("--prefix", default="safefollow")
    p.add_argument("--only", help="comma-separated services to start")
    args = p.parse_args(list(argv))
    resolve_stack_arguments(p, args)
    env = {
        **stack_variables(args),
        "SOURCE": args.source,
        "ZENOH_PORT": str(args.zenoh_port),
        "PREFIX": args.prefix,
    }
    specs = load_stack(Path(args.compose), stack_environment(env))
    only = set(args.only.split(",")) if args.only else None
    launcher = Launcher(
        specs, zenoh_endpoint=f"tcp/127.0.0.1:{args.zenoh_port}", prefix=args.prefix, only=only
    )
    stop = threading.Event()
    with stop_on_signals(stop):
        try:
            launcher.start()
            launcher.event("all services alive; Ctrl-C stops them")
            stop.wait()
        finally:
            codes = launcher.stop()
            launcher.event(f"stopped: {codes}")
    return 0
