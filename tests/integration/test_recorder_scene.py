"""The recorder writes the live view's scene into the MCAP beside the messages (real zenoh
sessions): a recording opened in Foxglove shows what `safefollow view` showed, and reading the
recording back for metrics still sees only the stack's own messages."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from schemas import encode, encoding_for
from schemas.models import FilterStatus, SafeCommand, SolverOutcome, VehicleState
from services.run.recorder import McapRecorder, read_recording
from services.view.core import ViewConfig
from services.view.messages import ViewTopic
from tests.support import wait_for
from tests.support.foxglove_ws import protobuf_decoder

pytestmark = pytest.mark.integration


def test_that_a_recording_carries_the_scene_and_series_of_the_view(
    tmp_path: Path, zsession: zenoh.Session
) -> None:
    path = tmp_path / "recording.mcap"
    recorder = McapRecorder(path, zsession, "rec/**", ViewConfig(prefix="rec", d_min_m=2.5))
    t0 = time.time()
    n = 40
    for k in range(n):
        t = t0 + 0.05 * k
        for vehicle, north in (("target", 8.0 + 0.1 * k), ("follower", 0.1 * k)):
            m = VehicleState(stamp=t, seq=k, vehicle=vehicle, source="sim",
                             position_ned_m=(north, 0.0, -10.0), velocity_ned_mps=(2, 0, 0))
            zsession.put(f"rec/{vehicle}/truth", encode(m), encoding=encoding_for(VehicleState))
        c = SafeCommand(stamp=t, seq=k, follower="follower", velocity_ned_mps=(1.5, 0, 0),
                        desired_velocity_ned_mps=(2, 0, 0), filter_mode="aware",
                        status=FilterStatus.FILTERED, h_m=5.5, solver_status=SolverOutcome.OK,
                        solve_time_us=100.0, input_stamp=t)
        zsession.put("rec/follower/cmd/safe", encode(c), encoding=encoding_for(SafeCommand))
    zsession.put("rec/follower/cmd/safe", b"\x00garbage")
    wait_for(lambda: recorder.counts["SafeCommand"] >= n, 10, "the recorder to get every command")
    recorder.close()

    with path.open("rb") as fh:
        reader = make_reader(fh)
        by_topic: dict[str, list] = {}
        for schema, channel, msg in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append((schema, msg))
    assert len(by_topic["/rec/follower/truth"]) == n
    scenes = by_topic[ViewTopic.SCENE.value]
    assert len(scenes) >= n // 2  # 20 Hz of a 20 Hz truth stream, less the first instants
    schema, last = scenes[-1]
    assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "protobuf"
    update = protobuf_decoder(schema.name, schema.data)(last.data)
    ents = {e["id"]: e for e in update["entities"]}
    assert [ents["d_min"]["spheres"][0]["size"][k] for k in "xyz"] == [5.0, 5.0, 5.0]
    assert ents["safe_velocity"]["arrows"] and ents["target"]["cubes"]
    rows = by_topic[ViewTopic.FILTER.value]
    assert len(rows) == n and rows[0][0].encoding == "jsonschema"
    assert ViewTopic.TF.value in by_topic
    assert len(by_topic["/rejected"]) == 1
    # Metrics read only the stack's messages: the view's topics are not re-validated as such.
    kinds = {type(r.message).__name__ for r in read_recording(path)}
    assert kinds == {"VehicleState", "SafeCommand"}
