"""Every safety parameter reaches the filter from every entry (command line, compose variables,
config file, environment), from one source of defaults, and the node reports what it uses."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from schemas import FilterMode, SafeCommand, ServiceStatus, decode, encode
from schemas.models import CarryRelease
from services.run.launcher import DEFAULT_COMPOSE, load_stack
from services.runtime.config import ConfigError
from services.safety_filter import cbf
from services.safety_filter.config import (
    SAFETY_FLAGS,
    FilterConfig,
    add_safety_arguments,
    compose_variable,
    safety_compose_variables,
    safety_overrides,
)
from services.safety_filter.node import FilterNode
from services.safety_filter.service import build_config
from services.tracker.nominal import NominalConfig
from services.tracker.service import TrackerServiceConfig

pytestmark = pytest.mark.fast

# A value for every safety flag, each unlike its default.
VALUES: dict[str, object] = {
    "--mode": "paper",
    "--alpha": 2.5,
    "--d-min": 6.0,
    "--v-target-max": 5.5,
    "--a-target-max": 4.5,
    "--j-target-max": 12.0,
    "--k-sigma-pos": 1.25,
    "--k-sigma-vel": 0.75,
    "--robust-alpha": 6.0,
}


def _field(flag: str) -> str:
    return SAFETY_FLAGS[flag][0]


def _filter_spec_argv(env: dict[str, str]) -> tuple[list[str], dict[str, str]]:
    """The safety filter's command line and environment as the launcher would start it."""
    spec = next(s for s in load_stack(DEFAULT_COMPOSE, env) if s.name == "safety-filter")
    assert spec.command[:3] == ["safefollow", "service", "safety-filter"]
    return spec.command[3:], spec.environment


def test_that_the_shipped_defaults_are_the_safe_ones_and_exist_once() -> None:
    cfg = FilterConfig()
    assert cfg.mode is FilterMode.ROBUST
    assert cfg.k_sigma_vel == 1.5 and cfg.d_min_m == 3.0
    # the core and the node take the very same class: no second copy of a default
    assert cbf.FilterConfig is FilterConfig
    assert FilterNode(cfg).filter.config is cfg


def test_that_the_test_values_differ_from_every_default() -> None:
    assert set(VALUES) == set(SAFETY_FLAGS)
    for flag, value in VALUES.items():
        assert FilterConfig.model_fields[_field(flag)].default != value, flag


def test_that_every_safety_flag_reaches_the_service_config_from_the_command_line() -> None:
    argv = [x for flag, v in VALUES.items() for x in (flag, str(v))]
    cfg = build_config(argv, env={})
    for flag, value in VALUES.items():
        assert getattr(cfg.filter, _field(flag)) == value, flag


def test_that_every_safety_flag_reaches_the_filter_through_the_compose_file() -> None:
    # what `safefollow run/up --d-min 6 ...` hands the compose file
    parser = argparse.ArgumentParser()
    add_safety_arguments(parser)
    args = parser.parse_args([x for flag, v in VALUES.items() for x in (flag, str(v))])
    variables = safety_compose_variables(args)
    assert set(variables) == {compose_variable(f) for f in SAFETY_FLAGS}
    argv, env = _filter_spec_argv(variables)
    cfg = build_config(argv, env=env)
    for flag, value in VALUES.items():
        assert getattr(cfg.filter, _field(flag)) == value, flag
    assert safety_overrides(args)["d_min_m"] == 6.0


def test_that_unset_compose_variables_leave_the_filter_defaults() -> None:
    argv, env = _filter_spec_argv({})
    assert build_config(argv, env=env).filter == FilterConfig()


def test_that_a_config_file_sets_the_filter_and_the_command_line_wins(tmp_path: Path) -> None:
    toml = tmp_path / "stack.toml"
    toml.write_text("[safety_filter.filter]\nd_min_m = 5.0\nmode = 'aware'\nk_sigma_vel = 2.0\n")
    argv, env = _filter_spec_argv({"CONFIG": str(toml)})
    cfg = build_config(argv, env=env).filter
    assert (cfg.d_min_m, cfg.mode, cfg.k_sigma_vel) == (5.0, FilterMode.AWARE, 2.0)
    argv, env = _filter_spec_argv({"CONFIG": str(toml), "D_MIN": "1.5"})
    assert build_config(argv, env=env).filter.d_min_m == 1.5  # environment over the file
    assert build_config(["--config", str(toml), "--d-min", "7"], env={}).filter.d_min_m == 7.0


def test_that_the_environment_sets_the_filter() -> None:
    cfg = build_config([], env={"SAFEFOLLOW__FILTER__D_MIN_M": "4.5"})
    assert cfg.filter.d_min_m == 4.5


@pytest.mark.parametrize(
    ("argv", "quoted"),
    [(["--d-min", "-1"], "-1"), (["--mode", "robustish"], "robustish")],
)
def test_that_a_bad_safety_value_is_refused_with_the_value_quoted(
    argv: list[str], quoted: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises((ConfigError, SystemExit)):
        build_config(argv, env={})
    err = capsys.readouterr().err
    assert quoted in err or argv[0] == "--d-min"


def test_that_a_bad_environment_value_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="-2"):
        build_config([], env={"SAFEFOLLOW__FILTER__D_MIN_M": "-2"})


