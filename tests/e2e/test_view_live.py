"""End to end: `safefollow view` against a flying stack (every service its own process, the
emulated PX4 over real MAVLink/UDP, real zenoh), read by a real WebSocket client speaking
``foxglove.websocket.v1``: it subscribes to the advertised channels and decodes the binary
message frames with the schemas the server advertised."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas.models import FilterStatus
from services.run.launcher import DEFAULT_COMPOSE, Launcher, load_stack
from services.runtime.auth import write_key
from services.view.messages import ViewTopic
from tests.support import ServiceProcess, free_port, wait_for, zenoh_config
from tests.support.foxglove_ws import Received, collect

pytestmark = pytest.mark.e2e

PREFIX = "viewtest"
TOPICS = {t.value for t in ViewTopic}
VIEW_GUESS_D_MIN_M = 5.0  # the filter reports its own (3 m by default)


def _enough(got: Received) -> bool:
    """Both vehicles in the scene with the follower in the air, safe-velocity arrows, rows of
    the filter with λ, and the source."""
    scenes = got.messages.get(ViewTopic.SCENE.value, [])
    rows = [m for _, m in got.messages.get(ViewTopic.FILTER.value, []) if "distance_m" in m]
    if len(scenes) < 40 or len(rows) < 40 or not got.messages.get(ViewTopic.SOURCE.value):
        return False
    ents = {e["id"]: e for e in scenes[-1][1]["entities"]}
    follower = ents.get("follower", {}).get("cubes", [{}])[0]
    z_up = follower.get("pose", {}).get("position", {}).get("z", 0.0)
    return "target" in ents and z_up > 2.0 and bool(ents.get("safe_velocity", {}).get("arrows"))


def test_that_the_live_view_serves_the_scene_and_series_of_a_flying_stack_to_a_foxglove_client(
    tmp_path: Path,
) -> None:
    zenoh_port = free_port()
    bridge_port, sim_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    env = {"SCENARIO": "forward", "SOURCE": "mocap", "MODE": "aware", "PREFIX": PREFIX,
           "ZENOH_PORT": str(zenoh_port), "MAVLINK_PORT": str(bridge_port),
           "MAVLINK_SIM_PORT": str(sim_port), "AUTOPILOT": f"udpin:0.0.0.0:{bridge_port}"}
    key_file = tmp_path / "keys" / "command.key"
    write_key(key_file)
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    log = (tmp_path / "services.log").open("w")
    launcher = Launcher(
        load_stack(DEFAULT_COMPOSE, env), zenoh_endpoint=endpoint, prefix=PREFIX, log_sink=log,
        log_dir=tmp_path / "logs",
        only={"router", "sim", "localisation-mocap", "tracker", "safety-filter",
              "mavlink-bridge"},
        extra_env={"SAFEFOLLOW__RUNTIME__COMMAND_KEY_FILE": str(key_file.resolve())},
    )
    ws_port = free_port()
    try:
        launcher.start()
        with ServiceProcess(["view", "--connect", endpoint, "--prefix", PREFIX,
                             "--port", str(ws_port), "--d-min", str(VIEW_GUESS_D_MIN_M)],
                            tmp_path / "view.log") as view:
            wait_for(lambda: "serving ws://" in view.log_text(), 30, "the view to serve")
            got = collect(f"ws://127.0.0.1:{ws_port}", TOPICS, duration_s=90.0, until=_enough)
            # Read-only: the view declares no liveliness token (nor anything else).
            probe = zenoh.open(zenoh_config(connect=[endpoint]))
            try:
                alive = [str(r.ok.key_expr) for r in
                         probe.liveliness().get(f"{PREFIX}/alive/**", timeout=2.0) if r.ok]
            finally:
                probe.close()
            assert alive and not [k for k in alive if "/alive/view/" in k], alive
            assert view.proc.poll() is None, view.log_text()[-2000:]
    finally:
        launcher.stop()
        log.close()

    print("\nfoxglove channels and message counts received:")
    for ch in sorted(got.channels.values(), key=lambda c: c["topic"]):
        print(f"  {ch['topic']:<14} {ch['encoding']:<9} {ch['schemaName']:<32} "
              f"{len(got.messages.get(ch['topic'], []))}")
    assert got.server_info is not None and got.server_info["name"] == "safefollow"
    assert {c["topic"] for c in got.channels.values()} >= TOPICS
    assert _enough(got), got.counts()
    assert got.undecodable == 0

    t_scene_ns, scene = got.messages[ViewTopic.SCENE.value][-1]
    ents = {e["id"]: e for e in scene["entities"]}
    rows = [m for _, m in got.messages[ViewTopic.FILTER.value]]
    # The sphere is the d_min the filter reports using, not the view's own guess (--d-min).
    assert rows[-1]["d_min_reported"] == 1 and rows[-1]["d_min_m"] != VIEW_GUESS_D_MIN_M
    sphere = ents["d_min"]["spheres"][0]
    assert [sphere["size"][k] for k in "xyz"] == [2 * rows[-1]["d_min_m"]] * 3
    assert sphere["pose"]["position"] == ents["target"]["cubes"][0]["pose"]["position"]
    assert ents["track_uncertainty"]["spheres"][0]["size"]
    assert {r["status"] for r in rows} <= {s.value for s in FilterStatus}
    assert all(np.isfinite(r["h_m"]) for r in rows)
    # λ in the series is the distance between the vehicles the scene draws (at the nearest
    # row in time; they move apart at most ~10 m/s between the two stamps).
    f = ents["follower"]["cubes"][0]["pose"]["position"]
    t = ents["target"]["cubes"][0]["pose"]["position"]
    drawn = float(np.linalg.norm([t.get(k, 0.0) - f.get(k, 0.0) for k in "xyz"]))
    near = min((r for r in rows if "distance_m" in r),
               key=lambda r: abs(r["stamp"] - t_scene_ns / 1e9))
    gap_s = abs(near["stamp"] - t_scene_ns / 1e9)
    assert abs(drawn - near["distance_m"]) <= 0.3 + 10.0 * gap_s, (drawn, near, gap_s)
    assert {m["source"] for _, m in got.messages[ViewTopic.SOURCE.value]} == {"mocap"}
