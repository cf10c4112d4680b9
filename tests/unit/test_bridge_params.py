"""The bridge's PX4 parameter check against a parameter table that answers like PX4's
(PARAM_VALUE with the stored value after a read or a set, int32 sent bytewise)."""

from __future__ import annotations

import pytest

from schemas.models import BridgePhase, ParamPolicy
from services.mavlink_bridge.core import (
    LANDED_ON_GROUND,
    AutopilotView,
    BridgeConfig,
    OffboardStateMachine,
)
from services.mavlink_bridge.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamCheck,
    ParamCheckConfig,
    ParamCheckState,
    decode_value,
    encode_value,
)
from services.px4_modes import PX4_MAIN_AUTO

pytestmark = pytest.mark.fast

# PX4 v1.15.4 SITL defaults, as read from it.
PX4_DEFAULTS = {
    "COM_OF_LOSS_T": 1.0,
    "COM_FAIL_ACT_T": 5.0,
    "COM_OBL_RC_ACT": 0,
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_ACC_HOR": 3.0,
    "MPC_ACC_UP_MAX": 4.0,
    "MPC_ACC_DOWN_MAX": 3.0,
    "MPC_TILTMAX_AIR": 45.0,
}


class ParamTable:
    """Answers PARAM_REQUEST_READ / PARAM_SET like PX4; ``frozen`` names refuse a set."""

    def __init__(self, values: dict[str, float], frozen: frozenset[str] = frozenset(),
                 silent: bool = False) -> None:
        self.values = dict(values)
        self.frozen = frozen
        self.silent = silent
        self.sets: list[tuple[str, float]] = []

    def answer(self, check: ParamCheck, now_s: float) -> None:
        for req in check.tick(now_s):
            if self.silent or req.name not in self.values:
                continue
            kind = MAV_PARAM_TYPE_INT32 if isinstance(self.values[req.name], int) \
                else MAV_PARAM_TYPE_REAL32
            if req.value is not None:
                value = decode_value(req.value, req.param_type)
                self.sets.append((req.name, value))
                if req.name not in self.frozen:
                    self.values[req.name] = int(value) if kind == MAV_PARAM_TYPE_INT32 else value
            check.on_value(req.name, encode_value(self.values[req.name], kind), kind)


def run(check: ParamCheck, table: ParamTable, seconds: float = 10.0) -> None:
    t = 0.0
    while not check.finished and t < seconds:
        table.answer(check, t)
        t += 0.05


def test_that_the_default_policy_sets_the_required_values_and_verifies_them() -> None:
    check, table = ParamCheck(), ParamTable(PX4_DEFAULTS)
    run(check, table)
    assert check.state is ParamCheckState.DONE
    assert check.verified and check.complete
    assert table.values["COM_OF_LOSS_T"] == 0.5 and table.values["COM_FAIL_ACT_T"] == 0.0
    assert check.changed == {"COM_OF_LOSS_T": (1.0, 0.5), "COM_FAIL_ACT_T": (5.0, 0.0)}
    assert check.values["MPC_XY_VEL_MAX"] == 12.0 and check.values["MPC_TILTMAX_AIR"] == 45.0
    assert "COM_OF_LOSS_T 1->0.5" in check.summary()


def test_that_warn_reports_the_differences_and_flies_without_setting() -> None:
    check = ParamCheck(ParamCheckConfig(policy=ParamPolicy.WARN))
    table = ParamTable(PX4_DEFAULTS)
    run(check, table)
    assert check.state is ParamCheckState.DONE
    assert not table.sets and not check.verified
    assert any("COM_FAIL_ACT_T is 5" in p for p in check.problems)


def test_that_refuse_does_not_fly_while_a_value_differs() -> None:
    check = ParamCheck(ParamCheckConfig(policy=ParamPolicy.REFUSE))
    run(check, ParamTable(PX4_DEFAULTS))
    assert check.state is ParamCheckState.REFUSED
    assert "COM_OF_LOSS_T is 1, required 0.5" in check.summary()


def test_that_a_value_the_autopilot_will_not_take_refuses_the_flight() -> None:
    check = ParamCheck()
    table = ParamTable(PX4_DEFAULTS, frozen=frozenset({"COM_FAIL_ACT_T"}))
    run(check, table)
    assert check.state is ParamCheckState.REFUSED
    assert table.values["COM_OF_LOSS_T"] == 0.5
    assert any("COM_FAIL_ACT_T is 5" in p for p in check.problems)


def test_that_an_integer_parameter_is_set_bytewise_like_px4_expects() -> None:
    check = ParamCheck(ParamCheckConfig(required={"COM_OBL_RC_ACT": 5.0}, limits=()))
    table = ParamTable(PX4_DEFAULTS)
    run(check, table)
    assert table.values["COM_OBL_RC_ACT"] == 5 and check.verified
    assert encode_value(5, MAV_PARAM_TYPE_INT32) != 5.0  # the bits, not the number


def test_that_an_autopilot_without_parameters_is_reported_unavailable() -> None:
    check = ParamCheck()
    run(check, ParamTable(PX4_DEFAULTS, silent=True))
    assert check.state is ParamCheckState.DONE  # set/warn fly, saying so
    assert any("unavailable" in p for p in check.problems)
    refuse = ParamCheck(ParamCheckConfig(policy=ParamPolicy.REFUSE))
    run(refuse, ParamTable(PX4_DEFAULTS, silent=True))
    assert refuse.state is ParamCheckState.REFUSED


def _sm_to_prestream() -> tuple[OffboardStateMachine, AutopilotView]:
    sm = OffboardStateMachine(BridgeConfig())
    ap = AutopilotView(heartbeat_mono_s=0.0, main_mode=PX4_MAIN_AUTO, sub_mode=3,
                       landed_state=LANDED_ON_GROUND, altitude_m=0.0)
    sm.params_block = None
    return sm, ap


def test_that_the_bridge_does_not_take_off_before_the_parameter_check_finished() -> None:
    sm, ap = _sm_to_prestream()
    t = 0.0
    for _ in range(100):  # 5 s, far past the 1 s pre-stream
        t += 0.05
        ap.heartbeat_mono_s = t
        out = sm.tick(t, 1.7e9 + t, ap, None, 0.0)
    assert out.phase is BridgePhase.PRESTREAM and "parameters" in out.detail
    sm.params_block = ""
    out = sm.tick(t + 0.05, 1.7e9 + t, ap, None, 0.0)
    assert out.phase is BridgePhase.OFFBOARD_REQUEST


def test_that_a_refused_parameter_check_fails_the_take_off_with_its_reason() -> None:
    sm, ap = _sm_to_prestream()
    for i in range(3):
        ap.heartbeat_mono_s = 0.05 * (i + 1)
        sm.tick(0.05 * (i + 1), 1.7e9, ap, None, 0.0)
    sm.params_block = "params refused: COM_OF_LOSS_T is 1, required 0.5"
    out = sm.tick(0.2, 1.7e9, ap, None, 0.0)
    assert out.phase is BridgePhase.FAILED and "COM_OF_LOSS_T is 1" in out.detail
