"""Containers: the image builds offline and compose flies a scenario, one container per service.

``tools/containers.sh`` does everything (installs podman, runc, podman-compose and debootstrap
with apt-get when missing, makes the base image and the wheels, builds, runs compose with a
recorder container). Its cache (.cache/containers: base image tarball, wheels) and podman's
image storage make repeated runs take ~2.5 min; from nothing ~6 min here.

The flight test is skipped only when the container engine cannot be installed (the script's
exit code 3, i.e. apt-get failed or no root); any other failure -- including podman being unable
to run a container on this machine (exit code 4) -- fails it.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from schemas import BridgePhase, TargetState
from services.run.launcher import DEFAULT_COMPOSE, load_stack

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "tools" / "containers.sh"
RECORD = Path(__file__).with_name("compose.record.yaml")
STACK = {
    "router",
    "sim",
    "localisation-gps",
    "localisation-mocap",
    "localisation-uips",
    "tracker",
    "safety-filter",
    "mavlink-bridge",
}
EXIT_CANNOT_INSTALL = 3


def test_compose_file_still_drives_local_runs() -> None:
    """The build section added for containers leaves load_stack's view of the stack intact."""
    specs = {
        s.name: s for s in load_stack(DEFAULT_COMPOSE, {"SOURCE": "mocap", "ZENOH_PORT": "7999"})
    }
    assert set(specs) == STACK
    assert all(s.alive_name == s.name for s in specs.values())
    assert specs["router"].command[-1] == "tcp/127.0.0.1:7999"
    assert specs["tracker"].command[:3] == ["safefollow", "service", "tracker"]
    assert "mocap" in specs["tracker"].command
    assert (
        specs["sim"].environment["SAFEFOLLOW__RUNTIME__ZENOH__CONNECT"] == '["tcp/127.0.0.1:7999"]'
    )
    raw = yaml.safe_load(DEFAULT_COMPOSE.read_text())
    for name in STACK:  # every service carries the one build of deploy/Containerfile
        build = raw["services"][name]["build"]
        assert (DEFAULT_COMPOSE.parent / build["context"] / build["dockerfile"]).is_file()


def test_that_no_variable_in_the_compose_file_has_an_empty_default() -> None:
    # podman-compose 1.0 does not expand ${VAR:-} (an empty default): the literal text reaches
    # the service. ${VAR} is empty when unset in every compose implementation.
    text = (REPO / "deploy" / "compose.yaml").read_text()
    assert ":-}" not in text


def test_recorder_is_an_override_not_a_stack_service() -> None:
    raw = yaml.safe_load(RECORD.read_text())
    assert set(raw["services"]) == {"recorder"}
    assert "recorder" not in {s.name for s in load_stack(DEFAULT_COMPOSE, {})}


@pytest.mark.timeout(900)
def test_compose_flies_a_scenario_in_containers(tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "SAFEFOLLOW_CONTAINERS_OUT": str(out), "SCENARIO": "forward"}
    env.pop("CONTAINERS_CONF", None)
    t0 = time.monotonic()
    proc = subprocess.run(
        ["bash", str(SCRIPT)],
        cwd=REPO,
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=840,
    )
    wall = time.monotonic() - t0
    tail = "\n".join(proc.stderr.splitlines()[-40:])
    if proc.returncode == EXIT_CANNOT_INSTALL:
        pytest.fail(f"container engine cannot be installed here (apt-get failed):\n{tail}")
    assert proc.returncode == 0, f"tools/containers.sh exited {proc.returncode}:\n{tail}"
    print(f"tools/containers.sh: {wall:.0f} s\n{(out / 'timings.txt').read_text()}")

    check = json.loads((out / "check.json").read_text())
    assert check["error"] is None
    assert check["follower_truth_altitude_max_m"] >= 8.0, check
    assert TargetState.FLYING in check["target_modes"], check
    assert BridgePhase.FOLLOW in check["bridge_phases"], check
    # Every service reported status from its own container (instance = service-<pid 1-ish>).
    assert set(check["services"]) == {
        "router",
        "sim",
        "localisation-gps",
        "tracker",
        "safety-filter",
        "mavlink-bridge",
    }
    containers = (out / "containers.txt").read_text().splitlines()
    names = {line.split()[0] for line in containers}
    for service in (*check["services"], "recorder"):
        assert any(f"_{service}_" in n or f"-{service}-" in n for n in names), (service, names)
    assert len(names) == 7, names

    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["scenario"] == "forward"
    assert metrics["commands"]["published"] > 0
    assert (out / "report.html").stat().st_size > 0
    assert (out / "recording.mcap").stat().st_size > 0
    for service in check["services"]:
        assert (out / "logs" / f"{service}.log").stat().st_size > 0
