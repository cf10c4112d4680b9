"""Every entry that flies a track (``run``, ``up``, ``service sim``) refuses a bad
``--track FILE.csv`` with one clear line naming the file and line, exit 2, before anything
starts; a track with a different ``--scenario`` is refused too. Real CLI processes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.sim.track_file import write_track_csv
from tests.support import REPO

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("command", [["run", "--no-land"], ["up"], ["service", "sim"]])
def test_that_every_entry_refuses_a_bad_track_with_its_line(
    tmp_path: Path, command: list[str]
) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("t_s,north_m,east_m,down_m\n0,0,0,-10\n0.1,0,x,-10\n0.2,0,0,-10\n")
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", *command, "--track", str(path),
         "--out" if command[0] == "run" else "--prefix", str(tmp_path / "o") if command[0] == "run" else "p"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    assert "bad.csv:3: not a number" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_that_track_and_a_different_scenario_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "ok.csv"
    write_track_csv(path, np.arange(5) * 0.1, np.zeros((5, 3)))
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "run", "--track", str(path), "--scenario",
         "forward", "--out", str(tmp_path / "o")],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2 and "--scenario replay" in proc.stderr
