"""``tools/`` holds shell scripts only and no Python module imports it.

The benchmarks once lived in ``tools/`` and were loaded by ``services/cli.py`` while they imported
``services``: a cycle between the package and the scripts beside it. They are ``services/bench/``
now. This scans the source (no import of anything) so the cycle cannot come back: no ``import
tools...``/``from tools...`` and no string naming a ``tools`` module (``"tools.x:main"`` in the
CLI table, ``python -m tools.x`` in a subprocess).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SCANNED = ("services", "schemas", "tests")
# "tools.x", "tools.x:main", "tools:main": a module path (not "tools" alone: that is the folder)
MODULE_STRING = re.compile(r"tools(\.[A-Za-z_]\w*)*(:\w+)?")
FOLDER = "tools"


def _is_tools(module: str) -> bool:
    return module == FOLDER or module.startswith(FOLDER + ".")


def tools_imports(source: str, where: str) -> list[str]:
    """``where:line: what`` for every import of, or module string naming, ``tools``."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source, where)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, f"import {a.name}") for a in node.names if _is_tools(a.name)]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if _is_tools(node.module):
                found.append((node.lineno, f"from {node.module} import"))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            text = node.value.strip()
            if text != FOLDER and MODULE_STRING.fullmatch(text):
                found.append((node.lineno, repr(text)))
    return [f"{where}:{line}: {what}" for line, what in sorted(found)]


def test_that_no_module_imports_tools() -> None:
    paths = [p for top in SCANNED for p in sorted((REPO / top).rglob("*.py"))]
    assert len(paths) > 50 and REPO / "services" / "cli.py" in paths
    found = [
        hit for p in paths for hit in tools_imports(p.read_text(), str(p.relative_to(REPO)))
    ]
    assert found == []


def test_that_tools_holds_no_python_module() -> None:
    assert sorted(p.name for p in (REPO / "tools").rglob("*.py")) == []
    assert (REPO / "tools" / "test.sh").is_file()


def test_that_the_scan_finds_each_way_of_reaching_tools() -> None:
    source = (
        "import tools.bench\n"
        "from tools import bench_qp\n"
        "from tools.bench_codec import examples_for_all\n"
        'COMMANDS = {"bench": ("tools.bench:main", "benchmarks")}\n'
        'argv = [sys.executable, "-m", "tools.bench_echo"]\n'
        "import services.tools_cli\n"
        "from services import tools_cli\n"
        "from . import tools\n"
        'doc = "set-up tools, benchmarks"\n'
        'here = REPO / "tools" / "test.sh"\n'
        'cmd = ("services.tools_cli:keys_main", "make a key")\n'
    )
    assert tools_imports(source, "fake.py") == [
        "fake.py:1: import tools.bench",
        "fake.py:2: from tools import",
        "fake.py:3: from tools.bench_codec import",
        "fake.py:4: 'tools.bench:main'",
        "fake.py:5: 'tools.bench_echo'",
    ]
