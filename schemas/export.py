"""Export the JSON Schema of every message into ``schemas/json/`` (for other languages).

Run ``python -m schemas.export`` after changing a model; a test fails while the export is stale.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from schemas.models import ALL_MESSAGES, Message

JSON_DIR = Path(__file__).resolve().parent / "json"


def schema_file_name(model: type[Message]) -> str:
    return f"{model.SCHEMA_NAME}.v{model.SCHEMA_VERSION}.json"


def render(model: type[Message]) -> str:
    schema = model.model_json_schema(mode="validation")
    schema["$id"] = model.schema_id()
    schema["description"] = (model.__doc__ or "").strip().splitlines()[0]
    schema["x-wire-envelope"] = {"schema": model.schema_id(), "data": "<this object>"}
    return json.dumps(schema, indent=2, sort_keys=True) + "\n"


def expected_files() -> dict[str, str]:
    return {schema_file_name(m): render(m) for m in ALL_MESSAGES}


def main(argv: list[str] | None = None) -> int:
    JSON_DIR.mkdir(exist_ok=True)
    wanted = expected_files()
    for stale in JSON_DIR.glob("*.json"):
        if stale.name not in wanted:
            stale.unlink()
    for name, text in wanted.items():
        (JSON_DIR / name).write_text(text)
    print(f"wrote {len(wanted)} schemas to {JSON_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
