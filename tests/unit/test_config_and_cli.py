"""Typed config (TOML + environment overrides, errors quoting the value) and the CLI's
one-line errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import BaseModel, ConfigDict

from services.runtime import ConfigError, RuntimeSettings, load_config
from services.runtime.config import DEFAULT_ZENOH_PORT
from services.runtime.service import build_zenoh_config
from tests.support import REPO


class _Cfg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    rate_hz: float = 50.0
    runtime: RuntimeSettings = RuntimeSettings()


def test_that_defaults_are_a_loopback_client_without_multicast_on_our_own_port() -> None:
    cfg = load_config(_Cfg, env={})
    z = cfg.runtime.zenoh
    assert z.mode == "client" and not z.multicast_scouting and z.listen == ()
    assert z.connect == (f"tcp/127.0.0.1:{DEFAULT_ZENOH_PORT}",) and DEFAULT_ZENOH_PORT != 7447
    assert all("127.0.0.1" in ep for ep in z.listen + z.connect)
    conf = build_zenoh_config(z)
    assert '"enabled":false' in conf.get_json("scouting/multicast").replace(" ", "")
    assert conf.get_json("transport/link/tx/lease") == "1000"


def test_that_toml_then_environment_then_overrides_apply(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('[runtime]\nprefix = "lab"\n[tracker]\nrate_hz = 20.0\n')
    env = {"SAFEFOLLOW__RUNTIME__ZENOH__CONNECT": '["tcp/127.0.0.1:9999"]',
           "SAFEFOLLOW__RATE_HZ": "25"}
    cfg = load_config(_Cfg, path, section="tracker", env=env)
    assert cfg.rate_hz == 25.0 and cfg.runtime.prefix == "lab"
    assert cfg.runtime.zenoh.connect == ("tcp/127.0.0.1:9999",)
    cfg = load_config(_Cfg, path, section="tracker", env=env, overrides={"rate_hz": 30})
    assert cfg.rate_hz == 30.0


@pytest.mark.parametrize(
    ("text", "env", "match"),
    [
        ("rate_hz = 'fast'\n", {}, "rate_hz = 'fast'"),
        ("rate_hz = \n", {}, "not valid TOML"),
        ("", {"SAFEFOLLOW__RUNTIME__ZENOH__CONNECT": '["nonsense"]'}, "nonsense"),
        ("", {"SAFEFOLLOW__RUNTIME__PREFIX": "bad prefix"}, "bad prefix"),
        ("surprise = 1\n", {}, "surprise"),
    ],
)
def test_that_bad_configs_raise_config_error_quoting_the_value(
    tmp_path: Path, text: str, env: dict[str, str], match: str
) -> None:
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(_Cfg, path, env=env)


def test_that_a_missing_config_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(_Cfg, tmp_path / "nope.toml")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=60)


def test_that_help_and_version_work() -> None:
    assert _cli("--help").returncode == 0
    out = _cli("version")
    assert out.returncode == 0 and out.stdout.startswith("safefollow ")


@pytest.mark.parametrize(
    "args",
    [("no-such-command",), ("service", "no-such-service"),
     ("service", "router", "--lease-ms", "abc"), ("service", "router", "--config", "/nonexistent.toml")],
)
def test_that_bad_command_lines_give_one_clear_line_and_exit_2(args: tuple[str, ...]) -> None:
    out = _cli(*args)
    assert out.returncode == 2, out
    assert "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr


def test_that_service_defaults_sit_under_the_file_not_over_it(tmp_path: Path) -> None:
    from services.router.service import RouterConfig

    path = tmp_path / "r.toml"
    path.write_text('[router.runtime.zenoh]\nlease_ms = 2500\nlisten = ["tcp/127.0.0.1:1"]\n')
    defaults = {"runtime": RouterConfig().runtime.model_dump(mode="json")}
    cfg = load_config(RouterConfig, path, section="router", env={}, defaults=defaults)
    assert cfg.runtime.zenoh.mode == "router"  # the router's own default survives the file
    assert cfg.runtime.zenoh.lease_ms == 2500 and cfg.runtime.zenoh.listen == ("tcp/127.0.0.1:1",)
