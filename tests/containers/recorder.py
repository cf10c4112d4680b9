"""The measuring side of a containerised run: ``safefollow run`` without launching anything.

Runs in its own container next to the compose stack (see compose.record.yaml beside this file):
joins the zenoh network with the same environment as every service, records everything under
the prefix to MCAP, waits while the bridge arms, takes off and follows and the target flies
its trajectory, asks the bridge to land, then writes -- with ``services.run.scoring.analyse``,
the very code ``safefollow run`` uses -- ``metrics.json`` and the report (PNGs + HTML) into
``--out`` (a mounted volume), plus ``check.json``: what the container test asserts (follower
altitude, target modes and bridge phases seen, which services reported status).

Exit code 0 when the flight ended normally, 1 on a bridge failure or time-out (the report is
written either way).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict

from schemas import BridgePhase, ServiceStatus, VehicleState
from schemas.keys import Keys
from services.run.flight import SETTLE_S
from services.run.landing import land_and_wait
from services.run.live import LiveView, _bridge_phase, _subscribe_view
from services.run.recorder import McapRecorder, read_recording
from services.run.scoring import analyse
from services.runtime import RuntimeSettings, load_config
from services.runtime.auth import CommandSigner, load_key
from services.runtime.service import build_zenoh_config
from services.runtime.signals import install_stop_signals


class _Cfg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    runtime: RuntimeSettings = RuntimeSettings()


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="recorder", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="/out")
    p.add_argument("--scenario", default="forward")
    p.add_argument("--source", default="gps")
    p.add_argument("--mode", default="aware")
    p.add_argument("--alpha", type=float, default=1.0)
    p.add_argument("--d-min", type=float, default=3.0)
    p.add_argument("--law", default="follow")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--filter-rate", type=float, default=50.0)
    p.add_argument("--timeout", type=float, default=180.0, help="give up after (s)")
    p.add_argument("--no-land", dest="land", action="store_false")
    args = p.parse_args(argv)
    args.faults = []
    return args


def log(text: str) -> None:
    print(f"recorder | {text}", flush=True)


def fly(args: argparse.Namespace, out: Path, settings: RuntimeSettings) -> dict[str, Any]:
    keys = Keys(settings.prefix)
    args.prefix = settings.prefix
    signer = (
        CommandSigner(load_key(settings.command_key_file))
        if settings.command_key_file is not None
        else None
    )
    view = LiveView()
    facts: dict[str, Any] = {"ports": {"zenoh": list(settings.zenoh.connect)}}
    stop = threading.Event()
    install_stop_signals(stop)
    t_start = time.monotonic()
    log(f"connecting to {list(settings.zenoh.connect)} (prefix {settings.prefix!r})")
    session = zenoh.open(build_zenoh_config(settings.zenoh))
    recorder = McapRecorder(out / "recording.mcap", session, keys.everything())
    subs = _subscribe_view(session, keys, "follower", "target", view)
    try:
        deadline = t_start + args.timeout
        last_print = 0.0
        while not stop.is_set():
            now = time.monotonic()
            with view.lock:
                phase, mode, d = _bridge_phase(view), view.target_mode, view.distance()
                finished_at = view.finished_unix
            if now - last_print >= 2.0:
                last_print = now
                dist = f"{d:.2f} m" if d is not None else "-"
                log(f"[{now - t_start:5.1f} s] bridge={phase} target={mode} distance={dist}")
            if finished_at is not None and time.time() > finished_at + SETTLE_S:
                break
            if phase is BridgePhase.FAILED:
                facts["error"] = f"bridge failed: {view.bridge_detail}"
                break
            if now > deadline:
                facts["error"] = f"timed out after {args.timeout} s (bridge {phase}, target {mode})"
                break
            stop.wait(0.1)
        if stop.is_set() and "error" not in facts:
            facts["error"] = "stopped by signal"
        facts["follow_end_unix"] = time.time()
        if args.land and "error" not in facts:
            facts["landed"] = land_and_wait(session, keys, signer, view, stop,
                                            "container recorder")
            log(f"landed: {facts['landed']}")
        with view.lock:
            facts["statuses"] = {k: v.model_dump(mode="json") for k, v in view.statuses.items()}
            facts["first_flying_unix"] = view.first_flying_unix
            facts["finished_unix"] = view.finished_unix
    finally:
        for sub in subs:
            sub.undeclare()
        recorder.close()
        facts["recorded"] = dict(recorder.counts)
        session.close()
    facts["wall_s"] = time.monotonic() - t_start
    return facts


def check(out: Path, facts: dict[str, Any], keys: Keys) -> dict[str, Any]:
    """Facts from the recording (truth, never a service's claim) for the container test."""
    follower_alt_max = -float("inf")
    target_modes: set[str] = set()
    bridge_phases: set[str] = set()
    status_instances: dict[str, set[str]] = {}
    for rec in read_recording(out / "recording.mcap"):
        m = rec.message
        if isinstance(m, VehicleState) and rec.key == keys.truth(m.vehicle):
            if m.vehicle == "follower":
                follower_alt_max = max(follower_alt_max, -float(m.position_ned_m[2]))
            elif m.vehicle == "target" and m.mode:
                target_modes.add(m.mode)
        elif isinstance(m, ServiceStatus):
            status_instances.setdefault(m.service, set()).add(m.instance)
            if m.service == "mavlink-bridge" and m.bridge_phase is not None:
                bridge_phases.add(m.bridge_phase.value)
    return {
        "follower_truth_altitude_max_m": follower_alt_max if target_modes else None,
        "target_modes": sorted(target_modes),
        "bridge_phases": sorted(bridge_phases),
        "services": {k: sorted(v) for k, v in sorted(status_instances.items())},
        "landed": facts.get("landed"),
        "error": facts.get("error"),
        "wall_s": facts.get("wall_s"),
        "recorded": facts.get("recorded"),
    }


def main(argv: list[str] | None = None) -> int:
    args = parse(list(sys.argv[1:] if argv is None else argv))
    settings = load_config(_Cfg).runtime
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    facts = fly(args, out, settings)
    metrics = analyse(out, args, facts)
    result = check(out, facts, Keys(settings.prefix))
    (out / "check.json").write_text(json.dumps(result, indent=2) + "\n")
    log(
        f"min_distance={metrics.get('min_distance')} altitude_max="
        f"{result['follower_truth_altitude_max_m']} phases={result['bridge_phases']} "
        f"target={result['target_modes']} error={facts.get('error')}"
    )
    log(f"wrote {sorted(p.name for p in out.iterdir())}")
    return 1 if facts.get("error") else 0


if __name__ == "__main__":
    sys.exit(main())
