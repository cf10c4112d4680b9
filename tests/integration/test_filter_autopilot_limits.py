"""The safety-filter process takes PX4's velocity limits from the bridge's AutopilotParams and
says so in its status: a real process, real zenoh."""

from __future__ import annotations

import time
from pathlib import Path

import zenoh

from schemas import Keys, ServiceStatus, decode, encode, encoding_for
from schemas.models import AutopilotParams, ParamPolicy
from tests.support import Collector, ServiceProcess, wait_for

KEYS = Keys()


def test_that_the_filter_process_plans_with_the_autopilots_limits(
    tmp_path: Path, zenoh_endpoint: str, zsession: zenoh.Session
) -> None:
    statuses = Collector()
    zsession.declare_subscriber(
        KEYS.status("follower", "safety-filter"),
        lambda s: statuses.add(decode(s.payload.to_bytes(), ServiceStatus)))
    params = AutopilotParams(
        stamp=time.time(), vehicle="follower", policy=ParamPolicy.SET, complete=True,
        verified=True,
        values={"MPC_XY_VEL_MAX": 6.0, "MPC_Z_VEL_MAX_UP": 2.5, "MPC_Z_VEL_MAX_DN": 0.9,
                "COM_OF_LOSS_T": 0.5})

    def reported() -> object:
        got = [s.filter_parameters for s in statuses.snapshot()
               if s.filter_parameters is not None and s.filter_parameters.limits_from_autopilot]
        return got[-1] if got else None

    with ServiceProcess(["service", "safety-filter", "--connect", zenoh_endpoint],
                        tmp_path / "filter.log") as proc:
        wait_for(lambda: statuses.snapshot(), 60, "the filter's first status")
        first = statuses.snapshot()[-1].filter_parameters
        assert first is not None and first.limits_from_autopilot == ()
        assert first.v_z_dn_max_mps == 1.5  # configured, until the autopilot says otherwise

        def send_and_check() -> object:
            zsession.put(KEYS.autopilot_params("follower"), encode(params),
                         encoding=encoding_for(AutopilotParams))
            return reported()

        got = wait_for(send_and_check, 30, "limits from the autopilot in the filter's status",
                       poll_s=0.5)
        assert (got.v_xy_max_mps, got.v_z_up_max_mps, got.v_z_dn_max_mps) == (6.0, 2.5, 0.9)
        assert proc.proc.poll() is None, proc.log_text()[-2000:]
