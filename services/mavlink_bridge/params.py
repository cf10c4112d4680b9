"""Pure core of the bridge's PX4 parameter check (MAVLink parameter protocol).

At start the bridge reads the parameters the stack's safety rests on — offboard-loss timing and
action, the failsafe delay, and the velocity/acceleration/tilt limits the safety filter plans
with — with PARAM_REQUEST_READ, and, as its :class:`ParamPolicy` says, sets the required ones
(PARAM_SET) and verifies them by the PARAM_VALUE PX4 answers (``set``, the default), only
reports a difference (``warn``), or refuses to take off while one differs (``refuse``).

PX4 sends integer parameters "bytewise": the int32's four bytes carried in the float field
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); :func:`decode_value` / :func:`encode_value`
undo and do that.

An autopilot that never answers (no parameter protocol, e.g. a minimal emulation) leaves the
check ``unavailable``: flown with a warning under ``set``/``warn``, refused under ``refuse``. A
parameter PX4 has but will not take the required value of is refused under ``set`` too: the
safety case needs it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

from schemas.models import ParamPolicy

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

# What the stack needs PX4 to hold (docs/safety.md): leave OFFBOARD 0.5 s after the setpoint
# stream stops (default 1 s), act at once (v1.15.4 default COM_FAIL_ACT_T is 5 s: 5 s more on
# the last setpoint), and fall back to Position mode, which holds where it is (PX4's default).
REQUIRED_DEFAULT: dict[str, float] = {
    "COM_OF_LOSS_T": 0.5,
    "COM_FAIL_ACT_T": 0.0,
    "COM_OBL_RC_ACT": 0.0,
}
# Read and reported: the multicopter limits the safety filter's plan must not exceed.
LIMITS: tuple[str, ...] = (
    "MPC_XY_VEL_MAX",
    "MPC_Z_VEL_MAX_UP",
    "MPC_Z_VEL_MAX_DN",
    "MPC_ACC_HOR",
    "MPC_ACC_UP_MAX",
    "MPC_ACC_DOWN_MAX",
    "MPC_TILTMAX_AIR",
)
INTEGER_PARAMS = frozenset({"COM_OBL_RC_ACT"})


class ParamCheckConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    policy: ParamPolicy = ParamPolicy.SET
    required: dict[str, float] = Field(default_factory=lambda: dict(REQUIRED_DEFAULT))
    limits: tuple[str, ...] = LIMITS
    request_timeout_s: float = Field(
        1.0, gt=0.0, le=30.0, description="resend a request unanswered this long"
    )
    attempts: int = Field(3, ge=1, le=20, description="requests per parameter before giving up")
    tolerance: float = Field(1e-4, ge=0.0, description="a float read back this close is equal")


class ParamCheckState(StrEnum):
    READING = "reading"
    SETTING = "setting"
    DONE = "done"  # fly
    REFUSED = "refused"  # do not take off (policy)


@dataclass(frozen=True)
class ParamRequest:
    """For the shell to send: PARAM_REQUEST_READ (value None) or PARAM_SET."""

    name: str
    value: float | None = None
    param_type: int = MAV_PARAM_TYPE_REAL32


def decode_value(value: float, param_type: int) -> float:
    if param_type == MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", value))[0])
    return float(value)


def encode_value(value: float, param_type: int) -> float:
    if param_type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", round(value)))[0]
    return float(value)


@dataclass
class _Wanted:
    attempts: int = 0
    last_sent_s: float = -math.inf


@dataclass
class ParamCheck:
    """Drive with :meth:`tick` (returns requests to send) and :meth:`on_value` (PARAM_VALUE)."""

    config: ParamCheckConfig = field(default_factory=ParamCheckConfig)

    def __post_init__(self) -> None:
        self.state = ParamCheckState.READING
        self.values: dict[str, float] = {}
        self.types: dict[str, int] = {}
        self.initial: dict[str, float] = {}
        self.problems: list[str] = []
        self.changed: dict[str, tuple[float, float]] = {}
        self._pending: dict[str, _Wanted] = {n: _Wanted() for n in self.names}
        self._setting: dict[str, _Wanted] = {}
        self.heard_any = False

    @property
    def names(self) -> list[str]:
        return list(dict.fromkeys([*self.config.required, *self.config.limits]))

    def _equal(self, name: str, value: float) -> bool:
        want = self.config.required[name]
        return abs(value - want) <= self.config.tolerance * max(1.0, abs(want))

    def differing(self) -> list[str]:
        return [
            n
            for n in self.config.required
            if n in self.values and not self._equal(n, self.values[n])
        ]

    @property
    def complete(self) -> bool:
        return all(n in self.values for n in self.names)

    @property
    def verified(self) -> bool:
        return all(n in self.values for n in self.config.required) and not self.differing()

    def on_value(self, name: str, raw_value: float, param_type: int) -> None:
        name = name.rstrip("\x00")
        if name not in self._pending and name not in self.values and name not in self._setting:
            return
        value = decode_value(raw_value, param_type)
        if not math.isfinite(value):
            return
        self.heard_any = True
        self.values[name] = value
        self.types[name] = param_type
        self.initial.setdefault(name, value)
        self._pending.pop(name, None)
        if name in self._setting and self._equal(name, value):
            self._setting.pop(name)
            self.changed[name] = (self.initial[name], value)

    def tick(self, now_s: float) -> list[ParamRequest]:
        c = self.config
        out: list[ParamRequest] = []
        if self.state is ParamCheckState.READING:
            out += self._resend(self._pending, now_s, lambda n: ParamRequest(n))
            if not self._pending:
                self._after_reading()
        if self.state is ParamCheckState.SETTING:
            out += self._resend(
                self._setting,
                now_s,
                lambda n: ParamRequest(
                    n,
                    encode_value(c.required[n], self.types.get(n, MAV_PARAM_TYPE_REAL32)),
                    self.types.get(n, MAV_PARAM_TYPE_REAL32),
                ),
            )
            if not self._setting:
                self._finish()
        return out

    def _resend(self, wanted: dict[str, _Wanted], now_s: float, make) -> list[ParamRequest]:
        out = []
        for name, w in list(wanted.items()):
            if now_s - w.last_sent_s < self.config.request_timeout_s:
                continue
            if w.attempts >= self.config.attempts:
                del wanted[name]
                verb = "set" if wanted is self._setting else "read"
                self.problems.append(f"{name}: no answer to {verb} after {w.attempts} requests")
                continue
            w.attempts += 1
            w.last_sent_s = now_s
            out.append(make(name))
        return out

    def _after_reading(self) -> None:
        c = self.config
        if not self.heard_any:
            self.problems.append("the autopilot answered no parameter request (unavailable)")
            self.state = (
                ParamCheckState.REFUSED
                if c.policy is ParamPolicy.REFUSE
                else ParamCheckState.DONE
            )
            return
        differing = self.differing()
        if differing and c.policy is ParamPolicy.SET:
            self._setting = {n: _Wanted() for n in differing}
            self.state = ParamCheckState.SETTING
            return
        self._finish()

    def _finish(self) -> None:
        c = self.config
        for n in self.differing():
            self.problems.append(f"{n} is {self.values[n]:g}, required {c.required[n]:g}")
        missing_required = [n for n in c.required if n not in self.values]
        refuse = bool(self.differing() or missing_required) and c.policy in (
            ParamPolicy.SET,
            ParamPolicy.REFUSE,
        )
        self.state = ParamCheckState.REFUSED if refuse else ParamCheckState.DONE

    @property
    def finished(self) -> bool:
        return self.state in (ParamCheckState.DONE, ParamCheckState.REFUSED)

    def summary(self) -> str:
        if not self.finished:
            return f"params {self.state.value}"
        parts = [f"{n} {a:g}->{b:g}" for n, (a, b) in self.changed.items()]
        text = f"params {self.state.value}"
        if parts:
            text += " (set " + ", ".join(parts) + ")"
        if self.problems:
            text += ": " + "; ".join(self.problems[:3])
        return text
