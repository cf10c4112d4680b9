"""The committed Foxglove layout is the one the code builds, and every panel reads a topic and
a field the view (live and recorded) really produces."""

from __future__ import annotations

import json
import re

import pytest

from services.view.core import ViewConfig
from services.view.layout import layout_json
from services.view.messages import FILTER_SCHEMA, SOURCE_SCHEMA, ViewTopic
from tests.support import REPO

pytestmark = pytest.mark.fast

LAYOUT = REPO / "deploy" / "foxglove" / "safefollow-layout.json"


def test_that_the_committed_layout_is_the_generated_one() -> None:
    assert LAYOUT.read_text() == layout_json(), "run: python -m services.view.layout > " + str(
        LAYOUT.relative_to(REPO))


def test_that_every_path_in_the_layout_is_a_field_the_view_produces() -> None:
    text = LAYOUT.read_text()
    fields = {ViewTopic.FILTER.value: FILTER_SCHEMA["properties"],
              ViewTopic.SOURCE.value: SOURCE_SCHEMA["properties"]}
    paths = re.findall(r'"(?:value|path)": "(/view/[a-z]+)\.([a-z_]+)"', text)
    assert len(paths) >= 10
    for topic, name in paths:
        assert name in fields[topic], (topic, name)
    layout = json.loads(text)
    three_d = layout["content"]["items"][0]["content"]
    assert three_d["panelType"] == "ThreeDee"
    assert three_d["config"]["topics"][ViewTopic.SCENE.value]["visible"] is True
    assert three_d["config"]["followTf"] == ViewConfig().follower  # a frame /view/tf publishes
