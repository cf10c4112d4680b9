"""The repository stands alone: no file points outside it (a user's clone has nothing there).

The original contract and the paper were read from a directory beside the repository; what they
said that still holds is written anew in docs/architecture.md and docs/paper.md. Only ``.ci/``
may know where CI keeps things beside the clone (the PX4 SITL checkout).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
# Spelled in pieces so this file does not match itself.
FORBIDDEN = ("../" + "shared", "DESIGN" + ".md", "/work/" + "shared")
ALLOWED_PREFIXES = (".ci/",)


def tracked_files() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "-z"], cwd=REPO, check=True, capture_output=True
    ).stdout.decode()
    return [p for p in out.split("\0") if p and not p.startswith(ALLOWED_PREFIXES)]


def offending_lines(files: list[str], root: Path = REPO) -> list[str]:
    found = []
    for name in files:
        path = root / name
        if not path.is_file():  # deleted in the working tree, not yet committed
            continue
        text = path.read_bytes().decode("utf-8", errors="replace")
        for number, line in enumerate(text.splitlines(), start=1):
            if any(word in line for word in FORBIDDEN):
                found.append(f"{name}:{number}: {line.strip()[:120]}")
    return found


def test_that_no_tracked_file_points_outside_the_repository() -> None:
    files = tracked_files()
    assert "README.md" in files and "docs/architecture.md" in files
    assert offending_lines(files) == []


def test_that_the_check_finds_a_pointer_outside(tmp_path: Path) -> None:
    (tmp_path / "ok.md").write_text("see docs/architecture.md\n")
    (tmp_path / "bad.md").write_text("intro\nsee " + FORBIDDEN[0] + "/paper/\n")
    assert offending_lines(["ok.md", "bad.md"], tmp_path) == [
        f"bad.md:2: see {FORBIDDEN[0]}/paper/"
    ]
