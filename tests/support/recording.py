"""Reading a run's recording.mcap in tests."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mcap.reader import make_reader


def read_messages(path: Path, models: tuple[type, ...]) -> Iterator[tuple[str, Any]]:
    """(key, message) of only these schemas, in log-time order: a schema that changed in
    the shared tree since the recording (another message type) does not stop the check."""
    by_id = {m.schema_id(): m for m in models}
    with path.open("rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages(log_time_order=True):
            model = by_id.get(schema.name) if schema is not None else None
            if model is not None:
                yield channel.topic.lstrip("/"), model.model_validate(json.loads(msg.data))
