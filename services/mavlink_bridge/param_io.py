"""The shell side of the parameter check (:mod:`services.mavlink_bridge.params` is the pure
core): PARAM_VALUE in, PARAM_REQUEST_READ / PARAM_SET out, the state machine told to fly or
refuse once the check ends, the values published on ``autopilot_params`` and as gauges."""

from __future__ import annotations

import threading
import time
from typing import Any

from schemas.models import AutopilotParams
from services.mavlink_bridge.core import OffboardStateMachine
from services.mavlink_bridge.link import AutopilotLink
from services.mavlink_bridge.params import (
    ParamCheck,
    ParamCheckConfig,
    ParamCheckState,
    ParamRequest,
)
from services.runtime import ServiceRuntime


class ParamIO:
    """Owns the :class:`ParamCheck`; PARAM_VALUE arrives on the reader thread, the loop
    drives it, so one lock guards it."""

    def __init__(
        self,
        config: ParamCheckConfig,
        rt: ServiceRuntime,
        follower: str,
        link: AutopilotLink,
        sm: OffboardStateMachine,
    ) -> None:
        self.config = config
        self.rt = rt
        self.follower = follower
        self.link = link
        self.sm = sm
        self.params = ParamCheck(config)
        self._params_lock = threading.Lock()
        self._params_reported = False
        self._params_seq = 0
        self._params_pub = rt.publisher(rt.topics.autopilot_params(follower))
        self.sm.params_block = None  # no take-off before the check has run

    def on_param_value(self, msg: Any) -> None:
        with self._params_lock:
            self.params.on_value(str(msg.param_id), float(msg.param_value), msg.param_type)

    def params_tick(self, now_mono: float) -> None:
        """Drive the parameter check; once finished, let the state machine fly or refuse."""
        with self._params_lock:
            requests = [] if self.params.finished else self.params.tick(now_mono)
            finished = self.params.finished
        for req in requests:
            self.send_param(req)
        if finished and not self._params_reported:
            self._params_reported = True
            summary = self.params.summary()
            refused = self.params.state is ParamCheckState.REFUSED
            self.sm.params_block = summary if refused else ""
            log = self.rt.log.error if refused else (
                self.rt.log.warning if self.params.problems else self.rt.log.info
            )
            log("autopilot %s; values %s", summary, self.params.values)
            self.publish_params()

    def send_param(self, req: ParamRequest) -> None:
        name = req.name.encode()
        link = self.link
        with link.send_lock:
            if req.value is None:
                link.conn.mav.param_request_read_send(link.target_sysid or 1, 1, name, -1)
                self.rt.count("params.read_requests")
            else:
                self.rt.log.info("setting autopilot parameter %s = %g", req.name,
                                 self.config.required[req.name])
                link.conn.mav.param_set_send(
                    link.target_sysid or 1, 1, name, req.value, req.param_type
                )
                self.rt.count("params.set_requests")

    def publish_params(self) -> None:
        if not self._params_reported:
            return
        with self._params_lock:
            p = self.params
            msg = AutopilotParams(
                stamp=time.time(),
                seq=self._params_seq + 1,
                vehicle=self.follower,
                values=dict(p.values),
                policy=p.config.policy,
                complete=p.complete,
                verified=p.verified,
                problems=tuple(x[:128] for x in p.problems[:64]),
            )
        self._params_seq += 1
        self._params_pub.put(msg)

    def params_gauges(self) -> dict[str, int]:
        with self._params_lock:
            p = self.params
            gauges = {f"param.{n}_x1000": round(v * 1000) for n, v in p.values.items()}
            gauges.update(
                {
                    "params.read": len(p.values),
                    "params.changed": len(p.changed),
                    "params.verified": int(p.verified),
                    "params.refused": int(p.state is ParamCheckState.REFUSED),
                    "params.problems": len(p.problems),
                }
            )
        return gauges
