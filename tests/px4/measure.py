"""Measure a fresh PX4 SITL by hand: time to HEARTBEAT, to arming accepted, PX4's clock rate.

    SAFEFOLLOW_PX4_SITL=... python -m tests.px4.measure [--runs N] [--speed F]

Each run starts PX4 in its own namespace (as the PX4 tier does), probes it with
``tests.px4.probe --arm`` and prints one JSON line of figures.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tests.px4.sitl import REPO, Px4Sitl


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--speed", type=float, default=None)
    args = p.parse_args(argv)
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="sfpx4m-") as tmp, \
                Px4Sitl(Path(tmp), speed_factor=args.speed) as px4:
            out = Path(tmp) / "arm.json"
            subprocess.run(px4.exec_args(sys.executable, "-m", "tests.px4.probe", "--arm",
                                         "--timeout", "120", "--out", str(out)),
                           cwd=REPO, timeout=140, check=False)
            r = json.loads(out.read_text()) if out.exists() else {}
            t_stop = time.monotonic()
        figures = {
            "heartbeat_after_s": round(px4.heartbeat_after_s or -1, 2),
            "arm_accepted_after_s": round(r["arm_accepted_unix"] - px4.started_unix, 2)
            if "arm_accepted_unix" in r else None,
            "arm_refusals": r.get("arm_refusals"),
            "arm_results": r.get("arm_results"),
            "px4_clock_rate": round(r.get("clock_rate", float("nan")), 5),
            "home_first": (r.get("home") or [None])[0],
            "statustext": [t for _, t in r.get("statustext", [])][:5],
            "teardown_s": round(time.monotonic() - t_stop, 2),
        }
        print(json.dumps(figures), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
