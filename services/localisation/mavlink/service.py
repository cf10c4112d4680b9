"""The run loop of ``safefollow service localisation --source mavlink``: read MAVLink, convert,
publish on ``<p>/<vehicle>/pose/<source>``; status DEGRADED while nothing is published."""

from __future__ import annotations

import logging
import time

from schemas.models import ServiceState
from services.localisation.mavlink.config import (
    SERVICE_NAME,
    MavlinkSourceConfig,
    converter_from_config,
)
from services.localisation.mavlink.reader import MavlinkReader
from services.runtime import ServiceRuntime

log = logging.getLogger("safefollow.localisation.mavlink")


def run_mavlink_source(cfg: MavlinkSourceConfig) -> int:
    """Read MAVLink until SIGTERM/SIGINT and publish PoseEstimates; returns the exit code."""
    converter = converter_from_config(cfg)
    names = sorted({*converter.vehicles.values(), *converter.icao_vehicles.values()})
    if not names:
        log.warning(
            "no vehicle mapped (--map SYSID=NAME / --map-icao HEX=NAME): nothing to publish"
        )
    with ServiceRuntime(SERVICE_NAME, cfg.runtime, scope=cfg.scope) as rt:
        source = cfg.converter.source
        pubs = {v: rt.publisher(rt.topics.pose(v, source)) for v in names}
        try:
            reader = MavlinkReader(cfg.listen_mavlink)
        except (OSError, ValueError) as exc:  # port taken, bad URL, no such device
            log.error("cannot open MAVLink %r: %s", cfg.listen_mavlink, exc)
            rt.set_state(ServiceState.FAILED, f"cannot open {cfg.listen_mavlink}: {exc}")
            return 1
        ok_detail = f"reading {cfg.listen_mavlink}; vehicles {','.join(names) or '-'}"
        stale_detail = f"no position published for > {cfg.no_data_degraded_s:g} s; " + ok_detail
        try:
            rt.set_state(ServiceState.OK, ok_detail)
            last_gauges = 0.0
            last_published = time.monotonic()
            while not rt.stopping:
                try:
                    batches = reader.read(0.1)
                except Exception as exc:  # a bad read must never kill the source
                    rt.count("rx.read_error")
                    log.warning("read failed: %r", exc)
                    rt.wait(0.1)
                    continue
                for msgs, received in batches:
                    for msg in msgs:
                        rt.count("rx.messages")
                        try:
                            est = converter.convert(msg, received)
                        except Exception as exc:  # a converter bug: count, never crash
                            rt.count("convert_error")
                            log.exception("convert failed on %s: %r", msg.get_type(), exc)
                            continue
                        if est is None:
                            continue
                        pub = pubs[est.vehicle]
                        pub.put(
                            est.model_copy(update={"seq": pub.next_seq(), "sent_at": time.time()})
                        )
                        rt.count(f"published.{est.vehicle}")
                        last_published = time.monotonic()
                now = time.monotonic()
                if now - last_published > cfg.no_data_degraded_s:
                    rt.set_state(ServiceState.DEGRADED, stale_detail)
                elif rt.state is not ServiceState.OK:
                    rt.set_state(ServiceState.OK, ok_detail)
                if now - last_gauges > 0.2:
                    last_gauges = now
                    rt.set_gauges({**dict(converter.counters), **reader.counters()})
        finally:
            reader.close()
            rt.set_gauges({**dict(converter.counters), **reader.counters()})
    return 0
