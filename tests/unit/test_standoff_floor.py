"""The robust filter's stand-off floor (services.evaluation.standoff_floor): it is where the
certificate changes sign, it moves with what it rests on (d_min, the error ball), and the whole
pipeline, flown at a hovering target, settles no closer than it. Figures: docs/robust-cbf.md."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from schemas.models import LocalisationSource
from services.evaluation.standoff_floor import (
    DIRECTIONS_NED,
    Relaxation,
    StandoffConfig,
    certificate_at_rest_m,
    hover_standoff_m,
    main,
    rest_floor_m,
    robust_config,
)

CFG = StandoffConfig()
LEVEL = DIRECTIONS_NED["level"]


@pytest.mark.fast
@pytest.mark.parametrize("direction", list(DIRECTIONS_NED))
def test_that_the_floor_is_where_hovering_stops_being_certified(direction: str) -> None:
    fc = robust_config(CFG)
    floor = rest_floor_m(fc, DIRECTIONS_NED[direction], CFG)
    assert CFG.d_min_m < floor < CFG.search_max_m
    assert certificate_at_rest_m(fc, floor, DIRECTIONS_NED[direction]) >= 0.0
    assert certificate_at_rest_m(fc, floor - 2 * CFG.tolerance_m, DIRECTIONS_NED[direction]) < 0


@pytest.mark.fast
def test_that_each_part_of_the_error_ball_costs_distance() -> None:
    floors = {r: rest_floor_m(robust_config(CFG, r), LEVEL, CFG) for r in Relaxation}
    ball_free = floors[Relaxation.NO_ERROR_BALL]
    assert ball_free < floors[Relaxation.NO_VELOCITY_ERROR] < floors[Relaxation.NONE]
    assert ball_free < floors[Relaxation.NO_LOOP_ERROR] < floors[Relaxation.NONE]
    # A larger velocity-estimate error than the default moves the floor out again.
    wider = robust_config(CFG, overrides={"v_follower_err_mps": 1.5})
    assert rest_floor_m(wider, LEVEL, CFG) > floors[Relaxation.NONE]


@pytest.mark.fast
def test_that_d_min_from_the_command_line_moves_the_floor_with_it(tmp_path: Path) -> None:
    assert main(["--d-min", "4.5", "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "standoff.json").read_text())
    assert out["config"]["d_min_m"] == 4.5
    at_3 = rest_floor_m(robust_config(CFG), LEVEL, CFG) - CFG.d_min_m
    # At rest the certificate depends on the distance beyond d_min only.
    assert out["floor_minus_d_min_m"][Relaxation.NONE.value]["level"] == pytest.approx(
        at_3, abs=3 * CFG.tolerance_m
    )


@pytest.mark.fast
def test_that_a_bad_d_min_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--d-min", "-1"])
    assert exc.value.code == 2
    assert "d_min_m" in capsys.readouterr().err


@pytest.mark.montecarlo
def test_that_the_pipeline_settles_no_closer_than_the_floor_at_a_hovering_target() -> None:
    short = StandoffConfig(hover_s=16.0, settle_s=8.0)
    h = hover_standoff_m(LocalisationSource.MOCAP, Relaxation.NONE, short)
    assert h.mean_settled_m >= h.floor_level_m - 0.05, h
    assert h.min_m > short.d_min_m, h
    # Without the error ball the floor is below the law's stand-off (d_min + 1 m): the
    # follower then sits at the stand-off, so the gap above is the ball's.
    free = hover_standoff_m(LocalisationSource.MOCAP, Relaxation.NO_ERROR_BALL, short)
    assert free.mean_settled_m < h.mean_settled_m - 1.0, (free, h)
