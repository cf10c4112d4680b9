"""Every topology file in deploy/zenoh/ loads into the services' config model and builds a zenoh
config; the mutual-TLS one, with its paths pointed at certificates from `safefollow keys init
--tls`, lets a certified client reach the router and keeps an uncertified one out."""

from __future__ import annotations

import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import zenoh
from pydantic import BaseModel, ConfigDict

from services.runtime import RuntimeSettings, load_config
from services.runtime.config import ZenohSettings
from services.runtime.service import build_zenoh_config
from tests.support import REPO, Collector, free_port, wait_for

TOPOLOGIES = sorted((REPO / "deploy" / "zenoh").glob("*.toml"))


class _Service(BaseModel):
    model_config = ConfigDict(frozen=True, extra="allow")
    runtime: RuntimeSettings = RuntimeSettings()


def test_that_the_three_topologies_are_there() -> None:
    names = {p.name for p in TOPOLOGIES}
    assert {"single-host-peers.toml", "clients-via-router.toml",
            "clients-via-router-mtls.toml"} <= names
    for path in TOPOLOGIES:
        assert path.read_text().startswith("# "), f"{path.name}: no comment header"


@pytest.mark.parametrize("path", TOPOLOGIES, ids=lambda p: p.name)
def test_that_each_topology_loads_for_a_service_and_builds_a_zenoh_config(path: Path) -> None:
    cfg = load_config(_Service, path, section="tracker", env={})
    build_zenoh_config(cfg.runtime.zenoh)
    assert not cfg.runtime.zenoh.multicast_scouting
    if "router" in tomllib.loads(path.read_text()):
        router = load_config(_Service, path, section="router", env={})
        assert router.runtime.zenoh.mode == "router"
        build_zenoh_config(router.runtime.zenoh)


def _retarget(settings: ZenohSettings, tls_dir: Path, endpoint: list[str], *, listen: bool,
              cert: str | None) -> ZenohSettings:
    """The file's settings with its /etc/safefollow/tls paths moved to ``tls_dir``."""
    tls = {k: v.replace("/etc/safefollow/tls", str(tls_dir)) if isinstance(v, str) else v
           for k, v in settings.extra["transport/link/tls"].items()}
    if cert is None:
        tls = {k: v for k, v in tls.items() if not k.endswith(("_private_key", "_certificate"))}
    else:
        for k in tls:
            if k.endswith(("_private_key", "_certificate")):
                tls[k] = tls[k].replace("vehicle.", f"{cert}.")
    return settings.model_copy(update={
        "listen": tuple(endpoint) if listen else (),
        "connect": () if listen else tuple(endpoint),
        "extra": {"transport/link/tls": tls},
    })


def test_that_the_mtls_topology_admits_a_certified_client_only(tmp_path: Path) -> None:
    subprocess.run([sys.executable, "-m", "services.cli", "keys", "init", str(tmp_path / "k"),
                    "--tls", "router", "vehicle"], cwd=REPO, check=True, capture_output=True,
                   timeout=60)
    tls_dir = tmp_path / "k" / "tls"
    path = REPO / "deploy" / "zenoh" / "clients-via-router-mtls.toml"
    client = load_config(_Service, path, section="sim", env={}).runtime.zenoh
    router = load_config(_Service, path, section="router", env={}).runtime.zenoh
    port = free_port()
    # The certificates name localhost (and the host's name): connect by name, as the file says.
    r = _retarget(router, tls_dir, [f"tls/127.0.0.1:{port}"], listen=True, cert="router")
    good = _retarget(client, tls_dir, [f"tls/localhost:{port}"], listen=False, cert="vehicle")
    bad = _retarget(client, tls_dir, [f"tls/localhost:{port}"], listen=False, cert=None)
    got = Collector()
    with zenoh.open(build_zenoh_config(r)) as rs:
        sub = rs.declare_subscriber("safefollow/**", lambda s: got.add(s.payload.to_bytes()))
        with zenoh.open(build_zenoh_config(good)) as member:
            wait_for(lambda: member.info.routers_zid(), 5, "the certified client to join")
            member.put("safefollow/test", b"member")
            wait_for(lambda: b"member" in got.snapshot(), 5, "the certified client's sample")
        try:
            intruder = zenoh.open(build_zenoh_config(bad))
        except zenoh.ZError:
            intruder = None  # a client that cannot reach any router fails to open: refused
        if intruder is not None:
            with intruder:
                time.sleep(1.0)
                intruder.put("safefollow/test", b"intruder")
                time.sleep(0.5)
        sub.undeclare()
    assert b"intruder" not in got.snapshot()
