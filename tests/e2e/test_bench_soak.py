"""``safefollow bench soak`` end to end (real processes, real zenoh, MAVLink to the PX4
emulation): a short soak samples every process's memory, the missed deadlines and the bridge's
end-to-end latency while the pair follows, and leaves no process behind."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import REPO

pytestmark = pytest.mark.e2e


def test_that_a_short_soak_samples_a_following_pair(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    cmd = [sys.executable, "-m", "services.cli", "bench", "soak", "--minutes", "0.25",
           "--sample", "5", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = json.loads((out / "soak.json").read_text())
    assert doc["following_at_start"] == 1
    samples = doc["samples"]
    assert len(samples) >= 3
    assert doc["processes_alive_at_end"] == doc["processes"] == 6  # nothing died
    for s in samples:
        assert all(0.0 < mb < 2000.0 for mb in s["rss_mb"].values()), s["rss_mb"]
    last = samples[-1]
    assert last["bridge_phase"] == "follow"
    assert 0.0 < last["e2e_p50_ms"] <= last["e2e_p99_ms"] < 1000.0
    assert (out / "soak.png").stat().st_size > 1000
    assert "| minute |" in proc.stdout  # the table
    # every process was stopped on the way out
    assert not [n for n, pid in doc["pids"].items() if Path(f"/proc/{pid}").exists()]
