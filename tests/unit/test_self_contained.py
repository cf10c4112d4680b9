"""The repository stands alone: no file points outside it (a user's clone has nothing there).

The original contract and the paper were read from a directory beside the repository; what they
said that still holds is written anew in docs/architecture.md and docs/paper.md. Only ``.ci/``
may know where CI keeps things beside the clone (the PX4 SITL checkout).
"""

from __future__ import annotations

import re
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


MARKDOWN_LINK = re.compile(r"\]\(([^)\s]+)\)")


def broken_links(files: list[str], root: Path = REPO) -> list[str]:
    """Relative Markdown links whose file is missing or outside ``root``."""
    found = []
    for name in files:
        path = root / name
        for match in MARKDOWN_LINK.finditer(path.read_text()):
            target = match.group(1).split("#", 1)[0]
            if not target or re.match(r"^[a-z][a-z0-9+.-]*:", target):  # anchor only, or a URL
                continue
            resolved = (path.parent / target).resolve()
            if not resolved.exists() or not resolved.is_relative_to(root.resolve()):
                found.append(f"{name}: {match.group(1)}")
    return found


def test_that_every_relative_link_in_the_documents_resolves_inside_the_repository() -> None:
    docs = [f for f in tracked_files() if f.endswith(".md") and (REPO / f).is_file()]
    assert "docs/paper.md" in docs
    assert broken_links(docs) == []


def test_that_the_link_check_finds_a_missing_or_outside_file(tmp_path: Path) -> None:
    root = tmp_path / "repo"
    (root / "docs").mkdir(parents=True)
    (tmp_path / "elsewhere.md").write_text("# exists, but outside the repository\n")
    (root / "docs" / "a.md").write_text(
        "[ok](b.md#x) [web](https://zenoh.io) [gone](missing.md) [out](../../elsewhere.md)\n"
    )
    (root / "docs" / "b.md").write_text("# x\n")
    assert broken_links(["docs/a.md"], root) == [
        "docs/a.md: missing.md",
        "docs/a.md: ../../elsewhere.md",
    ]
