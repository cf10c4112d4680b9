"""`safefollow run` as a test runs it: a real process, every service its own process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.support import REPO


def fly(out: Path, *args: str, timeout_s: float = 240) -> dict:
    """Fly ``safefollow run --out OUT ARGS``; the run must succeed. Returns metrics.json."""
    cmd = [sys.executable, "-m", "services.cli", "run", "--out", str(out), "--quiet", *args]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
    log = out / "services.log"
    assert proc.returncode == 0, (
        f"{proc.stdout}\n{proc.stderr}\n{log.read_text()[-4000:] if log.exists() else ''}"
    )
    assert "min_distance=" in proc.stdout
    return json.loads((out / "metrics.json").read_text())