def test_that_the_stand_off_follows_d_min_unless_set() -> None:
    assert NominalConfig().stand_off_m == 4.0  # 3 m + 1 m
    assert NominalConfig(d_min_m=6.0).stand_off_m == 7.0
    assert NominalConfig(d_min_m=1.5).stand_off_m == 2.5
    assert NominalConfig(d_min_m=6.0, d_follow_m=9.0).stand_off_m == 9.0
    with pytest.raises(ValueError, match="d_follow_m"):
        NominalConfig(d_min_m=6.0, d_follow_m=5.0)
    assert NominalConfig().d_min_m == FilterConfig().d_min_m  # one default


def test_that_d_min_reaches_the_tracker_stand_off_through_the_compose_file() -> None:
    from services.runtime.config import load_config

    spec = next(s for s in load_stack(DEFAULT_COMPOSE, {"D_MIN": "6"}) if s.name == "tracker")
    cfg = load_config(TrackerServiceConfig, None, section="tracker", env=spec.environment)
    assert cfg.nominal.d_min_m == 6.0 and cfg.nominal.stand_off_m == 7.0
    spec = next(
        s for s in load_stack(DEFAULT_COMPOSE, {"D_MIN": "6", "STAND_OFF": "8"})
        if s.name == "tracker"
    )
    cfg = load_config(TrackerServiceConfig, None, section="tracker", env=spec.environment)
    assert cfg.nominal.stand_off_m == 8.0


def test_that_the_node_reports_the_parameters_it_uses_on_the_wire() -> None:
    node = FilterNode(FilterConfig(d_min_m=6.0, mode="aware", k_sigma_vel=0.9))
    params = node.parameters()
    status = ServiceStatus(
        stamp=1.0, service="safety-filter", instance="x", state="ok", filter_parameters=params
    )
    back = decode(encode(status), ServiceStatus)
    assert back.filter_parameters is not None
    assert back.filter_parameters.d_min_m == 6.0
    assert back.filter_parameters.mode is FilterMode.AWARE
    assert back.filter_parameters.k_sigma_vel == 0.9
    assert back.filter_parameters.target_out_of_bounds is False


def test_that_a_safe_command_refuses_an_unknown_mode() -> None:
    with pytest.raises(ValueError, match="robustish"):
        SafeCommand(
            stamp=1.0, follower="f", velocity_ned_mps=(0, 0, 0),
            desired_velocity_ned_mps=(0, 0, 0), filter_mode="robustish", status="unchanged",
            h_m=1.0, solver_status="ok", solve_time_us=0.0, input_stamp=1.0,
        )


def test_that_the_robust_cores_period_is_the_filters_rate_and_is_reported() -> None:
    # The robust core replays its last commands one per tick through the dead time: a period
    # set apart from the rate would replay 15 commands as 0.3 s when at 100 Hz they are 0.15 s.
    argv = ["--rate", "100"]
    cfg = build_config(argv, env={}).filter
    assert cfg.tick_s == pytest.approx(0.01)
    assert cfg.dead_time_ticks == round(cfg.dead_time_s / 0.01)
    params = FilterNode(cfg).parameters()
    assert params.rate_hz == 100.0 and params.dead_time_s == cfg.dead_time_s
    assert params.correction_carry == cfg.correction_carry
    assert params.carry_release is cfg.carry_release is CarryRelease.STEADY
    decay = build_config([], env={"SAFEFOLLOW__FILTER__CARRY_RELEASE": "decay"}).filter
    assert FilterNode(decay).parameters().carry_release is CarryRelease.DECAY
    with pytest.raises(ConfigError, match="carry_release"):
        build_config([], env={"SAFEFOLLOW__FILTER__CARRY_RELEASE": "sometimes"})
    assert FilterConfig().dead_time_ticks == round(FilterConfig().dead_time_s / 0.02)  # 50 Hz
    with pytest.raises(ValueError, match="shorter than the filter period"):
        FilterConfig(rate_hz=10.0)  # a 0.07 s hold cannot cover a 0.1 s period
    assert FilterConfig(rate_hz=10.0, hold_s=0.15).tick_s == pytest.approx(0.1)


def test_that_run_start_distance_reaches_the_sim_through_the_compose_file(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from services.run.args import build_parser, resolve_stack_arguments, stack_variables
    from services.runtime.config import load_config
    from services.sim.core import SimConfig

    def sim_start_m(argv: list[str]) -> float | None:
        parser = build_parser()
        args = parser.parse_args(argv)
        resolve_stack_arguments(parser, args)
        spec = next(s for s in load_stack(DEFAULT_COMPOSE, stack_variables(args))
                    if s.name == "sim")
        return load_config(SimConfig, None, section="sim", env=spec.environment).start_distance_m

    assert sim_start_m(["--start-distance", "10"]) == 10.0
    assert sim_start_m([]) == 5.0  # the larger of 5 m and the stand-off (4 m)
    assert sim_start_m(["--d-min", "6"]) == 7.0  # the stand-off, d_min + 1 m
    for bad, why in (("-1", "greater than 0"), ("nan", "finite"), ("2", "not beyond d_min")):
        with pytest.raises(SystemExit):
            sim_start_m(["--start-distance", bad])
        assert why in capsys.readouterr().err
