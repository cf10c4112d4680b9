"""Collects each fault test's figures and prints them as one table at the end of the run."""

from __future__ import annotations

from typing import Any

import pytest

FAULT_ROWS: list[dict[str, Any]] = []


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not FAULT_ROWS:
        return
    tr = terminalreporter
    tr.section("fault suite figures")
    header = (f"{'fault':<44} {'min λ (m)':>9} {'min λ in fault':>14} {'to safe (s)':>11} "
              f"{'to resume (s)':>13} {'stale fwd':>9}")
    tr.write_line(header)
    for r in FAULT_ROWS:
        def f(v: Any) -> str:
            return f"{v:.2f}" if isinstance(v, float) else str(v)
        tr.write_line(f"{r['fault']:<44} {f(r['min_distance']):>9} {f(r['min_during']):>14} "
                      f"{f(r['to_safe']):>11} {f(r['to_resume']):>13} {f(r['stale']):>9}")


@pytest.fixture
def fault_rows() -> list[dict[str, Any]]:
    return FAULT_ROWS
