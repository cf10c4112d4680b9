"""Every sweep (alpha, latency, montecarlo) flies a ``--track FILE.csv`` and checks it against
the filter's bounds; a bad file is refused with its line. Lock-step runs, a few seconds each."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.lockstep.sweep import main
from services.sim.track_file import write_track_csv
from services.sim.trajectories import make_trajectory

pytestmark = pytest.mark.montecarlo


@pytest.mark.parametrize("kind", ["alpha", "latency", "montecarlo"])
def test_that_every_sweep_flies_a_track_file(tmp_path: Path, kind: str) -> None:
    src = make_trajectory("backward")
    t = np.arange(0.0, src.duration_s, 0.01)
    p = np.array([src.sample(float(x)).position_ned_m for x in t])
    p = p + np.array([0.0, 0.7, -0.5])  # not the built-in scenario: offset sideways and up
    track = tmp_path / "backward.csv"
    write_track_csv(track, t, p)
    extra = {
        "alpha": ["--alphas", "1"],
        "latency": ["--sources", "mocap"],
        "montecarlo": ["--runs", "1", "--sources", "mocap"],
    }[kind]
    out = tmp_path / kind
    rc = main([kind, *extra, "--modes", "robust", "--duration", "2", "--track", str(track),
               "--workers", "1", "--no-progress", "--out", str(out)])
    assert rc == 0
    runs = json.loads((out / f"{kind}.json").read_text())["runs"]
    assert runs and all(r["config"]["trajectory"] == "replay" for r in runs)
    assert all(r["metrics"]["target_bounds"]["speed_mps"] == 4.0 for r in runs)


def test_that_a_sweep_refuses_a_bad_track_with_its_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("t_s,north_m,east_m,down_m\n0,0,0,-10\n0.1,0,0\n")
    assert main(["alpha", "--alphas", "1", "--track", str(path), "--out", str(tmp_path)]) == 2
    assert "bad.csv:3: expected 4 fields" in capsys.readouterr().err
